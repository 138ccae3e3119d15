"""Overlays of a fit: the model's contours on the input, and a shaded view of the ellipsoid hand.

For every frame of ``poses.jsonl`` and every camera, :func:`write_overlays` writes
``OUT/overlay/<camera>/<frame>.png``: on the left the (undistorted) input image with the
fitted model drawn on it (each ellipsoid's projected ellipse in thin cyan, the outline of the
whole silhouette in green; red for a frame that was not tracked), on the right the fitted
ellipsoids seen from the same camera, ray-cast from their dual quadrics and shaded (the paper's
Fig. 1b). The frames of each camera also become ``OUT/overlay/<camera>.mp4``. Images smaller
than 240 rows are drawn at an integer multiple of their size (the ray-cast at that resolution).
"""
from __future__ import annotations

import math
import os
from typing import Callable, Dict, List, Optional, Sequence

import cv2
import numpy as np
import torch

from ..cameras import Cameras
from ..ellipsoids import dual_quadric_to_ellipsoid
from ..renderer import SilhouetteRenderer
from .dataset import DataError, Dataset, write_image

__all__ = ["as_bgr", "draw_label", "draw_model", "ellipsoid_colours", "raycast", "write_overlays"]

# BGR colours per finger, the palm and wrist grey.
_PALETTE = {"thumb": (80, 80, 230), "index": (60, 170, 240), "middle": (60, 220, 220), "ring": (90, 200, 90),
            "little": (220, 150, 70)}
_PALM = (185, 185, 185)
_BACKGROUND = (40, 40, 40)


def ellipsoid_colours(hand) -> torch.Tensor:
    """(E, 3) BGR colours in [0, 1], by the finger named in each ellipsoid's bone name."""
    colours = []
    for b in hand.ellipsoid_bone.tolist():
        name = hand.bone_names[b]
        colours.append(next((c for finger, c in _PALETTE.items() if finger in name), _PALM))
    return torch.tensor(colours, dtype=torch.float64) / 255.0


@torch.no_grad()
def raycast(dual_quadrics: torch.Tensor, cameras: Cameras, colours: torch.Tensor,
            masks: Optional[np.ndarray] = None, background=_BACKGROUND) -> np.ndarray:
    """Shaded images of ellipsoids, ray-cast per pixel.

    Each pixel's ray ``X(s) = o + s d`` meets ellipsoid ``(m, S)`` (from the dual quadric,
    :func:`~torchconic.ellipsoids.dual_quadric_to_ellipsoid`) where ``(X - m)^T S^-1 (X - m) = 1``;
    the nearest hit in front of the camera wins and is shaded with its normal ``S^-1 (X - m)``:
    ambient plus a light at the camera plus a light from above.

    Args:
        dual_quadrics: (E, 4, 4) one body's ellipsoids.
        cameras: C cameras.
        colours: (E, 3) BGR in [0, 1].
        masks: optional (C, H, W) bool, the pixels to cast (e.g. the rendered silhouettes: a ray
            meets an ellipsoid exactly where its conic covers the pixel); default all.

    Returns:
        (C, H, W, 3) uint8 BGR images.
    """
    centre, shape = dual_quadric_to_ellipsoid(dual_quadrics.double().cpu())
    A = torch.linalg.inv(shape)  # (E, 3, 3)
    H, W = cameras.image_size
    rows, cols = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                                indexing="ij")
    pixels = torch.stack([cols, rows, torch.ones_like(rows)], -1).reshape(-1, 3)  # (P, 3), (u, v) = (j, i)
    K, R = cameras.K.double().cpu(), cameras.R.double().cpu()
    origins = cameras.centers().double().cpu()
    up = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)  # the image's up (-v), in camera coordinates
    bg = torch.tensor(background, dtype=torch.float64) / 255.0
    images = []
    for c in range(len(cameras)):
        keep = torch.ones(H * W, dtype=torch.bool) if masks is None else torch.as_tensor(masks[c]).reshape(-1)
        d = pixels[keep] @ torch.linalg.inv(K[c]).T @ R[c]  # (P, 3) world ray directions: R^T K^-1 m
        d = d / d.norm(dim=-1, keepdim=True)
        q = origins[c] - centre  # (E, 3)
        Ad = torch.einsum("eij,pj->pei", A, d)  # (P, E, 3)
        a = (Ad * d[:, None]).sum(-1)  # (P, E)
        b = (Ad * q[None]).sum(-1)
        cq = torch.einsum("ei,eij,ej->e", q, A, q) - 1.0
        disc = b * b - a * cq
        s = (-b - disc.clamp_min(0).sqrt()) / a
        s = torch.where((disc >= 0) & (s > 0), s, torch.full_like(s, math.inf))
        depth, winner = s.min(-1)
        hit = torch.isfinite(depth)
        point = origins[c] + depth.clamp(max=1e9)[:, None] * d  # (P, 3)
        normal = torch.einsum("pij,pj->pi", A[winner], point - centre[winner])
        normal = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        light = 0.25 + 0.55 * (-(normal * d).sum(-1)).clamp_min(0) + 0.3 * (normal @ (R[c].T @ up)).clamp_min(0)
        image = bg.repeat(H * W, 1)
        image[keep] = torch.where(hit[:, None], colours[winner] * light[:, None].clamp(max=1.0), bg)
        images.append((image.reshape(H, W, 3).numpy() * 255).round().astype(np.uint8))
    return np.stack(images)


def as_bgr(image: np.ndarray, scale: int = 1) -> np.ndarray:
    """An input image (H, W) or (H, W, 3) in [0, 1] as (H * scale, W * scale, 3) uint8 BGR
    (nearest-neighbour upscaling)."""
    image = np.clip(np.rint(image * 255), 0, 255).astype(np.uint8)
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if scale > 1:
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    return image


def draw_model(image: np.ndarray, conics, outline: np.ndarray, tracked: bool = True) -> None:
    """Each projected ellipse (thin cyan) and the silhouette's outline (green; red when not ``tracked``) on
    ``image`` (H, W, 3) uint8 BGR, in place.

    Args:
        conics: one camera's ``(centers (E, 2), covariances (E, 2, 2), valid (E,))`` numpy arrays, in
            ``image``'s pixels (e.g. :meth:`~torchconic.renderer.SilhouetteRenderer.conics` of a renderer
            for cameras at its size).
        outline: (H, W) bool, the model's silhouette in that camera.
    """
    shift = 4  # cv2 sub-pixel drawing: coordinates times 2^shift
    centers, covs, valid = conics
    for m, cov, ok in zip(centers, covs, valid):
        if not ok:
            continue
        evals, evecs = np.linalg.eigh(cov)
        axes = np.sqrt(np.clip(evals, 0, None))
        angle = math.degrees(math.atan2(evecs[1, 1], evecs[0, 1]))
        cv2.ellipse(image, (int(round(m[0] * 2 ** shift)), int(round(m[1] * 2 ** shift))),
                    (int(round(axes[1] * 2 ** shift)), int(round(axes[0] * 2 ** shift))), angle, 0, 360,
                    (200, 200, 0), 1, cv2.LINE_AA, shift)
    contours, _ = cv2.findContours(outline.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(image, contours, -1, (0, 220, 0) if tracked else (0, 0, 230), 2, cv2.LINE_AA)


def draw_label(image: np.ndarray, text: str, colour=(255, 255, 255)) -> None:
    """``text`` in the top left corner of ``image`` (BGR, in place), outlined in black to read on any background."""
    cv2.putText(image, text, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(image, text, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)


def write_overlays(dataset: Dataset, records: Sequence[Dict], hand, out: str, fps: float = 25.0,
                   progress: Optional[Callable[[int, int], None]] = None) -> Dict[str, List[str]]:
    """Write the overlay PNGs and one MP4 per camera (see the module docstring).

    Args:
        dataset: the data the poses were fitted to.
        records: ``poses.jsonl`` records (their ``frame`` must be frames of ``dataset``).
        hand: the fitted :class:`~torchconic.hand.HandModel`.
        out: folder for ``overlay/`` (usually the fit's output folder).

    Returns:
        ``{"png": [...], "mp4": [...]}`` paths written.
    """
    index = {name: i for i, name in enumerate(dataset.frames)}
    for record in records:
        if record["frame"] not in index:
            raise DataError(f"poses: frame {record['frame']!r} is not a frame of {dataset.root}")
        if len(record["state"]) != hand.num_dof:
            raise DataError(f"poses: frame {record['frame']}: state has {len(record['state'])} entries, "
                            f"the hand has {hand.num_dof}")
    cameras = dataset.cameras
    scale = max(1, math.ceil(240 / cameras.height))
    big = cameras.upsampled(scale)
    renderer = SilhouetteRenderer(hand, big)
    colours = ellipsoid_colours(hand)
    folder = os.path.join(out, "overlay")
    written: Dict[str, List[str]] = {"png": [], "mp4": []}
    writers = []
    for name in cameras.names:
        os.makedirs(os.path.join(folder, name), exist_ok=True)
        path = os.path.join(folder, f"{name}.mp4")
        writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (2 * big.width, big.height))
        if not writer.isOpened():
            raise DataError(f"{path}: cannot open an MP4 writer (OpenCV without the mp4v codec?)")
        writers.append(writer)
        written["mp4"].append(path)
    try:
        for k, record in enumerate(records):
            f = index[record["frame"]]
            x = torch.tensor([record["state"]], dtype=torch.float64)
            with torch.no_grad():
                outline = (renderer(x)[0] > 0).numpy()
                conics = renderer.conics(x)
            shaded = raycast(hand.dual_quadrics(x)[0], big, colours, outline)
            for c, name in enumerate(cameras.names):
                left = as_bgr(dataset.image(c, f), scale)
                draw_model(left, (conics.center[0, c].numpy(), conics.covariance[0, c].numpy(),
                                   conics.valid[0, c].numpy()), outline[c], record.get("tracked", True))
                right = shaded[c].copy()
                tracked = record.get("tracked", True)
                draw_label(left, f"{name} {record['frame']}" + ("" if tracked else " not tracked"),
                       (255, 255, 255) if tracked else (80, 80, 255))
                draw_label(right, "model")
                panel = np.concatenate([left, right], axis=1)
                path = os.path.join(folder, name, f"{record['frame']}.png")
                write_image(path, panel)
                written["png"].append(path)
                writers[c].write(panel)
            if progress:
                progress(k + 1, len(records))
    finally:
        for writer in writers:
            writer.release()
    return written
