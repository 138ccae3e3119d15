"""3D joint errors of a fit against ground truth, as text, JSON and a plot drawn with OpenCV.

The error of a joint is the distance (mm) between its fitted and true positions (the ``joints``
of ``poses.jsonl`` and ``ground_truth.jsonl``, in ``HandModel.joints`` order, the root included).
Per frame: the mean and the max over the joints; overall: the mean over all frames' joints and
the max. Frames are matched by name; every fitted frame needs a truth line.
"""
from __future__ import annotations

import json
import math
from typing import Any, Dict, Sequence

import cv2
import numpy as np

from .poses import PoseFileError

__all__ = ["joint_errors", "format_report", "plot_errors"]


def joint_errors(poses: Sequence[Dict[str, Any]], truth: Sequence[Dict[str, Any]], truth_name: str = "truth"
                 ) -> Dict[str, Any]:
    """Per-frame and overall joint errors.

    Args:
        poses: records of ``poses.jsonl`` (``frame``, ``joints``, optionally ``tracked``).
        truth: records of ``ground_truth.jsonl``.
        truth_name: how to name the truth file in errors.

    Returns:
        ``{"frames": [{"frame", "mean_mm", "max_mm", "tracked"}], "mean_mm", "max_mm",
        "frames_evaluated", "tracked"}``.

    Raises:
        PoseFileError: no poses, a fitted frame missing from the truth, or joint counts that differ.
    """
    if not poses:
        raise PoseFileError("poses: no frames to evaluate")
    truth_by_frame = {r["frame"]: r for r in truth}
    rows, errors = [], []
    for record in poses:
        frame = record["frame"]
        if frame not in truth_by_frame:
            raise PoseFileError(f"{truth_name}: no ground truth for frame {frame!r}")
        fitted, true = np.asarray(record["joints"], float), np.asarray(truth_by_frame[frame]["joints"], float)
        if fitted.shape != true.shape:
            raise PoseFileError(f"{truth_name}: frame {frame}: {len(true)} joints, the fit has {len(fitted)}")
        e = np.linalg.norm(fitted - true, axis=-1)
        errors.append(e)
        rows.append({"frame": frame, "mean_mm": float(e.mean()), "max_mm": float(e.max()),
                     "tracked": bool(record.get("tracked", True))})
    every = np.concatenate(errors)
    return {"frames": rows, "mean_mm": float(every.mean()), "max_mm": float(every.max()),
            "frames_evaluated": len(rows), "tracked": sum(r["tracked"] for r in rows)}


def format_report(result: Dict[str, Any]) -> str:
    """The table of :func:`joint_errors` as text."""
    lines = ["frame        mean_mm   max_mm  tracked"]
    for r in result["frames"]:
        lines.append(f"{r['frame']:<10} {r['mean_mm']:9.2f} {r['max_mm']:8.2f}  {'yes' if r['tracked'] else 'no'}")
    lines.append(f"overall    {result['mean_mm']:9.2f} {result['max_mm']:8.2f}  "
                 f"{result['tracked']}/{result['frames_evaluated']}")
    return "\n".join(lines) + "\n"


def _nice_step(span: float) -> float:
    raw = span / 5
    power = 10 ** math.floor(math.log10(raw))
    return next(m * power for m in (1, 2, 5, 10) if m * power >= raw)


def plot_errors(result: Dict[str, Any], size=(360, 640)) -> np.ndarray:
    """A line plot (BGR uint8, ``size = (H, W)``) of the per-frame mean and max joint errors.

    Frames that were not tracked are shaded grey.
    """
    H, W = size
    image = np.full((H, W, 3), 255, np.uint8)
    left, right, top, bottom = 60, 20, 30, 45
    rows = result["frames"]
    n = len(rows)
    top_value = max(1e-3, max(r["max_mm"] for r in rows)) * 1.05
    step = _nice_step(top_value)
    top_value = step * math.ceil(top_value / step)

    def xy(i: float, value: float):
        x = left + (W - left - right) * (i / max(n - 1, 1))
        y = H - bottom - (H - top - bottom) * value / top_value
        return int(round(x)), int(round(y))

    font, grey = cv2.FONT_HERSHEY_SIMPLEX, (120, 120, 120)
    half = (W - left - right) / max(n - 1, 1) / 2
    for i, r in enumerate(rows):
        if not r["tracked"]:
            x = xy(i, 0)[0]
            cv2.rectangle(image, (int(x - half), top), (int(x + half), H - bottom), (225, 225, 225), -1)
    for k in range(int(round(top_value / step)) + 1):
        value = k * step
        y = xy(0, value)[1]
        cv2.line(image, (left, y), (W - right, y), (235, 235, 235), 1)
        cv2.putText(image, f"{value:g}", (5, y + 4), font, 0.4, grey, 1, cv2.LINE_AA)
    for k in range(0, n, max(1, n // 10)):
        x = xy(k, 0)[0]
        cv2.putText(image, rows[k]["frame"][-4:], (x - 14, H - bottom + 16), font, 0.35, grey, 1, cv2.LINE_AA)
    cv2.rectangle(image, (left, top), (W - right, H - bottom), grey, 1)
    for key, colour in (("max_mm", (40, 40, 220)), ("mean_mm", (200, 90, 20))):
        points = np.array([xy(i, r[key]) for i, r in enumerate(rows)], np.int32)
        cv2.polylines(image, [points], False, colour, 2, cv2.LINE_AA)
        if n == 1:
            cv2.circle(image, tuple(points[0]), 3, colour, -1)
    cv2.putText(image, f"3D joint error (mm) per frame: mean {result['mean_mm']:.2f}, max {result['max_mm']:.2f}",
                (left, 20), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(image, "frame", (W // 2 - 20, H - 10), font, 0.4, grey, 1, cv2.LINE_AA)
    for j, (label, colour) in enumerate((("max", (40, 40, 220)), ("mean", (200, 90, 20)))):
        x = W - right - 110 + 55 * j
        cv2.line(image, (x, top + 12), (x + 18, top + 12), colour, 2)
        cv2.putText(image, label, (x + 21, top + 16), font, 0.4, colour, 1, cv2.LINE_AA)
    return image


def to_json(result: Dict[str, Any]) -> str:
    return json.dumps(result, indent=1) + "\n"
