"""``torchconic cameras check DATA``: each view with the rest of the rig drawn into it, to see a wrong calibration.

For every camera of ``DATA/cameras.json``, :func:`check_cameras` writes ``OUT/<camera>.png``: the
camera's first image (undistorted with its ``dist``, as the tracker sees it; for a video
``DATA/<camera>.mp4`` or ``DATA/<camera>/*.mp4`` its frame ``frame_offset``; a grey canvas when
there is neither), darkened, and on it

* every other camera's centre as a dot in that camera's colour with its name, or a note at the
  bottom when it is behind this camera or outside its image;
* every other camera's frustum: the rays through its four image corners to a depth of 30% of the
  rig's size, the far rectangle, and a small triangle on its top edge (the image's up), so a
  flipped or rolled camera shows at once;
* the world origin (white dot) and axes ``x`` red, ``y`` green, ``z`` blue, 100 mm long (about a
  hand), and a note when the cameras' median distance from the origin is under 50 or over 20000:
  most likely a calibration in metres (or cm) that needs :func:`~torchconic.app.camera_formats.scale_world`.

With a right calibration each camera that sees another one shows its dot where that camera is in
the image, and the frustums point where the cameras look; a world-to-camera / camera-to-world mix-up
puts them far from the real cameras (or behind). The rig's scale does not change where anything
projects: only the 100 mm axes and the note tell metres from millimetres.
"""
from __future__ import annotations

import logging
import os
import re
from typing import List, Optional, Tuple

import cv2
import numpy as np

from ..cameras import Cameras
from .dataset import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS, DataError, read_image, write_image

__all__ = ["check_cameras", "draw_camera_check"]

log = logging.getLogger(__name__)

_GREY = 96  # the canvas of a camera without images
_DIM = 0.6  # images are darkened so that the drawing stands out
_AXES = ((0, 0, 255), (0, 200, 0), (255, 0, 0))  # BGR: x red, y green, z blue
_ORIGIN = (255, 255, 255)
_AXIS_LENGTH = 100.0  # mm, about a hand: a calibration in metres shows axes 1000 times too long
_FRUSTUM_FRACTION = 0.3  # of the rig's size
_RIG_MM = (50.0, 20000.0)  # camera distances from the origin outside this are unlikely in mm
_SHIFT = 4  # cv2 drawing with 1/16 pixel precision


def check_cameras(data: str, out: str) -> List[str]:
    """Write ``out/<camera>.png`` for every camera of ``data/cameras.json`` (see the module docstring).

    Args:
        data: a data folder (``cameras.json`` and, optionally, camera folders with images or a video).
        out: the folder for the images, created when missing.

    Returns:
        the written paths, in the order of the cameras.

    Raises:
        DataError, CameraFileError: no such folder, a bad camera file, or an image whose size differs
            from ``cameras.json``'s.
    """
    if not os.path.isdir(data):
        raise DataError(f"{data}: no such data folder")
    cameras = Cameras.load(os.path.join(data, "cameras.json"))
    os.makedirs(out, exist_ok=True)
    paths = []
    for c, name in enumerate(cameras.names):
        canvas, source = _canvas(data, cameras, c)
        image, notes = draw_camera_check(cameras, c, canvas, f"{name}: {source}")
        path = os.path.join(out, f"{name}.png")
        write_image(path, image)
        for note in notes:
            log.info("camera check %s: %s", name, note)
        paths.append(path)
    log.info("camera check: wrote %d images to %s", len(paths), out)
    return paths


def draw_camera_check(cameras: Cameras, view: int, canvas: Optional[np.ndarray] = None,
                      title: Optional[str] = None) -> Tuple[np.ndarray, List[str]]:
    """Draw the rig into camera ``view``'s (undistorted) image.

    Args:
        cameras: the rig.
        view: the camera whose image is drawn on.
        canvas: ``(H, W, 3)`` uint8 BGR image of that camera, already undistorted; default grey.
        title: the first text line, default the camera's name.

    Returns:
        the ``(H, W, 3)`` uint8 BGR drawing, and the notes written on it (cameras behind or outside).
    """
    H, W = cameras.image_size
    image = np.full((H, W, 3), _GREY, np.uint8) if canvas is None else canvas.copy()
    K, R, t = (x.detach().cpu().double().numpy() for x in (cameras.K, cameras.R, cameras.t))
    centres = cameras.centers().detach().cpu().double().numpy()  # (C, 3)
    rig = float(np.median(np.linalg.norm(centres, axis=1)))
    rig = rig if rig > 0 else 1.0
    near = 1e-6 * rig  # points closer to the camera plane than this count as behind it
    colours = _colours(len(cameras))
    thickness = max(1, round(min(H, W) / 300))
    radius = max(3, round(min(H, W) / 70))

    def to_camera(points: np.ndarray) -> np.ndarray:  # (N, 3) world -> (N, 3) camera `view`
        return points @ R[view].T + t[view]

    def segment(a: np.ndarray, b: np.ndarray, colour, width: int = thickness) -> None:
        _draw_segment(image, K[view], to_camera(np.stack([a, b])), near, colour, width)

    # World axes from the origin, in mm.
    length = _AXIS_LENGTH
    for axis, colour in enumerate(_AXES):
        tip = np.zeros(3)
        tip[axis] = length
        segment(np.zeros(3), tip, colour, thickness + 1)
    # Other cameras' frustums: corner rays, far rectangle, and an "up" triangle on the top edge.
    depth = _FRUSTUM_FRACTION * rig
    corners_px = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]])
    others = [k for k in range(len(cameras)) if k != view]
    for k in others:
        corners = _unproject(K[k], R[k], t[k], corners_px, depth)  # (4, 3) world
        for i in range(4):
            segment(centres[k], corners[i], colours[k])
            segment(corners[i], corners[(i + 1) % 4], colours[k])
        top = _unproject(K[k], R[k], t[k], np.array([[(W - 1) / 2, -0.5 - 0.25 * H]]), depth)[0]
        segment(corners[0] + 0.35 * (corners[1] - corners[0]), top, colours[k])
        segment(corners[0] + 0.65 * (corners[1] - corners[0]), top, colours[k])
    # Dots last, so that no line hides them; notes for what cannot be drawn.
    notes = []
    if not _RIG_MM[0] <= rig <= _RIG_MM[1]:
        notes.append(f"cameras {rig:.3g} from the origin (median): translations not in mm?")
    font = max(0.35, min(H, W) / 900)
    step = int(round(20 * font / 0.45))  # text line height
    labels = []
    for k, point, colour, label in [(None, np.zeros(3), _ORIGIN, "origin")] + \
            [(k, centres[k], colours[k], cameras.names[k]) for k in others]:
        x = to_camera(point[None])[0]
        if x[2] <= near:
            notes.append(f"{label}: behind the camera")
            continue
        u, v = (K[view] @ x)[:2] / x[2]
        if not (-0.5 <= u <= W - 0.5 and -0.5 <= v <= H - 0.5):
            notes.append(f"{label}: outside the image, at ({u:.0f}, {v:.0f})")
            continue
        centre = (int(round(u * (1 << _SHIFT))), int(round(v * (1 << _SHIFT))))
        cv2.circle(image, centre, (radius + 1) << _SHIFT, (0, 0, 0), -1, cv2.LINE_AA, _SHIFT)
        cv2.circle(image, centre, radius << _SHIFT, colour, -1, cv2.LINE_AA, _SHIFT)
        above = int(v) - radius - 2
        labels.append((label, (int(u) + radius + 2, above if above > 2 * step else int(v) + radius + step), colour))
    for label, (u, v), colour in labels:
        _text(image, label, (u, v), font, colour)
    for axis, colour in enumerate(_AXES):
        tip = np.zeros(3)
        tip[axis] = 1.08 * length
        x = to_camera(tip[None])[0]
        if x[2] > near:
            u, v = (K[view] @ x)[:2] / x[2]
            if -0.5 <= u <= W - 0.5 and -0.5 <= v <= H - 0.5:
                _text(image, "xyz"[axis], (int(u) - 3, int(v) + 4), font, colour)
    # The title at the top, the notes at the bottom: the middle of the image is where the rig is.
    _text(image, title or cameras.names[view], (4, step - 4), font, (255, 255, 255))
    for i, note in enumerate(reversed(notes)):
        _text(image, note, (4, H - 6 - step * i), font, (80, 200, 255))
    return image, notes


# ----------------------------------------------------------------------------- drawing
def _colours(num: int) -> List[Tuple[int, int, int]]:
    """``num`` saturated BGR colours of evenly spaced hues."""
    hsv = np.array([[[(int(180 * k / max(num, 1)) + 15) % 180, 255, 255] for k in range(num)]], np.uint8)
    return [tuple(int(c) for c in bgr) for bgr in cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0]]


def _unproject(K: np.ndarray, R: np.ndarray, t: np.ndarray, pixels: np.ndarray, depth: float) -> np.ndarray:
    """World points ``(N, 3)`` at camera depth ``depth`` through ``pixels`` ``(N, 2)``: ``R^T (d K^-1 m - t)``."""
    rays = np.concatenate([pixels, np.ones((len(pixels), 1))], axis=1) @ np.linalg.inv(K).T
    return (depth * rays - t) @ R


def _draw_segment(image: np.ndarray, K: np.ndarray, ends: np.ndarray, near: float, colour, width: int) -> None:
    """Draw the segment between camera points ``ends`` ``(2, 3)``, its part behind ``z = near`` cut off."""
    a, b = ends
    if a[2] < near and b[2] < near:
        return
    if a[2] < near or b[2] < near:  # keep the part in front of the camera
        s = (near - a[2]) / (b[2] - a[2])
        cut = a + s * (b - a)
        a, b = (cut, b) if a[2] < near else (a, cut)
    (u0, v0), (u1, v1) = ((K @ p)[:2] / p[2] for p in (a, b))
    H, W = image.shape[:2]
    clipped = _clip(u0, v0, u1, v1, -W, -H, 2 * W, 2 * H)  # keeps the coordinates in int range
    if clipped is None:
        return
    scale = 1 << _SHIFT
    p0, p1 = ((int(round(x * scale)), int(round(y * scale))) for x, y in clipped)
    cv2.line(image, p0, p1, colour, width, cv2.LINE_AA, _SHIFT)


def _clip(u0: float, v0: float, u1: float, v1: float, lo_u: float, lo_v: float, hi_u: float,
          hi_v: float) -> Optional[Tuple[Tuple[float, float], Tuple[float, float]]]:
    """The part of a 2D segment inside a rectangle (Liang-Barsky), or None."""
    du, dv = u1 - u0, v1 - v0
    start, end = 0.0, 1.0
    for p, q in ((-du, u0 - lo_u), (du, hi_u - u0), (-dv, v0 - lo_v), (dv, hi_v - v0)):
        if p == 0:
            if q < 0:
                return None
            continue
        r = q / p
        if p < 0:
            start = max(start, r)
        else:
            end = min(end, r)
        if start > end:
            return None
    return (u0 + start * du, v0 + start * dv), (u0 + end * du, v0 + end * dv)


def _text(image: np.ndarray, text: str, origin: Tuple[int, int], font: float, colour) -> None:
    """``text`` in ``colour`` on a black box (readable on any image), its baseline starting at ``origin``."""
    (width, height), baseline = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, font, 1)
    u, v = origin
    cv2.rectangle(image, (u - 1, v - height - 2), (u + width + 1, v + baseline), (0, 0, 0), -1)
    cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, font, colour, 1, cv2.LINE_AA)


# ----------------------------------------------------------------------------- canvas
def _natural_key(name: str):
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def _canvas(data: str, cameras: Cameras, c: int) -> Tuple[Optional[np.ndarray], str]:
    """Camera ``c``'s first image (or video frame) as darkened, undistorted uint8 BGR, and where it came from."""
    name = cameras.names[c]
    folder = os.path.join(data, name)
    entries = sorted(os.listdir(folder), key=_natural_key) if os.path.isdir(folder) else []
    images = [e for e in entries if os.path.splitext(e)[1].lower() in IMAGE_EXTENSIONS]
    videos = [os.path.join(folder, e) for e in entries if os.path.splitext(e)[1].lower() in VIDEO_EXTENSIONS]
    videos += [path for path in (os.path.join(data, name + ext) for ext in VIDEO_EXTENSIONS) if os.path.isfile(path)]
    if images:
        path = os.path.join(folder, images[0])
        picture = read_image(path)
        picture = np.clip(np.rint(picture * 255), 0, 255).astype(np.uint8)
    elif videos:
        # The sequence's first frame: video frame `frame_offset` (frames grabbed in order: seeking is
        # not frame-exact in every container).
        path, offset = videos[0], cameras.frame_offsets[c]
        capture = cv2.VideoCapture(path)
        ok = all(capture.grab() for _ in range(offset))
        ok, picture = capture.read() if ok else (False, None)
        capture.release()
        if not ok:
            raise DataError(f"{path}#{offset}: cannot read this video frame")
        path = f"{path}#{offset}"
    else:
        return None, "no image (grey canvas)"
    if picture.ndim == 2:
        picture = cv2.cvtColor(picture, cv2.COLOR_GRAY2BGR)
    H, W = cameras.image_size
    if picture.shape[:2] != (H, W):
        raise DataError(f"{path}: image is {picture.shape[1]}x{picture.shape[0]} but cameras.json gives "
                        f"camera {name!r} {W}x{H}")
    how = os.path.relpath(path, data)
    if cameras.dist is not None:
        K, dist = cameras.K[c].double().numpy(), cameras.dist[c].double().numpy()
        picture = cv2.undistort(picture, K, dist)
        how += ", undistorted"
    return (picture * _DIM).astype(np.uint8), how
