"""``torchconic calibrate DATA --out HAND.json``: the user's hand from a data folder (:func:`calibrate_folder`).

Steps: open the data folder; track every frame with the base hand (the default hand or
``--hand BASE``) exactly as ``torchconic fit`` does (:func:`~torchconic.app.tracking.track_sequence`,
default :class:`~torchconic.app.tracking.TrackOptions`); choose the frames; fit the shape and
those frames' poses jointly (:func:`torchconic.calibration.calibrate`); write the calibrated hand
file, which has the base hand's bones and ellipsoids in the same order and is used as
``torchconic fit DATA OUT --hand HAND.json``.

**Frames.** ``frames=None`` chooses :data:`DEFAULT_FRAMES` (10) diverse ones automatically:
among the tracked frames whose every camera's IoU (model against data silhouette) is at least
:data:`MIN_IOU` (if fewer than the count pass, the best-fitting others fill up), farthest-point sampling on the
joint angles (the state without the root position), from the best-fitting frame. ``frames`` may
also be a count (that many chosen the same way), a list of frame names, or a string: a count
(``"12"``) or comma-separated names (``"000003,000010"``); a list of strings is read as those
strings joined by commas (a command line's words, ``["12"]`` or ``["000003", "000010"]``).
Named frames whose silhouettes are empty in some camera are dropped (logged).

**Cost.** Every frame up to the last one needed is tracked (all of them for a count): for a long
recording, name the frames (``--frames``) near its start, or cut the folder.

**Pieces** (for silhouettes in memory, e.g. a live stream or ``scripts/reproduce_paper.py
--calibrate``): :func:`select_frames` (the automatic choice above, on the tracker's
:class:`~torchconic.app.tracking.FrameFit` list), :func:`fit_shape` (``calibrate`` with the profile
for binary or alpha images) and :func:`calibrate_sequence` (track, choose, fit: what
:func:`calibrate_folder` does, without files).

**Base hand.** Calibration needs the default hand's bone tree (its 25 bone names and parents):
the shape parameters name its bones (:mod:`torchconic.calibration`).
"""
from __future__ import annotations

import logging
import os
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Union

import numpy as np
import torch

from ..calibration import BINARY_PROFILE, CalibrationError, CalibrationOptions, CalibrationResult, calibrate
from ..hand import HandModel
from ..raster import RenderSettings
from ..renderer import SilhouetteRenderer
from .dataset import Dataset
from .tracking import FrameFit, TrackOptions, Tracker, track_sequence

__all__ = ["CalibrationError", "DEFAULT_FRAMES", "MIN_FRAMES", "MIN_IOU", "calibrate_folder", "calibrate_sequence",
           "choose_frames", "fit_shape", "select_frames"]

log = logging.getLogger(__name__)

DEFAULT_FRAMES = 10
MIN_FRAMES = 3
MIN_IOU = 0.7  # frames tracked worse than this in some camera are not chosen (a lost frame would mislead the shape)


def choose_frames(states: torch.Tensor, count: int, first: int = 0) -> List[int]:
    """Farthest-point sampling: ``count`` rows of ``states`` (N, D) far apart on the joint angles.

    Args:
        states: (N, D) poses; the first 3 entries (the root position) are left out of the distance.
        count: how many (all N when N <= count).
        first: the row to start from.

    Returns:
        the chosen rows, sorted.
    """
    angles = states[:, 3:].double()
    chosen = [first]
    distance = (angles - angles[first]).norm(dim=-1)
    while len(chosen) < min(count, states.shape[0]):
        k = int(distance.argmax())
        chosen.append(k)
        distance = torch.minimum(distance, (angles - angles[k]).norm(dim=-1))
    return sorted(chosen)


def _check_base(base: HandModel, source: str) -> None:
    default = HandModel.default()
    if base.bone_names != default.bone_names or base.parents.tolist() != default.parents.tolist():
        raise CalibrationError(f"{source}: its bones differ from the default hand's ({base.num_bones} bones, "
                               f"expected the default's {default.num_bones} with the same names and parents); "
                               "calibration fits the default hand's bone tree")


def _frame_request(frames, names: Sequence[str], data: str) -> Union[int, List[str]]:
    """``frames`` as a count or a list of known frame names (see the module docstring)."""
    if frames is None:
        return DEFAULT_FRAMES
    if isinstance(frames, (list, tuple)) and all(isinstance(f, str) for f in frames):
        frames = ",".join(frames)  # a command line's words: "10", or names, with or without commas
    if isinstance(frames, str):
        text = frames.strip()
        count = text.isdigit() and text not in names
        frames = int(text) if count else [f.strip() for f in text.split(",") if f.strip()]
    if isinstance(frames, bool) or not isinstance(frames, (int, list, tuple)):
        raise CalibrationError(f"frames: expected a count or a list of frame names, got {frames!r}")
    if isinstance(frames, int):
        if frames < MIN_FRAMES:
            raise CalibrationError(f"frames: need at least {MIN_FRAMES} frames to calibrate, got {frames}")
        return frames
    frames = [str(f) for f in frames]
    unknown = [f for f in frames if f not in names]
    if unknown:
        raise CalibrationError(f"{data}: no frame named {unknown[0]!r} (frames are named like {names[0]!r})")
    if len(set(frames)) < MIN_FRAMES:
        raise CalibrationError(f"frames: need at least {MIN_FRAMES} different frames to calibrate, "
                               f"got {len(set(frames))}")
    return list(dict.fromkeys(frames))


def _iou(hand: HandModel, cameras, targets: torch.Tensor, states: torch.Tensor) -> float:
    """Mean over frames and cameras of the model's silhouette IoU against ``targets`` (F, C, H, W)."""
    with torch.no_grad():
        model = SilhouetteRenderer(hand, cameras.to("cpu", torch.float64))(states.double()) > 0
    data = targets > 0.5
    inter, union = (model & data).flatten(2).sum(-1), (model | data).flatten(2).sum(-1)
    return float((inter.double() / union.clamp_min(1).double()).mean())


def select_frames(fits: Sequence[FrameFit], count: int, source: str = "the sequence") -> List[int]:
    """The ``count`` frames (indices into ``fits``) that :func:`calibrate_folder` calibrates on.

    Among the tracked frames whose every camera's IoU is at least :data:`MIN_IOU` (if fewer than
    ``count`` pass, the best-fitting others fill up), farthest-point sampling on the joint angles
    (:func:`choose_frames`) from the best-fitting frame.

    Args:
        fits: the tracker's :class:`~torchconic.app.tracking.FrameFit` per frame (with the base hand).
        count: how many frames.
        source: named in the error message.

    Raises:
        CalibrationError: no frame, or fewer than :data:`MIN_FRAMES` frames, were tracked (a silhouette
            in every camera).
    """
    tracked = [k for k, fit in enumerate(fits) if fit.tracked]
    if not tracked:
        raise CalibrationError(f"{source}: every frame has an empty silhouette in some camera; nothing to calibrate")
    by_fit = sorted(tracked, key=lambda k: -min(fits[k].iou))
    pool = sorted(by_fit[:max(count, sum(min(fits[k].iou) >= MIN_IOU for k in tracked))])
    if len(pool) < MIN_FRAMES:
        raise CalibrationError(f"{source}: only {len(pool)} frames have a silhouette in every camera; calibration "
                               f"needs at least {MIN_FRAMES}")
    states = torch.cat([fits[k].state.double().cpu() for k in pool])
    best = int(np.argmax([min(fits[k].iou) for k in pool]))
    return [pool[k] for k in choose_frames(states, count, best)]


def fit_shape(base: HandModel, cameras, targets: torch.Tensor, init: torch.Tensor, binary: bool = True,
              options: Optional[CalibrationOptions] = None, progress=None) -> CalibrationResult:
    """:func:`torchconic.calibration.calibrate` with the residual profile ``calibrate_folder`` uses.

    Binary masks: the unbiased flat-top profile (:data:`torchconic.calibration.BINARY_PROFILE`);
    alpha images (``synth`` without ``--binary``): the model's own field (``RenderSettings()``).
    ``targets`` (F, C, H, W) and ``init`` (F, D) are the chosen frames' silhouettes and tracked poses.
    """
    settings = BINARY_PROFILE if binary else RenderSettings()
    return calibrate(base, cameras, targets, init, settings, options or CalibrationOptions(), progress=progress)


def calibrate_sequence(base: HandModel, cameras, targets: Sequence, frames: int = DEFAULT_FRAMES,
                       binary: bool = True, init: Optional[torch.Tensor] = None,
                       options: Optional[CalibrationOptions] = None) -> Dict[str, Any]:
    """:func:`calibrate_folder` on silhouettes in memory (no files): track, choose, fit.

    Tracks every frame of ``targets`` (a sequence of (C, H, W) silhouettes, or an (N, C, H, W)
    tensor) with ``base`` and the default :class:`~torchconic.app.tracking.TrackOptions`
    (:func:`~torchconic.app.tracking.track_sequence`, from ``init`` if given, else the tracker's
    search), chooses ``frames`` frames (:func:`select_frames`) and fits the shape on them
    (:func:`fit_shape`).

    Returns:
        ``result`` (the :class:`~torchconic.calibration.CalibrationResult`; ``result.hand`` the
        calibrated hand), ``frames`` (the chosen indices), ``fits`` (the base hand's tracking),
        ``tracking_seconds``.
    """
    start = time.perf_counter()
    _check_base(base, "the base hand")
    tracker = Tracker(base, cameras, TrackOptions(), binary=binary)
    fits = list(track_sequence(tracker, targets, init=init))
    tracking_seconds = time.perf_counter() - start
    chosen = select_frames(fits, frames)
    stack = torch.stack([torch.as_tensor(targets[k], dtype=torch.float64) for k in chosen])
    states = torch.cat([fits[k].state.double().cpu() for k in chosen])
    result = fit_shape(base, cameras, stack, states, binary, options)
    return {"result": result, "frames": chosen, "fits": fits, "tracking_seconds": tracking_seconds}


def calibrate_folder(data: str, out: str, base_hand_file: Optional[str] = None, frames=None,
                     progress: Optional[Callable[[int, int], None]] = None, *,
                     options: Optional[CalibrationOptions] = None) -> Dict[str, Any]:
    """Calibrate the hand seen in the data folder ``data`` and write it as the hand file ``out``.

    Args:
        data: the data folder (:class:`~torchconic.app.dataset.Dataset` layout).
        out: the hand file to write (e.g. ``HAND.json``; its folder is created).
        base_hand_file: the hand file to start from (its bones must be the default hand's); None: the default hand.
        frames: None, a count, a list of frame names, or a string of either (see the module docstring).
        progress: called as ``progress(done, total)``: the tracked frames, then the calibration's iterations.
        options: the calibration's :class:`~torchconic.calibration.CalibrationOptions` (None: the defaults).

    Returns:
        a summary: ``message`` (one line), ``hand`` (the file), ``frames`` (names used), ``scale``,
        ``iterations``, ``converged``, ``seconds``, ``tracking_seconds``, ``calibration_seconds``,
        ``iou_before`` / ``iou_after`` (mean model/data IoU on the chosen frames with the base and the
        calibrated hand), ``length_change_percent`` / ``radius_change_percent`` (mean |change| over
        bones and radii).

    Raises:
        CalibrationError: ``out`` is a folder, too few frames, empty silhouettes, a base hand with
            other bones (one line); DataError, HandFileError, CameraFileError: the inputs' own errors.
    """
    start = time.perf_counter()
    if os.path.isdir(out):
        raise CalibrationError(f"{out}: is a folder; give the hand file to write, "
                               f"e.g. {os.path.join(out, 'hand.json')}")
    base = HandModel.default() if base_hand_file is None else HandModel.from_file(base_hand_file)
    _check_base(base, base_hand_file or "the default hand")
    dataset = Dataset.open(data)
    request = _frame_request(frames, dataset.frames, data)
    track_options = TrackOptions()
    dataset.choose_methods(track_options.silhouette, track_options.threshold)
    tracker = Tracker(base, dataset.cameras, track_options, binary=dataset.binary)
    # Track up to the last named frame (each frame starts from the previous one, as `fit` does).
    last = len(dataset) if isinstance(request, int) else max(dataset.frames.index(f) for f in request) + 1
    calibration_options = options or CalibrationOptions()
    total = last + calibration_options.iterations
    fits = []
    if progress:
        progress(0, total)
    targets_of = (dataset.silhouettes(index)[0] for index in range(last))
    start_state = dataset.init_state(tracker.hand, tracker.dtype)  # init.json, or None: the tracker's search
    for index, fit in enumerate(track_sequence(tracker, targets_of, init=start_state)):
        fits.append(fit)
        if progress:
            progress(index + 1, total)
    tracking_seconds = time.perf_counter() - start
    if isinstance(request, int):
        chosen = select_frames(fits, request, data)
    else:
        named = [dataset.frames.index(f) for f in request]
        chosen = [k for k in named if fits[k].tracked]
        for k in set(named) - set(chosen):
            log.warning("frame %s: empty silhouette in camera %s; left out of the calibration", dataset.frames[k],
                        ", ".join(dataset.cameras.names[c] for c in fits[k].empty))
        if not chosen:
            raise CalibrationError(f"{data}: every chosen frame has an empty silhouette in some camera")
        if len(chosen) < MIN_FRAMES:
            raise CalibrationError(f"{data}: only {len(chosen)} of the chosen frames have a silhouette in every "
                                   f"camera; calibration needs at least {MIN_FRAMES}")
    targets = torch.stack([torch.as_tensor(dataset.silhouettes(k)[0], dtype=torch.float64) for k in chosen])
    init = torch.cat([fits[k].state.double().cpu() for k in chosen])
    log.info("calibrating on %d frames: %s", len(chosen), ", ".join(dataset.frames[k] for k in chosen))

    def step(iteration: int, _cost: float) -> None:
        if progress:
            progress(last + iteration, total)

    result = fit_shape(base, dataset.cameras, targets, init, dataset.binary, calibration_options, progress=step)
    if progress:
        progress(total, total)
    folder = os.path.dirname(os.path.abspath(out))
    os.makedirs(folder, exist_ok=True)
    result.hand.save(out)
    seconds = time.perf_counter() - start
    names = [dataset.frames[k] for k in chosen]
    lengths = (result.hand.lengths / base.lengths - 1).abs().mean() * 100
    radii = (result.hand.ellipsoid_radii / base.ellipsoid_radii - 1).abs().mean() * 100
    summary = {
        "hand": out, "frames": names, "scale": result.scale, "iterations": result.iterations,
        "converged": result.converged, "seconds": seconds, "tracking_seconds": tracking_seconds,
        "calibration_seconds": result.seconds,
        "iou_before": _iou(base, dataset.cameras, targets, init),
        "iou_after": _iou(result.hand, dataset.cameras, targets, result.states),
        "length_change_percent": float(lengths), "radius_change_percent": float(radii),
    }
    summary["message"] = (f"wrote {out}: calibrated from {len(names)} frames of {data}, overall scale "
                          f"{result.scale:.3f}, IoU {summary['iou_before']:.3f} -> {summary['iou_after']:.3f}, "
                          f"{seconds:.1f} s")
    return summary
