"""Calibrations written by other tools, read as :class:`~torchconic.cameras.Cameras` (``torchconic cameras import``).

torchconic's cameras are OpenCV's model: a world point ``X`` has camera coordinates ``x = R X + t``
(world to camera), pixel ``(u, v) ~ K x`` before OpenCV's lens distortion ``dist``, and the centre
of the top-left pixel is ``(u, v) = (0, 0)``. Each reader converts its format to that:

* ``opencv``: one FileStorage YAML/XML file per camera (or OpenCV's stereo sample pair); pose world to
  camera (``R``/``T``); pixel centres at integers; image size optional (``image_width``/``image_height``).
* ``easymocap``: ``intri.yml`` + ``extri.yml``; world to camera; pixel centres at integers; no image size.
* ``anipose``: ``calibration.toml`` (also Pose2Sim's); world to camera (Rodrigues); pixel centres at
  integers; image size from ``size``.
* ``colmap``: ``cameras.txt`` + ``images.txt``; world to camera (quaternion); pixel centre of the
  top-left pixel at ``(0.5, 0.5)``, shifted to ours; image size in the file.

Units: translations stay in the file's units, and torchconic's hand is in mm. EasyMocap and
Pose2Sim write metres, anipose the unit of its board's ``square_length`` (mm when the board was
measured in mm), COLMAP an arbitrary scale unless the model was aligned to known distances. Convert
with :func:`scale_world` (metres to mm: ``scale_world(cameras, 1000.0)``).

torchconic keeps one image size for all cameras; a calibration with several sizes is refused.
Every problem raises :class:`CalibrationFileError` with one line naming the file and the problem.

Example:
    >>> cameras = import_cameras("anipose", ["calibration.toml"])
    >>> scale_world(cameras, 1000.0).save("DATA/cameras.json")  # Pose2Sim's metres to mm
"""
from __future__ import annotations

import logging
import operator
import os
import tomllib
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
import torch

from ..cameras import Cameras
from ..errors import InputFileError, TorchconicError

__all__ = ["CalibrationFileError", "FORMATS", "import_cameras", "read_anipose", "read_colmap", "read_easymocap",
           "read_opencv", "scale_world"]

log = logging.getLogger(__name__)

FORMATS = ("opencv", "easymocap", "anipose", "colmap")
_DIST_LENGTHS = (4, 5, 8, 12, 14)  # the OpenCV distortion models
_ROTATION_TOLERANCE = 1e-6  # as torchconic.cameras: an exact rotation up to rounding
_NEAR_ROTATION = 1e-3  # up to here a matrix written with few decimals is re-orthonormalised (with a warning)


class CalibrationFileError(InputFileError):
    """A calibration file cannot be converted; the one-line message names the file and the problem."""


@dataclass
class _Camera:
    """One camera as read from a file, before the set is assembled (OpenCV convention, file units)."""

    name: str
    K: np.ndarray  # (3, 3), pixel centres at integers
    R: np.ndarray  # (3, 3) world to camera
    t: np.ndarray  # (3,) world to camera
    dist: Optional[np.ndarray]  # (k,) OpenCV order k1 k2 p1 p2 [k3 [k4 k5 k6 ...]], or None
    size: Optional[Tuple[int, int]]  # (H, W), None where the format does not store it
    source: str  # the file (and the entry) for messages


# ----------------------------------------------------------------------------- entry point
def import_cameras(format: str, paths: Sequence[str], image_size: Optional[Tuple[int, int]] = None) -> Cameras:
    """Read a calibration in one of :data:`FORMATS` (see the module docstring for the conventions).

    Args:
        format: ``"opencv"``, ``"easymocap"``, ``"anipose"`` or ``"colmap"``.
        paths: the file or files that format uses (for easymocap and colmap also their folder).
        image_size: ``(H, W)`` in pixels; needed where the files do not give it (easymocap, opencv
            files without ``image_width``/``image_height``), checked against them where they do.

    Returns:
        float64 cameras, world to camera, translations in the file's units (see :func:`scale_world`).

    Raises:
        CalibrationFileError: a file is missing or malformed, or the image size is missing.
        TorchconicError: an unknown format.
    """
    readers: Dict[str, Callable[..., Cameras]] = {"opencv": read_opencv, "easymocap": read_easymocap,
                                                  "anipose": read_anipose, "colmap": read_colmap}
    if format not in readers:
        raise TorchconicError(f"unknown calibration format {format!r}; expected one of {', '.join(FORMATS)}")
    cameras = readers[format](paths, image_size=image_size)
    log.info("read %d cameras (%s) from %s", len(cameras), format, ", ".join(_paths(paths)))
    return cameras


def scale_world(cameras: Cameras, factor: float) -> Cameras:
    """The same cameras in world units ``factor`` times smaller (``t`` times ``factor``; metres to mm: 1000).

    Scaling the world by ``s`` maps ``X`` to ``s X`` and ``x = R X + t`` to ``s x``, which projects to the
    same pixels: only ``t`` changes.
    """
    if not (isinstance(factor, (int, float)) and np.isfinite(factor) and factor > 0):
        raise TorchconicError(f"scale_world: factor must be a positive number, got {factor!r}")
    return Cameras(cameras.K, cameras.R, cameras.t * factor, cameras.image_size, cameras.names, cameras.dist,
                   cameras.frame_offsets)


# ----------------------------------------------------------------------------- readers
def read_opencv(paths: Sequence[str], image_size: Optional[Tuple[int, int]] = None) -> Cameras:
    """OpenCV FileStorage files (YAML, XML or JSON, as ``cv2.FileStorage`` writes them), one per camera.

    Keys: ``camera_matrix`` (3x3), ``distortion_coefficients`` (optional, 4, 5, 8, 12 or 14 numbers),
    ``R`` (3x3 matrix or Rodrigues vector) or ``rvec``, ``T`` or ``tvec``, and optionally
    ``image_width`` and ``image_height``. Matrices may be ``!!opencv-matrix`` nodes or plain lists.
    The camera's name is the file name without its extension.

    Also OpenCV's stereo sample (``stereo_calib.cpp``): ``intrinsics.yml`` with ``M1``, ``D1``, ``M2``,
    ``D2`` and ``extrinsics.yml`` with ``R``, ``T`` (both files, or one file with all keys): cameras
    ``cam1`` (the world frame: ``R = I``, ``T = 0``) and ``cam2`` (``x2 = R x1 + T``); give ``image_size``.

    Convention: OpenCV's (``cv2.solvePnP``, ``cv2.stereoCalibrate``): ``x = R X + T`` world to camera,
    ``T`` in the unit of the calibration target, pixel centres at integers.
    """
    files = _paths(paths)
    contents = [(path, _read_storage(path)) for path in files]
    if all("camera_matrix" not in data for _, data in contents) and any("M1" in data for _, data in contents):
        return _assemble(_opencv_stereo(contents), image_size)
    cameras = []
    for path, data in contents:
        name = os.path.splitext(os.path.basename(path))[0]
        K = _intrinsics(_required(data, path, "camera_matrix"), f"{path}: camera_matrix")
        dist = _distortion(data.get("distortion_coefficients"), f"{path}: distortion_coefficients")
        rotation = _first_key(data, ("R", "rvec"))
        translation = _first_key(data, ("T", "tvec"))
        if rotation is None or translation is None:
            missing = "R (or rvec)" if rotation is None else "T (or tvec)"
            raise CalibrationFileError(f"{path}: no {missing}: the camera's pose (world to camera) is needed, "
                                       "not only its intrinsics")
        R = _rotation(data[rotation], f"{path}: {rotation}")
        t = _vector(data[translation], f"{path}: {translation}")
        size = None
        if "image_width" in data or "image_height" in data:
            size = (_pixels(data.get("image_height"), f"{path}: image_height"),
                    _pixels(data.get("image_width"), f"{path}: image_width"))
        cameras.append(_Camera(name, K, R, t, dist, size, path))
    return _assemble(cameras, image_size)


def _opencv_stereo(contents: List[Tuple[str, Dict[str, Any]]]) -> List[_Camera]:
    """The two cameras of ``stereo_calib.cpp``'s files: camera 1 is the world frame."""
    def find(key: str) -> Tuple[str, Any]:
        found = [(path, data[key]) for path, data in contents if key in data]
        if not found:
            raise CalibrationFileError(f"{', '.join(p for p, _ in contents)}: {key}: missing (stereo calibration "
                                       "M1 D1 M2 D2 R T)")
        return found[0]

    cameras = []
    for i in (1, 2):
        where, M = find(f"M{i}")
        D = next((data[f"D{i}"] for _, data in contents if f"D{i}" in data), None)
        K, dist = _intrinsics(M, f"{where}: M{i}"), _distortion(D, f"{where}: D{i}")
        if i == 1:
            R, t = np.eye(3), np.zeros(3)
        else:
            (r_where, R), (t_where, T) = find("R"), find("T")
            R, t = _rotation(R, f"{r_where}: R"), _vector(T, f"{t_where}: T")
        cameras.append(_Camera(f"cam{i}", K, R, t, dist, None, f"{where}: camera {i}"))
    return cameras


def read_easymocap(paths: Sequence[str], image_size: Optional[Tuple[int, int]] = None) -> Cameras:
    """EasyMocap's ``intri.yml`` and ``extri.yml`` (OpenCV FileStorage YAML), or the folder holding them.

    ``intri.yml``: ``names`` (the camera names), ``K_<name>`` (3x3), ``dist_<name>`` (1x5), and in some
    versions ``H_<name>`` / ``W_<name>``. ``extri.yml``: ``R_<name>`` (Rodrigues vector, preferred as
    EasyMocap does) or ``Rot_<name>`` (3x3), and ``T_<name>`` (3x1). Which file is which is read from
    their keys, so the order of ``paths`` does not matter.

    Convention: ``x = R X + T`` world to camera, ``T`` in metres (EasyMocap's rule), pixel centres at
    integers. The image size is usually not stored: give ``image_size``.
    """
    files = _paths(paths)
    if len(files) == 1 and os.path.isdir(files[0]):
        files = [os.path.join(files[0], "intri.yml"), os.path.join(files[0], "extri.yml")]
    contents = [(path, _read_storage(path)) for path in files]
    intri = [(p, d) for p, d in contents if any(k.startswith("K_") for k in d)]
    extri = [(p, d) for p, d in contents if any(k.startswith("T_") for k in d)]
    if len(intri) != 1 or len(extri) != 1:
        found = "no" if not (intri if len(intri) != 1 else extri) else "several"
        kind = "intri.yml (K_<name> keys)" if len(intri) != 1 else "extri.yml (T_<name> keys)"
        raise CalibrationFileError(f"{', '.join(files)}: {found} {kind} among these files")
    (intri_path, intri_data), (extri_path, extri_data) = intri[0], extri[0]
    names_from, names = (intri_path, intri_data.get("names")) if "names" in intri_data else \
        (extri_path, extri_data.get("names"))
    if not isinstance(names, list) or not names or not all(isinstance(n, (str, int)) for n in names):
        raise CalibrationFileError(f"{names_from}: names: expected a list of camera names")
    cameras = []
    for name in (str(n) for n in names):
        K = _intrinsics(_required(intri_data, intri_path, f"K_{name}"), f"{intri_path}: K_{name}")
        dist = _distortion(intri_data.get(f"dist_{name}"), f"{intri_path}: dist_{name}")
        rotation = _first_key(extri_data, (f"R_{name}", f"Rot_{name}"))
        if rotation is None:
            raise CalibrationFileError(f"{extri_path}: R_{name} (or Rot_{name}): missing")
        R = _rotation(extri_data[rotation], f"{extri_path}: {rotation}")
        t = _vector(_required(extri_data, extri_path, f"T_{name}"), f"{extri_path}: T_{name}")
        size = None
        if f"H_{name}" in intri_data or f"W_{name}" in intri_data:
            size = (_pixels(intri_data.get(f"H_{name}"), f"{intri_path}: H_{name}"),
                    _pixels(intri_data.get(f"W_{name}"), f"{intri_path}: W_{name}"))
        cameras.append(_Camera(name, K, R, t, dist, size, f"{intri_path}: camera {name!r}"))
    return _assemble(cameras, image_size)


def read_anipose(paths: Sequence[str], image_size: Optional[Tuple[int, int]] = None) -> Cameras:
    """anipose (aniposelib ``CameraGroup.dump``) or Pose2Sim ``calibration.toml``.

    One table per camera (every table but ``[metadata]``, in file order): ``name`` (default: the
    table's key), ``size = [W, H]``, ``matrix`` (3x3), ``distortions`` (4 or 5 numbers),
    ``rotation`` (Rodrigues vector) and ``translation``; ``fisheye = true`` is not supported.

    Convention: OpenCV's, ``x = R(rotation) X + translation`` world to camera, pixel centres at
    integers; translations in the board's unit for anipose (its ``square_length``), metres for Pose2Sim.
    """
    files = _paths(paths)
    if len(files) != 1:
        raise CalibrationFileError(f"{', '.join(files)}: expected one calibration.toml")
    path = files[0]
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise CalibrationFileError(f"{path}: no such file") from None
    except OSError as err:
        raise CalibrationFileError(f"{path}: cannot read: {err.strerror or err}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise CalibrationFileError(f"{path}: invalid TOML: {' '.join(str(err).split())}") from None
    cameras = []
    for key, table in data.items():
        if key == "metadata" or not isinstance(table, dict):
            continue
        where = f"{path}: [{key}]"
        if table.get("fisheye", False) is not False:
            raise CalibrationFileError(f"{where}: fisheye cameras are not supported (OpenCV's pinhole model only)")
        name = table.get("name", key)
        if not isinstance(name, str):
            raise CalibrationFileError(f"{where}.name: expected a string, got {name!r}")
        size = table.get("size")
        if not isinstance(size, list) or len(size) != 2:
            raise CalibrationFileError(f"{where}.size: expected [width, height], got {size!r}")
        size = (_pixels(size[1], f"{where}.size[1]"), _pixels(size[0], f"{where}.size[0]"))
        K = _intrinsics(_required(table, where, "matrix", "."), f"{where}.matrix")
        dist = _distortion(table.get("distortions"), f"{where}.distortions")
        R = _rotation(_required(table, where, "rotation", "."), f"{where}.rotation", rodrigues_only=True)
        t = _vector(_required(table, where, "translation", "."), f"{where}.translation")
        cameras.append(_Camera(name, K, R, t, dist, size, where))
    if not cameras:
        raise CalibrationFileError(f"{path}: no camera tables ([cam_0] ...)")
    return _assemble(cameras, image_size)


# COLMAP model -> (parameter names, how they map to fx, fy, cx, cy and the OpenCV dist vector)
_COLMAP_MODELS = {
    "SIMPLE_PINHOLE": ("f cx cy", lambda p: (p[0], p[0], p[1], p[2], None)),
    "PINHOLE": ("fx fy cx cy", lambda p: (p[0], p[1], p[2], p[3], None)),
    "SIMPLE_RADIAL": ("f cx cy k", lambda p: (p[0], p[0], p[1], p[2], [p[3], 0.0, 0.0, 0.0])),
    "RADIAL": ("f cx cy k1 k2", lambda p: (p[0], p[0], p[1], p[2], [p[3], p[4], 0.0, 0.0])),
    "OPENCV": ("fx fy cx cy k1 k2 p1 p2", lambda p: (p[0], p[1], p[2], p[3], list(p[4:8]))),
    "FULL_OPENCV": ("fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6", lambda p: (p[0], p[1], p[2], p[3], list(p[4:12]))),
}


def read_colmap(paths: Sequence[str], image_size: Optional[Tuple[int, int]] = None) -> Cameras:
    """A COLMAP text model: ``cameras.txt`` and ``images.txt`` (or the folder holding them).

    ``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`` with MODEL one of SIMPLE_PINHOLE,
    PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV (COLMAP's radial and OpenCV models are
    OpenCV's distortion). ``images.txt``: two lines per image, ``IMAGE_ID QW QX QY QZ TX TY TZ
    CAMERA_ID NAME`` then its 2D points (ignored). Each image is one torchconic camera, named by the
    folder of NAME when it has one (``cam0/000000.png`` -> ``cam0``), else by NAME without extension.

    Convention: the quaternion ``(QW, QX, QY, QZ)`` and ``T`` are world to camera, ``x = R(q) X + T``, in
    the reconstruction's (arbitrary) scale. COLMAP puts the centre of the top-left pixel at
    ``(0.5, 0.5)``, torchconic (as OpenCV) at ``(0, 0)``: the principal point is moved by -0.5 pixel.
    """
    files = _paths(paths)
    if len(files) == 1 and os.path.isdir(files[0]):
        files = [os.path.join(files[0], "cameras.txt"), os.path.join(files[0], "images.txt")]
    by_name = {os.path.basename(p): p for p in files}
    if len(files) != 2 or set(by_name) != {"cameras.txt", "images.txt"}:
        raise CalibrationFileError(f"{', '.join(files)}: expected COLMAP's cameras.txt and images.txt "
                                   "(or their folder)")
    intrinsics = _colmap_cameras(by_name["cameras.txt"])
    path = by_name["images.txt"]
    cameras = []
    for number, fields in _colmap_images(path):
        where = f"{path}: line {number}"
        if len(fields) < 10:
            raise CalibrationFileError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")
        q = _floats(fields[1:5], f"{where}: QW QX QY QZ")
        t = _floats(fields[5:8], f"{where}: TX TY TZ")
        if fields[8] not in intrinsics:
            raise CalibrationFileError(f"{where}: CAMERA_ID {fields[8]} is not in {by_name['cameras.txt']}")
        K, dist, size = intrinsics[fields[8]]
        image = " ".join(fields[9:])
        folder, file = os.path.split(image.replace("\\", "/"))
        name = os.path.basename(folder) if folder else os.path.splitext(file)[0]
        cameras.append(_Camera(name, K, _quaternion_to_rotation(q, f"{where}: QW QX QY QZ"), t, dist, size,
                               f"{where} ({image})"))
    if not cameras:
        raise CalibrationFileError(f"{path}: no images")
    return _assemble(cameras, image_size)


def _colmap_cameras(path: str) -> Dict[str, Tuple[np.ndarray, Optional[np.ndarray], Tuple[int, int]]]:
    """CAMERA_ID -> (K with pixel centres at integers, OpenCV dist or None, (H, W)) of ``cameras.txt``."""
    cameras = {}
    for number, line in enumerate(_read_lines(path), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        where = f"{path}: line {number}"
        if len(fields) < 4:
            raise CalibrationFileError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS...")
        camera_id, model = fields[0], fields[1]
        if model not in _COLMAP_MODELS:
            raise CalibrationFileError(f"{where}: unsupported camera model {model} (supported: "
                                       f"{', '.join(_COLMAP_MODELS)})")
        names, convert = _COLMAP_MODELS[model]
        params = _floats(fields[4:], f"{where}: {model} parameters")
        if len(params) != len(names.split()):
            raise CalibrationFileError(f"{where}: {model} has {len(names.split())} parameters ({names}), "
                                       f"got {len(params)}")
        size = (_pixels(_number(fields[3]), f"{where}: HEIGHT"), _pixels(_number(fields[2]), f"{where}: WIDTH"))
        fx, fy, cx, cy, dist = convert(params)
        K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])  # pixel centre (0.5, 0.5) -> 0
        cameras[camera_id] = (_intrinsics(K, f"{where}: {model} parameters"),
                              None if dist is None else np.array(dist, dtype=np.float64), size)
    return cameras


def _colmap_images(path: str):
    """``(line number, fields)`` of each image line of ``images.txt``; the line after it (its 2D
    points, possibly empty) is skipped, as COLMAP's own reader does."""
    lines = _read_lines(path)
    number = 0
    while number < len(lines):
        fields = lines[number].split()
        number += 1
        if fields and not fields[0].startswith("#"):
            yield number, fields
            number += 1  # POINTS2D[] as (X, Y, POINT3D_ID)


def _quaternion_to_rotation(q: np.ndarray, where: str) -> np.ndarray:
    """The rotation matrix of a Hamilton quaternion ``(w, x, y, z)`` (COLMAP's ``qvec2rotmat``), normalised."""
    norm = np.linalg.norm(q)
    if not norm > 1e-6:
        raise CalibrationFileError(f"{where}: not a rotation quaternion (norm {norm:.3g})")
    w, x, y, z = q / norm
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


# ----------------------------------------------------------------------------- assembling
def _assemble(cameras: List[_Camera], image_size: Optional[Tuple[int, int]]) -> Cameras:
    """One float64 :class:`Cameras` of one image size from the cameras read."""
    seen: Dict[str, str] = {}
    for c in cameras:
        if not c.name or "/" in c.name or "\\" in c.name or c.name in (".", ".."):
            raise CalibrationFileError(f"{c.source}: camera name {c.name!r} cannot be a folder name")
        if c.name in seen:
            raise CalibrationFileError(f"{c.source}: camera name {c.name!r} already used by {seen[c.name]}")
        seen[c.name] = c.source
    sized = [c for c in cameras if c.size is not None]
    if image_size is not None:
        size = _given_size(image_size)
        for c in sized:
            if c.size != size:
                raise CalibrationFileError(f"{c.source}: image size {_wxh(c.size)} differs from the given "
                                           f"{_wxh(size)}")
    elif sized:
        size = sized[0].size
        for c in sized[1:]:
            if c.size != size:
                raise CalibrationFileError(f"{c.source}: image size {_wxh(c.size)} differs from {sized[0].source}'s "
                                           f"{_wxh(size)} (torchconic needs one image size for all cameras)")
    else:
        raise CalibrationFileError(f"{cameras[0].source}: the file gives no image size: pass it "
                                   "(image_size=(H, W), or --size WxH)")
    dist = None
    if any(c.dist is not None for c in cameras):
        # Zero-padding gives the same OpenCV model (as Cameras.load does); missing dist is no distortion.
        k = max(len(c.dist) for c in cameras if c.dist is not None)
        dist = np.zeros((len(cameras), k))
        for i, c in enumerate(cameras):
            if c.dist is not None:
                dist[i, :len(c.dist)] = c.dist
    try:
        return Cameras(torch.from_numpy(np.stack([c.K for c in cameras])),
                       torch.from_numpy(np.stack([c.R for c in cameras])),
                       torch.from_numpy(np.stack([c.t for c in cameras])), size, [c.name for c in cameras],
                       None if dist is None else torch.from_numpy(dist))
    except TorchconicError as err:  # every field was checked above; this names the files all the same
        raise CalibrationFileError(f"{', '.join(sorted({c.source for c in cameras}))}: {err}") from None


def _paths(paths: Sequence[str]) -> List[str]:
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [os.fspath(p) for p in paths]
    if not paths:
        raise TorchconicError("import_cameras: no calibration file given")
    return paths


def _given_size(image_size: Any) -> Tuple[int, int]:
    try:
        height, width = (None if isinstance(v, bool) else operator.index(v) for v in image_size)
        if height > 0 and width > 0:
            return height, width
    except (TypeError, ValueError):
        pass
    raise TorchconicError(f"image_size: expected (H, W) positive integers, got {image_size!r}")


def _wxh(size: Tuple[int, int]) -> str:
    return f"{size[1]}x{size[0]}"


# ----------------------------------------------------------------------------- values
def _array(value: Any, where: str) -> np.ndarray:
    """Finite float64 numbers of any shape from a matrix node, a (nested) list or a number."""
    try:
        if isinstance(value, bool) or value is None or isinstance(value, (str, dict)):
            raise TypeError
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationFileError(f"{where}: expected numbers, got {_shown(value)}") from None
    if not np.isfinite(array).all():
        raise CalibrationFileError(f"{where}: expected finite numbers, got {_shown(value)}")
    return array


def _intrinsics(value: Any, where: str) -> np.ndarray:
    K = _array(value, where)
    if K.shape != (3, 3):
        raise CalibrationFileError(f"{where}: expected a 3x3 matrix, got shape {list(K.shape)}")
    if K[2].tolist() != [0.0, 0.0, 1.0] or K[1, 0] != 0.0:
        raise CalibrationFileError(f"{where}: not a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]: "
                                   f"{K.tolist()}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise CalibrationFileError(f"{where}: focal lengths must be positive, got fx={K[0, 0]:g}, fy={K[1, 1]:g}")
    return K


def _vector(value: Any, where: str) -> np.ndarray:
    v = _array(value, where)
    if v.size != 3:
        raise CalibrationFileError(f"{where}: expected 3 numbers, got shape {list(v.shape)}")
    return v.reshape(3)


def _rotation(value: Any, where: str, rodrigues_only: bool = False) -> np.ndarray:
    """A world-to-camera rotation matrix from a Rodrigues vector (3 numbers) or a 3x3 matrix.

    A 3x3 matrix that is a rotation only up to ``_NEAR_ROTATION`` (written with few decimals) is
    replaced by the nearest rotation, with a warning.
    """
    R = _array(value, where)
    if R.size == 3:
        return cv2.Rodrigues(R.reshape(3, 1))[0]
    if rodrigues_only or R.shape != (3, 3):
        expected = "a Rodrigues vector (3 numbers)" + ("" if rodrigues_only else " or a 3x3 rotation matrix")
        raise CalibrationFileError(f"{where}: expected {expected}, got shape {list(R.shape)}")
    error = max(np.abs(R.T @ R - np.eye(3)).max(), abs(np.linalg.det(R) - 1.0))
    if error <= _ROTATION_TOLERANCE:
        return R
    if error > _NEAR_ROTATION:
        raise CalibrationFileError(f"{where}: not a rotation matrix (|R^T R - I|, |det R - 1| up to {error:.2g})")
    U, _, Vt = np.linalg.svd(R)
    log.warning("%s: rotation off by %.2g (rounded?): replaced by the nearest rotation", where, error)
    return U @ Vt


def _distortion(value: Any, where: str) -> Optional[np.ndarray]:
    if value is None:
        return None
    dist = _array(value, where).reshape(-1)
    if dist.size == 0:
        return None
    if dist.size not in _DIST_LENGTHS:
        raise CalibrationFileError(f"{where}: expected 4, 5, 8, 12 or 14 OpenCV coefficients, got {dist.size}")
    return dist


def _pixels(value: Any, where: str) -> int:
    """A positive pixel count; integral floats (Pose2Sim's ``1920.0``) are accepted."""
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0 and float(value).is_integer():
        return int(value)
    raise CalibrationFileError(f"{where}: expected a positive whole number of pixels, got {_shown(value)}")


def _number(text: str) -> Any:
    try:
        return float(text)
    except ValueError:
        return text


def _floats(fields: Sequence[str], where: str) -> np.ndarray:
    try:
        values = np.array([float(f) for f in fields], dtype=np.float64)
    except ValueError:
        raise CalibrationFileError(f"{where}: expected numbers, got {' '.join(fields)!r}") from None
    if not np.isfinite(values).all():
        raise CalibrationFileError(f"{where}: expected finite numbers, got {' '.join(fields)!r}")
    return values


def _shown(value: Any, limit: int = 60) -> str:
    text = " ".join(repr(value.tolist() if isinstance(value, np.ndarray) else value).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _required(data: Dict[str, Any], where: str, key: str, separator: str = ": ") -> Any:
    if key not in data:
        raise CalibrationFileError(f"{where}{separator}{key}: missing")
    return data[key]


def _first_key(data: Dict[str, Any], keys: Sequence[str]) -> Optional[str]:
    return next((k for k in keys if k in data), None)


# ----------------------------------------------------------------------------- files
def _read_lines(path: str) -> List[str]:
    try:
        with open(path, encoding="utf-8") as f:
            return f.read().splitlines()
    except FileNotFoundError:
        raise CalibrationFileError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise CalibrationFileError(f"{path}: cannot read: {getattr(err, 'strerror', None) or err}") from None


def _read_storage(path: str) -> Dict[str, Any]:
    """The top-level entries of an OpenCV FileStorage file as Python values (matrices as arrays)."""
    if not os.path.isfile(path):
        raise CalibrationFileError(f"{path}: no such file")
    if os.path.getsize(path) == 0:
        raise CalibrationFileError(f"{path}: empty file")
    try:
        storage = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
        try:
            root = storage.root()
            if not storage.isOpened() or not root.isMap():
                raise CalibrationFileError(f"{path}: not an OpenCV FileStorage file of named entries")
            return {key: _node_value(root.getNode(key)) for key in root.keys()}
        finally:
            storage.release()
    except (cv2.error, SystemError) as err:  # a parse error reaches Python as a SystemError from cv2.error
        cause = err if isinstance(err, cv2.error) else err.__cause__ or err
        text = " ".join(str(cause).split())
        raise CalibrationFileError(f"{path}: cannot parse: {text.split('error: ', 1)[-1]}") from None


def _node_value(node: "cv2.FileNode") -> Any:
    if node.isMap():
        keys = node.keys()
        if "dt" in keys and "data" in keys:  # !!opencv-matrix or !!opencv-nd-matrix
            return np.asarray(node.mat(), dtype=np.float64)
        return {key: _node_value(node.getNode(key)) for key in keys}
    if node.isSeq():
        return [_node_value(node.at(i)) for i in range(node.size())]
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return node.real()
    if node.isString():
        return node.string()
    return None
