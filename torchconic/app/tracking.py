"""Frame-by-frame tracking (paper section 5): silhouettes in, poses out.

:func:`track_sequence` is the tracking policy over any sequence of (C, H, W) silhouettes (a
list, a data folder, a live camera stream): a generator yielding one :class:`FrameFit` per
frame. :func:`track_folder` runs it over a data folder into a run folder (``poses.jsonl``).

Each frame starts from the previous frame's estimate (the paper's rule) and is fitted by
Levenberg-Marquardt in two stages (:func:`~torchconic.solvers.fit_staged`): the 6 root
parameters first (``root_iterations``), then all of them (``iterations``), within the hand's
joint limits (``hand.joint_limits()``, the hand file's ``limits``) unless ``limits=False``.

**First frame.** From the given start (a data folder's ``init.json``) when there is one;
otherwise the rest pose is placed at the silhouettes' visual-hull centre: each camera's
silhouette centroid defines a ray through its centre, and the point nearest to all the rays
(least squares) is where the hand should be. The same construction on the rest pose's own
rendered silhouettes gives where it is, and the root moves by the difference (three rounds, as
perspective makes this slightly non-linear). With one camera the depth stays the rest pose's.
The orientation is the rest pose's (as in the paper, which set it by hand: supply a start when
it differs much). The first frame gets ``first_root_iterations`` root iterations.

**Empty silhouettes.** A frame where some camera sees no hand is not fitted: it is written
with ``"tracked": false``, the previous pose carried over (its cost is that pose's; before any
frame: the given start or the rest pose), and the next frame starts from it. Until a frame is
tracked, each frame starts as the first one.

**Run folder.** ``OUT/run.json`` records the data folder, the hand and every option that
changes the result; ``OUT/poses.jsonl`` gets one line per frame, flushed and synced as soon
as the frame is done. ``resume=True`` continues a run that stopped (any partial last line is
dropped) from its last pose, giving the same poses as an uninterrupted run; an ``OUT`` that
holds a different run is refused unless ``overwrite``.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Tuple, Union

import numpy as np
import torch

from ..cameras import Cameras
from ..errors import TorchconicError
from ..jsonfile import read_json
from ..renderer import SilhouetteRenderer
from ..solvers import fit_staged
from .dataset import DataError, Dataset
from .poses import POSE_KEYS, append_record, read_records

__all__ = ["FrameFit", "RunError", "TrackOptions", "Tracker", "prepare_run", "read_run", "run_description",
           "track_folder", "track_sequence", "visual_hull_centre"]

log = logging.getLogger(__name__)

BINARY_SATURATION = 0.5  # measured in tests/test_recovery.py: fits binary silhouettes better than 1.0


class RunError(TorchconicError):
    """The output folder cannot take this run; one line saying why."""


@dataclass(frozen=True)
class TrackOptions:
    """Options that change the tracker's result (all recorded in ``run.json``).

    Attributes:
        iterations: LM iterations of the all-parameter stage, per frame (at most).
        root_iterations: LM iterations of the root-only stage, per frame.
        first_root_iterations: the same for the first tracked frame (it starts further away).
        saturation: the renderer's flat-top profile; None: 0.5 for binary silhouettes (better
            there than the paper's 1.0, see tests/test_recovery.py), 1.0 for field images.
        dtype: ``"float32"`` or ``"float64"`` for the fit.
        silhouette, threshold: how images become silhouettes (:meth:`Dataset.choose_methods`).
        ftol: stop a frame's stage when an accepted step lowers the cost by less than this
            fraction (measured on a 15-frame 3-camera fist at 320x240: 1e-3 gives the same
            errors as 1e-6, 1.93 mm mean, at 2.8 instead of 2.0 frames/s).
        limits: keep the fit within the hand's joint limits (measured on a 40-frame 3-camera fist:
            mean joint error 2.1 mm instead of 2.6, max 26 mm instead of 39, same speed).
    """

    iterations: int = 30
    root_iterations: int = 5
    first_root_iterations: int = 20
    saturation: Optional[float] = None
    dtype: str = "float32"
    silhouette: str = "auto"
    threshold: Optional[float] = None
    limits: bool = True
    ftol: float = 1e-3

    def __post_init__(self) -> None:
        """Raises :class:`~torchconic.errors.TorchconicError` for a negative iteration count, a saturation
        outside (0, 1] or an unknown dtype."""
        for name in ("iterations", "root_iterations", "first_root_iterations"):
            if getattr(self, name) < 0:
                raise TorchconicError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.saturation is not None and not 0 < self.saturation <= 1:
            raise TorchconicError(f"saturation must be in (0, 1], got {self.saturation}")
        if self.dtype not in ("float32", "float64"):
            raise TorchconicError(f"dtype must be float32 or float64, got {self.dtype!r}")


@dataclass
class FrameFit:
    """One frame's outcome.

    Attributes:
        state: (1, D) the frame's pose, on the tracker's device and dtype.
        cost: the fit's final cost (an untracked frame: the carried pose's cost against its target).
        iterations: LM iterations (0 when not tracked).
        converged: whether the last stage converged.
        tracked: False for a frame not fitted because some camera's silhouette is empty.
        empty: the cameras (indices) whose silhouette is empty.
    """

    state: torch.Tensor
    cost: float
    iterations: int
    converged: bool
    tracked: bool
    empty: Tuple[int, ...] = ()


def visual_hull_centre(cameras: Cameras, silhouettes: torch.Tensor,
                       depths: Optional[torch.Tensor] = None) -> Optional[torch.Tensor]:
    """The point nearest (least squares) to the rays through each camera's silhouette centroid.

    Args:
        cameras: C cameras.
        silhouettes: (C, H, W) weights (binary or field), >= 0.
        depths: optional (C,) depths (along each optical axis) used when the rays do not fix a point
            (one usable camera): the point is then on the first usable ray at that depth.

    Returns:
        (3,) float64 world point in mm, or None when no camera sees anything (or one does and no
        ``depths`` were given).
    """
    sil = silhouettes.detach().to("cpu", torch.float64)
    H, W = sil.shape[-2:]
    rows = torch.arange(H, dtype=torch.float64)[:, None]
    cols = torch.arange(W, dtype=torch.float64)[None, :]
    K, R = cameras.K.detach().cpu().double(), cameras.R.detach().cpu().double()
    centres = cameras.centers().detach().cpu().double()
    A = torch.zeros(3, 3, dtype=torch.float64)
    b = torch.zeros(3, dtype=torch.float64)
    used: List[Tuple[int, torch.Tensor]] = []
    for c in range(sil.shape[0]):
        mass = sil[c].sum()
        if mass <= 0:
            continue
        u, v = (sil[c] * cols).sum() / mass, (sil[c] * rows).sum() / mass  # eq. pixel (i, j) at (u, v) = (j, i)
        ray = R[c].T @ torch.linalg.solve(K[c], torch.stack([u, v, torch.ones_like(u)]))
        d = ray / ray.norm()
        P = torch.eye(3, dtype=torch.float64) - torch.outer(d, d)
        A += P
        b += P @ centres[c]
        used.append((c, ray))
    if not used:
        return None
    if len(used) >= 2 and torch.linalg.eigvalsh(A)[0] > 1e-6 * len(used):
        return torch.linalg.solve(A, b)
    if depths is None:
        return None
    c, ray = used[0]
    return centres[c] + ray * (depths[c] / (R[c] @ ray)[2])


class Tracker:
    """Fits one frame at a time (see the module docstring).

    Args:
        hand: the :class:`~torchconic.hand.HandModel`; the tracker fits a copy on ``device``
            (``self.hand``), so the caller's hand stays where it is.
        cameras: the data's cameras.
        options: :class:`TrackOptions`.
        binary: whether the silhouettes are binary (picks the default saturation).
        device: ``"cpu"`` or ``"cuda"``.
    """

    def __init__(self, hand, cameras: Cameras, options: TrackOptions, binary: bool = True, device="cpu"):
        self.options = options
        self.dtype = getattr(torch, options.dtype)
        self.device = torch.device(device)
        # nn.Module.to moves in place: a copy keeps the caller's hand (and its buffers) untouched.
        self.hand = copy.deepcopy(hand).to(self.device)
        self.cameras = cameras.to(self.device, self.dtype)
        self.saturation = options.saturation if options.saturation is not None else (
            BINARY_SATURATION if binary else 1.0)
        self.renderer = SilhouetteRenderer(self.hand, self.cameras, saturation=self.saturation)
        self._outline = SilhouetteRenderer(self.hand, self.cameras)  # model silhouettes (alpha > 0)
        self.root_mask = self.hand.root_mask()
        self.lower, self.upper = (self.hand.joint_limits(self.dtype, self.device) if options.limits
                                  else (None, None))

    def target(self, silhouettes: Union[np.ndarray, torch.Tensor]) -> torch.Tensor:
        """(C, H, W) silhouettes (numpy or tensor) -> the (1, C, H, W) target on the tracker's device and dtype."""
        return torch.as_tensor(silhouettes, dtype=self.dtype, device=self.device)[None]

    @torch.no_grad()
    def place(self, target: torch.Tensor, x: Optional[torch.Tensor] = None, rounds: int = 3) -> torch.Tensor:
        """Move the root of ``x`` (default: the rest pose) so that its visual-hull centre is the data's."""
        x = self.hand.rest_state(1, dtype=self.dtype, device=self.device) if x is None else x.clone()
        for _ in range(rounds):
            model = (self._outline(x)[0] > 0).to(self.dtype)
            model_centre = visual_hull_centre(self.cameras, model)
            if model_centre is None:
                break
            depths = (self.cameras.R.double().cpu() @ model_centre + self.cameras.t.double().cpu())[:, 2]
            seen = target[0] * (model.flatten(1).sum(-1) > 0)[:, None, None]  # cameras seeing both
            data_centre = visual_hull_centre(self.cameras, seen, depths)
            if data_centre is None:
                break
            x[0, :3] += (data_centre - model_centre).to(x)
        return x

    def fit(self, target: torch.Tensor, init: torch.Tensor, first: bool = False) -> FrameFit:
        """Fit one frame from ``init`` (1, D)."""
        o = self.options
        stages = [(self.root_mask, o.first_root_iterations if first else o.root_iterations), (None, o.iterations)]
        # linearize_trials: one render + normal equations per LM iteration (most steps are accepted).
        result = fit_staged(self.renderer, target, init.to(self.device, self.dtype), stages, method="lm",
                            lower=self.lower, upper=self.upper, linearize_trials=True, ftol=o.ftol)
        return FrameFit(result.state, float(result.cost[0]), int(result.iterations[0]), bool(result.converged[0]),
                        True)

    def carry(self, target: torch.Tensor, state: torch.Tensor, empty: Tuple[int, ...] = ()) -> FrameFit:
        """An untracked frame: ``state`` (1, D) carried over, with its cost against ``target`` (1, C, H, W)."""
        state = state.to(self.device, self.dtype)
        return FrameFit(state, float(self.renderer.cost(state, target)[0]), 0, False, False, tuple(empty))

    def record(self, frame: str, fit: FrameFit) -> Dict[str, Any]:
        """The ``poses.jsonl`` line of a frame (joints from the state, in float64)."""
        state = fit.state[0].detach().cpu()
        joints = self.hand.joints(state.double()[None].to(self.device))[0].cpu()
        return {"frame": frame, "state": state.tolist(), "joints": joints.tolist(), "cost": fit.cost,
                "iterations": fit.iterations, "converged": fit.converged, "tracked": fit.tracked}


def track_sequence(tracker: Tracker, targets: Iterable[Union[np.ndarray, torch.Tensor]],
                   init: Optional[torch.Tensor] = None, state: Optional[torch.Tensor] = None,
                   any_tracked: bool = False) -> Iterator[FrameFit]:
    """The tracking policy (see the module docstring) over ``targets``, one :class:`FrameFit` per frame.

    A generator: it takes the next target only after yielding the previous frame's fit, so
    ``targets`` may be a live stream (a generator of camera frames) and the caller can save each
    frame before the next is read. Stopping and calling again with the last fit's ``state`` and
    ``any_tracked`` continues exactly as an uninterrupted run.

    Args:
        tracker: the :class:`Tracker` (cameras, options, device).
        targets: any iterable of (C, H, W) silhouettes, numpy or tensor, in the tracker's cameras'
            order; a camera whose silhouette is all zeros makes the frame untracked.
        init: (1, D) the first tracked frame's start (e.g. :meth:`Dataset.init_state`); None: the rest
            pose placed at the silhouettes' visual-hull centre (:meth:`Tracker.place`).
        state: (1, D) the previous frame's pose, when continuing a sequence; None at its start.
        any_tracked: whether a frame before ``targets`` was tracked (continuing a sequence); until one
            is, each frame starts as the first one.

    Yields:
        :class:`FrameFit` per target: fitted (``tracked``), or the previous pose carried over (before
        any frame: ``init`` or the rest pose) with ``empty`` naming the empty cameras.

    Example (``masks()`` yields each new frame's (C, H, W) silhouettes from the cameras):
        >>> tracker = Tracker(HandModel.default(), cameras, TrackOptions())
        >>> for fit in track_sequence(tracker, masks()):
        ...     joints = tracker.hand.joints(fit.state)  # (1, J, 3) mm
    """
    for silhouettes in targets:
        target = tracker.target(silhouettes)
        seen = target[0].flatten(1).any(-1).tolist()  # one device sync for all cameras
        empty = tuple(c for c, any_pixel in enumerate(seen) if not any_pixel)
        if empty:
            if state is None:
                state = init if init is not None else tracker.hand.rest_state(1, dtype=tracker.dtype)
            fit = tracker.carry(target, state, empty)
        else:
            start = state
            if not any_tracked:
                start = init if init is not None else tracker.place(target)
            fit = tracker.fit(target, start, first=not any_tracked)
            any_tracked = True
        state = fit.state
        yield fit


# --------------------------------------------------------------------------- run folders

def _hand_digest(hand) -> str:
    return hashlib.sha256(json.dumps(hand.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


def run_description(data: str, hand, hand_file: Optional[str], options: TrackOptions) -> Dict[str, Any]:
    """What ``run.json`` records: everything that decides the poses (not the device)."""
    return {"format": "torchconic-run", "version": 1, "data": os.path.abspath(data),
            "hand": None if hand_file is None else os.path.abspath(hand_file), "hand_digest": _hand_digest(hand),
            "options": dataclasses.asdict(options)}


def _differences(old: Dict[str, Any], new: Dict[str, Any]) -> List[str]:
    flat_old = {**{k: v for k, v in old.items() if k != "options"}, **(old.get("options") or {})}
    flat_new = {**{k: v for k, v in new.items() if k != "options"}, **new["options"]}
    return [f"{k} {flat_old.get(k)!r} vs {flat_new[k]!r}" for k in flat_new
            if k not in ("device",) and flat_old.get(k) != flat_new[k]]


def read_run(out: str) -> Dict[str, Any]:
    """``out/run.json`` as a dict ({} when there is none).

    Raises:
        RunError: the file exists but cannot be read or is not a JSON object (one line, ending
            ``"; use --overwrite to replace the run"``).
    """
    path = os.path.join(out, "run.json")
    if not os.path.exists(path):
        return {}
    try:
        run = read_json(path, RunError)
    except RunError as err:
        raise RunError(f"{err}; use --overwrite to replace the run") from None
    if not isinstance(run, dict):
        raise RunError(f"{path}: expected a JSON object; use --overwrite to replace the run")
    return run


def prepare_run(out: str, description: Dict[str, Any], frames: List[str], resume: bool,
                overwrite: bool) -> List[Dict[str, Any]]:
    """Check ``out`` against this run and return the pose records already done (resume), else [].

    Raises:
        RunError: ``out`` holds another run (or an unknown ``poses.jsonl``), or this run without
            ``resume`` / ``overwrite``.
    """
    run_path, poses_path = os.path.join(out, "run.json"), os.path.join(out, "poses.jsonl")
    if os.path.exists(out) and not os.path.isdir(out):
        raise RunError(f"{out}: exists and is not a folder")
    has_run, has_poses = os.path.exists(run_path), os.path.exists(poses_path)
    if overwrite or not (has_run or has_poses):
        return []
    if not has_run:
        raise RunError(f"{poses_path}: exists but {run_path} does not (not a torchconic fit folder); "
                       "use --overwrite to replace it")
    diffs = _differences(read_run(out), description)
    if diffs:
        raise RunError(f"{out}: holds a different run ({'; '.join(diffs)}); use --overwrite to replace it "
                       "or choose another --out")
    records, dropped = read_records(poses_path, POSE_KEYS, drop_partial=True) if has_poses else ([], False)
    if not resume:
        raise RunError(f"{out}: already holds this run ({len(records)} of {len(frames)} frames); "
                       "use --resume to continue it or --overwrite to start again")
    for i, record in enumerate(records):
        if i >= len(frames) or record["frame"] != frames[i]:
            raise RunError(f"{poses_path}: line {i + 1}: frame {record['frame']!r} is not the data's frame "
                           f"{frames[i] if i < len(frames) else '(none left)'!r}; use --overwrite to start again")
    if dropped:
        log.info("dropped the partial last line of %s", poses_path)
    return records


def _rewrite(path: str, records: List[Dict[str, Any]]) -> None:
    """Atomically replace ``path`` with exactly these records (drops a partial last line)."""
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        for record in records:
            f.write(json.dumps(record, allow_nan=False) + "\n")
    os.replace(tmp, path)


def track_folder(data: str, out: str, hand, options: TrackOptions = TrackOptions(), hand_file: Optional[str] = None,
                 device="cpu", resume: bool = False, overwrite: bool = False,
                 progress: Optional[Callable[[int, int], None]] = None) -> Dict[str, Any]:
    """Track every frame of the data folder ``data`` into ``out/poses.jsonl``.

    Args:
        data: the data folder (:class:`~torchconic.app.dataset.Dataset` layout).
        out: the output folder (created).
        hand: :class:`~torchconic.hand.HandModel`; ``hand_file`` is recorded in ``run.json``.
        options: :class:`TrackOptions`.
        device: where to fit.
        resume, overwrite: see :func:`prepare_run`.
        progress: called as ``progress(done, total)`` after each frame.

    Returns:
        a summary: frames, tracked, not_tracked (names), converged, new_frames, seconds (of this call),
        frames_per_second (new frames / seconds, None when there were none) and poses (the file).

    Raises:
        DataError, CameraFileError, PoseFileError, RunError: one-line messages.
    """
    dataset = Dataset.open(data)
    description = run_description(data, hand, hand_file, options)
    done = prepare_run(out, description, dataset.frames, resume, overwrite)
    methods = dataset.choose_methods(options.silhouette, options.threshold)
    tracker = Tracker(hand, dataset.cameras, options, binary=dataset.binary, device=device)
    log.info("tracking %d frames of %d cameras (%dx%d) on %s in %s, saturation %g%s", len(dataset),
             len(dataset.cameras), dataset.cameras.width, dataset.cameras.height, device, options.dtype,
             tracker.saturation, f"; resuming after {len(done)} frames" if done else "")
    os.makedirs(out, exist_ok=True)
    poses_path = os.path.join(out, "poses.jsonl")
    _rewrite(poses_path, done)
    with open(os.path.join(out, "run.json"), "w", encoding="utf-8") as f:
        json.dump({**description, "silhouettes": dict(zip(dataset.cameras.names, methods)),
                   "device": str(device)}, f, indent=1)
        f.write("\n")

    def targets():
        for index in range(len(done), len(dataset)):
            try:
                yield dataset.silhouettes(index)[0]
            except DataError as err:
                raise DataError(f"{err} (the {index} frames before it are kept in {poses_path}: fix the "
                                "file and rerun with --resume)") from None

    state = None
    if done:
        state = torch.tensor([done[-1]["state"]], dtype=tracker.dtype, device=tracker.device)
    fits = track_sequence(tracker, targets(), init=dataset.init_state(tracker.hand, tracker.dtype), state=state,
                          any_tracked=any(r["tracked"] for r in done))
    records = list(done)
    start = time.perf_counter()
    if progress:
        progress(len(done), len(dataset))
    with open(poses_path, "a", encoding="utf-8") as f:
        for index, fit in enumerate(fits, start=len(done)):
            frame = dataset.frames[index]
            if fit.empty:
                names = ", ".join(dataset.files[c][index] for c in fit.empty)
                log.warning("%s: empty silhouette; frame %s not tracked, previous pose carried over", names, frame)
            record = tracker.record(frame, fit)
            append_record(f, record)
            records.append(record)
            if progress:
                progress(index + 1, len(dataset))
    seconds = time.perf_counter() - start
    new = len(records) - len(done)
    summary = {"frames": len(records), "tracked": sum(r["tracked"] for r in records),
               "not_tracked": [r["frame"] for r in records if not r["tracked"]],
               "converged": sum(r["converged"] for r in records), "new_frames": new, "seconds": seconds,
               "frames_per_second": new / seconds if new and seconds > 0 else None,
               "poses": poses_path}
    with open(os.path.join(out, "summary.json"), "w", encoding="utf-8") as f:
        json.dump(summary, f, indent=1)
        f.write("\n")
    return summary
