"""Temporal smoothing of fitted poses: One-Euro and Savitzky-Golay filters, never in place.

Two pure filters on arrays ``(F, ...)`` (frames first, any trailing shape, numpy only):

* :func:`one_euro`, the 1-Euro filter of Casiez, Roussel and Vogel (CHI 2012): a first-order
  low-pass whose cutoff rises with the filtered speed, ``fc = min_cutoff + beta * |dx/dt|``,
  so slow motion is smoothed hard (less jitter) and fast motion follows with little lag. It is
  causal (each frame sees only the past), as for live use.
* :func:`savitzky_golay`: each frame replaced by the value at its centre of the least-squares
  polynomial of degree ``order`` fitted to the ``window`` frames around it; the first and last
  ``window // 2`` frames take the values of the polynomial fitted to the first / last window.
  It keeps polynomials up to ``order`` exactly (a constant, a ramp) and does not lag, but it
  looks into the future (offline only).

:func:`smooth_records` applies one of them to the **states** of pose records and recomputes the
joints from the smoothed states with the hand, so the smoothed joints stay on the skeleton (bone
lengths kept; smoothing joints directly would not). The state's entries are filtered one by one:
the root position (mm) and the half-angle rotation-vector entries (eq. 5, radians), which vary
continuously while a rotation stays below a half turn (``|x| < pi/2``).

**Untracked frames** (``"tracked": false``, the previous pose carried over) are left exactly as
they are, and the filters run over each maximal run of consecutive tracked frames on its own, so
a carried pose never leaks into its neighbours and no run is smoothed across a gap.

:func:`write_smoothed_poses` writes ``OUT/poses_smoothed.<method>.jsonl`` (same format as
``poses.jsonl``: ``state`` and ``joints`` smoothed, every other field the raw fit's, so ``cost``
and ``iou`` describe the raw pose) and never changes ``OUT/poses.jsonl``.

Parameters and defaults (:data:`SMOOTHER_DEFAULTS`):

* ``one-euro``: ``fps`` = 25 (frames per second), ``min_cutoff`` = 1.0 Hz (the cutoff at rest:
  lower, smoother and more lag), ``beta`` = 10 per rad/s for the rotation entries and
  ``beta_position`` = 0.02 per mm/s for the root position (the speed coefficient in Casiez et
  al.'s sense, per unit of each entry: at 0.1 rad/s of half-angle, or at 50 mm/s, the cutoff rises
  by 1 Hz), ``d_cutoff`` = 1.0 Hz (the cutoff of the speed estimate). Tune as the paper says:
  ``beta = 0`` and lower ``min_cutoff`` until the jitter at rest is gone, then raise ``beta``
  until fast motion does not lag.
* ``savgol``: ``window`` = 11 frames (odd), ``order`` = 2 (``< window``). A tracked run shorter
  than the window is filtered with the largest odd window it holds, and left as it is when that
  window is not longer than ``order`` + 1 (no smoothing possible). The polynomial may overshoot a
  joint limit by a fraction of the noise; the states are not clamped.

The defaults were chosen on the six synthetic gestures (:mod:`~torchconic.app.gestures`, 50 and
100 frames at 25 fps) with Gaussian noise on the states (1 mm / 0.01 rad and 2 mm / 0.03 rad),
from a grid over the parameters: among the settings that never made a sequence worse than its
noisy input, one-euro's is within 3% of the lowest mean joint error (0.57 of the noise's) and
savgol's the lowest (0.47 of the noise's). Real tracker noise is not Gaussian: tune on your data.
"""
from __future__ import annotations

import copy
import math
import os
from typing import Any, Dict, List, Sequence, Union

import numpy as np
import torch

from ..errors import TorchconicError
from ..hand import HandModel
from .poses import read_fit_poses, write_records
from .tracking import run_hand

__all__ = ["SMOOTHERS", "SMOOTHER_DEFAULTS", "SmoothingError", "one_euro", "savitzky_golay",
           "smooth_records", "smoothed_poses_path", "write_smoothed_poses"]

SMOOTHERS = ("one-euro", "savgol")
SMOOTHER_DEFAULTS: Dict[str, Dict[str, float]] = {
    "one-euro": {"fps": 25.0, "min_cutoff": 1.0, "beta": 10.0, "beta_position": 0.02, "d_cutoff": 1.0},
    "savgol": {"window": 11, "order": 2},
}

Param = Union[float, np.ndarray, Sequence[float]]


class SmoothingError(TorchconicError):
    """Bad smoothing input: an unknown method or parameter, or no poses to smooth (one line)."""


def _positive(value: Any, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if not (np.isfinite(arr).all() and (arr > 0).all()):
        raise SmoothingError(f"one-euro: {name} must be positive and finite, got {value!r}")
    return arr


def _alpha(cutoff: np.ndarray, period: float) -> np.ndarray:
    """Smoothing factor of a first-order low-pass at ``cutoff`` Hz sampled every ``period`` s (Casiez eq. 4)."""
    tau = 1.0 / (2.0 * math.pi * cutoff)
    return 1.0 / (1.0 + tau / period)


def one_euro(values: np.ndarray, fps: float, min_cutoff: Param = 1.0, beta: Param = 0.0,
             d_cutoff: Param = 1.0) -> np.ndarray:
    """The 1-Euro filter (Casiez, Roussel and Vogel 2012) along the first axis.

    With ``T = 1 / fps``: ``dx_i = (x_i - xh_{i-1}) / T``, ``dxh_i = dxh_{i-1} + a(d_cutoff)
    (dx_i - dxh_{i-1})``, ``fc_i = min_cutoff + beta |dxh_i|`` and ``xh_i = xh_{i-1} + a(fc_i)
    (x_i - xh_{i-1})``, where ``a(fc) = 1 / (1 + 1 / (2 pi fc T))``; ``xh_0 = x_0``, ``dxh_0 = 0``.
    Each entry of the trailing shape is filtered on its own (its own speed).

    Args:
        values: (F, ...) samples at a fixed rate, F >= 1.
        fps: samples per second.
        min_cutoff: Hz, > 0: the cutoff when still; a float or an array broadcasting to ``values.shape[1:]``.
        beta: >= 0, Hz per (unit of value / s): how fast the cutoff rises with speed; same broadcasting.
        d_cutoff: Hz, > 0: the cutoff of the speed estimate; same broadcasting.

    Returns:
        (F, ...) float64, causal: frame i depends on frames 0..i only. A constant stays exactly constant.
    """
    x = np.asarray(values, dtype=np.float64)
    if x.ndim == 0 or x.shape[0] == 0:
        raise SmoothingError(f"one-euro: expected values of shape (F, ...) with F >= 1, got {list(x.shape)}")
    period = 1.0 / float(_positive(fps, "fps"))
    min_cutoff, d_cutoff = _positive(min_cutoff, "min_cutoff"), _positive(d_cutoff, "d_cutoff")
    beta = np.asarray(beta, dtype=np.float64)
    if not (np.isfinite(beta).all() and (beta >= 0).all()):
        raise SmoothingError(f"one-euro: beta must be non-negative and finite, got {beta.tolist()!r}")
    a_d = _alpha(d_cutoff, period)
    out = np.empty_like(x)
    out[0] = prev = x[0]
    speed = np.zeros_like(x[0])
    for i in range(1, x.shape[0]):
        # Increments form xh + a (x - xh): exact when x == xh, so a constant stays bit-identical.
        speed = speed + a_d * ((x[i] - prev) / period - speed)
        prev = prev + _alpha(min_cutoff + beta * np.abs(speed), period) * (x[i] - prev)
        out[i] = prev
    return out


def _fit_matrix(window: int, order: int) -> np.ndarray:
    """(window, window): the hat matrix ``V V^+`` of the degree-``order`` least-squares fit on one window.

    Row ``k`` gives the fitted polynomial's value at sample ``k`` of the window from its samples;
    the abscissae are scaled to [-1, 1] so the Vandermonde matrix stays well conditioned.
    """
    half = (window - 1) / 2
    t = (np.arange(window) - half) / max(half, 1.0)
    vander = t[:, None] ** np.arange(order + 1)  # (window, order + 1)
    return vander @ np.linalg.pinv(vander)


def _check_savgol(window: Any, order: Any) -> None:
    if type(window) is not int or window < 3 or window % 2 == 0:
        raise SmoothingError(f"savgol: window must be an odd number of frames >= 3, got {window!r}")
    if type(order) is not int or not 0 <= order < window:
        raise SmoothingError(f"savgol: order must be an integer in [0, window), got {order!r}")


def savitzky_golay(values: np.ndarray, window: int = 9, order: int = 2) -> np.ndarray:
    """The Savitzky-Golay filter along the first axis, ends from the first / last window's fit.

    Frame ``i`` (``m = window // 2 <= i < F - m``) becomes the value at its centre of the degree
    ``order`` least-squares polynomial through frames ``i - m .. i + m``; frames ``0 .. m - 1`` the
    values of the polynomial fitted to frames ``0 .. window - 1``, and the last ``m`` likewise.

    Args:
        values: (F, ...) with F >= window.
        window: odd number of frames, >= 3.
        order: polynomial degree, 0 <= order < window.

    Returns:
        (F, ...) float64; polynomials of degree <= order (a constant, a ramp for order >= 1) come
        out unchanged up to rounding.
    """
    x = np.asarray(values, dtype=np.float64)
    _check_savgol(window, order)
    if x.ndim == 0 or x.shape[0] < window:
        raise SmoothingError(f"savgol: expected values of shape (F, ...) with F >= window = {window}, "
                             f"got {list(x.shape)}")
    hat = _fit_matrix(window, order)
    m = window // 2
    flat = x.reshape(x.shape[0], -1)  # (F, N)
    windows = np.lib.stride_tricks.sliding_window_view(flat, window, axis=0)  # (F - window + 1, N, window)
    out = np.empty_like(flat)
    out[m:flat.shape[0] - m] = windows @ hat[m]
    out[:m] = hat[:m] @ flat[:window]
    out[flat.shape[0] - m:] = hat[m + 1:] @ flat[-window:]
    return out.reshape(x.shape)


def _tracked_runs(tracked: Sequence[bool]) -> List[slice]:
    """Maximal runs of consecutive True entries, as slices."""
    runs, start = [], None
    for i, t in enumerate(list(tracked) + [False]):
        if t and start is None:
            start = i
        elif not t and start is not None:
            runs.append(slice(start, i))
            start = None
    return runs


def _params(method: str, params: Dict[str, Any]) -> Dict[str, Any]:
    if method not in SMOOTHERS:
        raise SmoothingError(f"unknown smoothing method {method!r}; expected one of {', '.join(SMOOTHERS)}")
    unknown = sorted(set(params) - set(SMOOTHER_DEFAULTS[method]))
    if unknown:
        raise SmoothingError(f"{method}: unknown parameter(s) {', '.join(unknown)}; "
                             f"expected {', '.join(SMOOTHER_DEFAULTS[method])}")
    p = {**SMOOTHER_DEFAULTS[method], **params}
    if method == "savgol":
        _check_savgol(p["window"], p["order"])
    else:  # one frame through the filter checks every value
        one_euro(np.zeros((1, 2)), p["fps"], p["min_cutoff"], [p["beta_position"], p["beta"]], p["d_cutoff"])
    return p


def _smooth_run(states: np.ndarray, method: str, p: Dict[str, Any]) -> np.ndarray:
    """One tracked run (n, D) filtered by ``method`` with the full parameters ``p``."""
    if method == "one-euro":
        beta = np.full(states.shape[1], float(p["beta"]))
        beta[:3] = p["beta_position"]  # the root position, in mm
        return one_euro(states, p["fps"], p["min_cutoff"], beta, p["d_cutoff"])
    window = min(p["window"], states.shape[0] - (1 - states.shape[0] % 2))  # the largest odd window it holds
    if window <= p["order"] + 1 or window < 3:  # too short to smooth
        return states
    return savitzky_golay(states, window, p["order"])


def smooth_records(records: Sequence[Dict[str, Any]], method: str, hand: HandModel | None = None,
                   **params: Any) -> List[Dict[str, Any]]:
    """Pose records with their states smoothed and joints recomputed (see the module docstring).

    Args:
        records: ``poses.jsonl`` lines (``frame``, ``state``, ``joints``; ``tracked`` taken as true
            when absent, as in ``ground_truth.jsonl``).
        method: one of :data:`SMOOTHERS`.
        hand: the hand that gives the joints of a state; None: ``HandModel.default()``.
        **params: the method's parameters (:data:`SMOOTHER_DEFAULTS`, module docstring).

    Returns:
        new records (the inputs are not modified): tracked frames with ``state`` and ``joints``
        smoothed, untracked frames unchanged.

    Raises:
        SmoothingError: unknown method or parameter, bad parameter values, or states of the wrong size.
    """
    p = _params(method, params)
    hand = HandModel.default() if hand is None else hand
    out = [copy.deepcopy(dict(r)) for r in records]
    if not out:
        return out
    states = np.array([r["state"] for r in out], dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != hand.num_dof:
        raise SmoothingError(f"{method}: expected states of {hand.num_dof} values (the hand's DOF), "
                             f"got shape {list(states.shape)}")
    tracked = [bool(r.get("tracked", True)) for r in out]
    smoothed = states.copy()
    for run in _tracked_runs(tracked):
        smoothed[run] = _smooth_run(states[run], method, p)
    with torch.no_grad():
        joints = hand.joints(torch.as_tensor(smoothed, dtype=torch.float64)).cpu().numpy()
    for i, record in enumerate(out):
        if tracked[i]:
            record["state"], record["joints"] = smoothed[i].tolist(), joints[i].tolist()
    return out


def smoothed_poses_path(out: str, method: str) -> str:
    """``OUT/poses_smoothed.<method>.jsonl``, where :func:`write_smoothed_poses` writes."""
    return os.path.join(out, f"poses_smoothed.{method}.jsonl")


def write_smoothed_poses(out: str, method: str, hand: HandModel | None = None, **params: Any) -> str:
    """Smooth ``OUT/poses.jsonl`` into ``OUT/poses_smoothed.<method>.jsonl``; ``poses.jsonl`` is only read.

    Args:
        out: a run folder (``torchconic fit``'s OUT).
        method: one of :data:`SMOOTHERS`.
        hand: None: the run's hand (``run.json``), else the given one.
        **params: the method's parameters (module docstring).

    Returns:
        the path written (replaced atomically when it exists).

    Raises:
        SmoothingError: no or empty ``poses.jsonl``, or bad method / parameters;
        PoseFileError: a malformed ``poses.jsonl`` (a partial last line is left out).
    """
    _params(method, params)  # fail on a bad method before reading anything
    records = read_fit_poses(out, SmoothingError, "smooth")
    smoothed = smooth_records(records, method, run_hand(out) if hand is None else hand, **params)
    path = smoothed_poses_path(out, method)
    write_records(path, smoothed)
    return path
