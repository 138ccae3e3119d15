"""3D joint errors of a fit against ground truth, as text, JSON and a plot (matplotlib, Agg).

The error of a joint is the distance (mm) between its fitted and true positions (the ``joints``
of ``poses.jsonl`` and ``ground_truth.jsonl``, in ``HandModel.joints`` order, the root included).
Per frame: the mean and the max over the joints; overall: the mean over all frames' joints and
the max. Frames are matched by name; every fitted frame needs a truth line.

Ground truth (``--truth FILE``) is a JSON-lines file, one object per frame. ``torchconic synth``
writes ``{"frame": "000000", "state": [26 numbers], "joints": [[x, y, z], ...]}``; only ``frame``
(the frame's name, as in ``poses.jsonl``) and ``joints`` (mm, in the cameras' world frame, one
``[x, y, z]`` per joint in ``HandModel.joints`` order: the root, then each bone's far end in the
hand file's bone order, 26 for the default hand) are needed, so 3D joints from any other source
(a motion-capture system, a rigged mesh's joints mapped to the model's) can be scored without a
state: ``{"frame": "000000", "joints": [[x, y, z], ...]}``. A ``state``, when present, is checked
but not used.
"""
from __future__ import annotations

import json
from typing import Any, Dict, List, Sequence, Tuple

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .poses import JOINT_TRUTH_KEYS, PoseFileError, read_records

__all__ = ["figure_to_bgr", "format_report", "joint_errors", "new_figure", "plot_errors", "read_truth", "to_json"]


def read_truth(path: str) -> List[Dict[str, Any]]:
    """The ground-truth records of ``path``: ``frame`` and ``joints`` per line, ``state`` optional.

    See the module docstring for the format (``ground_truth.jsonl`` of ``torchconic synth``, or
    joints only).

    Raises:
        PoseFileError: one line naming the file, the line and the field.
    """
    return read_records(path, JOINT_TRUTH_KEYS)[0]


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


def new_figure(size: Tuple[int, int] = (360, 640), dpi: int = 100) -> Figure:
    """A matplotlib figure of exactly ``size = (H, W)`` pixels on its own Agg canvas.

    Agg through :class:`~matplotlib.figure.Figure` rather than pyplot: no global state, so a user's
    interactive backend and open figures are left alone.
    """
    H, W = size
    # Agg truncates the size in pixels: half a pixel more keeps float rounding from losing one.
    figure = Figure(figsize=((W + 0.5) / dpi, (H + 0.5) / dpi), dpi=dpi)
    FigureCanvasAgg(figure)
    return figure


def figure_to_bgr(figure: Figure) -> np.ndarray:
    """Render ``figure`` (from :func:`new_figure`) to an (H, W, 3) BGR uint8 image, OpenCV's layout."""
    figure.canvas.draw()
    rgba = np.asarray(figure.canvas.buffer_rgba())
    return np.ascontiguousarray(rgba[..., 2::-1])


def plot_errors(result: Dict[str, Any], size: Tuple[int, int] = (360, 640)) -> np.ndarray:
    """A line plot (BGR uint8, ``size = (H, W)``) of the per-frame mean and max joint errors.

    Args:
        result: :func:`joint_errors`'s result.
        size: (H, W) pixels.

    Returns:
        (H, W, 3) uint8 BGR image; frames that were not tracked are shaded grey.
    """
    rows = result["frames"]
    figure = new_figure(size)
    axes = figure.add_subplot()
    frames = np.arange(len(rows))
    for i, r in enumerate(rows):
        if not r["tracked"]:
            axes.axvspan(i - 0.5, i + 0.5, color="0.88", lw=0)
    marker = "o" if len(rows) == 1 else None  # a single frame is a point, not a line
    axes.plot(frames, [r["max_mm"] for r in rows], color="tab:red", lw=1.8, marker=marker, label="max")
    axes.plot(frames, [r["mean_mm"] for r in rows], color="tab:blue", lw=1.8, marker=marker, label="mean")
    ticks = frames[::max(1, len(rows) // 10)]
    axes.set_xticks(ticks, [rows[k]["frame"][-4:] for k in ticks], fontsize=7)
    axes.tick_params(axis="y", labelsize=7)
    axes.set_xlim(-0.5, max(len(rows) - 0.5, 0.5))
    axes.set_ylim(0, max(1e-3, max(r["max_mm"] for r in rows)) * 1.08)
    axes.grid(axis="y", color="0.92")
    axes.set_xlabel("frame", fontsize=8)
    axes.set_ylabel("3D joint error (mm)", fontsize=8)
    untracked = len(rows) - result["tracked"]
    axes.set_title(f"joint error per frame: mean {result['mean_mm']:.2f} mm, max {result['max_mm']:.2f} mm"
                   + (f" ({untracked} untracked, shaded)" if untracked else ""), fontsize=9)
    axes.legend(fontsize=7, loc="best")
    figure.tight_layout()
    return figure_to_bgr(figure)


def to_json(result: Dict[str, Any]) -> str:
    """:func:`joint_errors`'s result as indented JSON text."""
    return json.dumps(result, indent=1) + "\n"
