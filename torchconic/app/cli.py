"""The ``torchconic`` command line (also ``python -m torchconic``).

* ``torchconic render OUT``: the hand at rest from N cameras, ``OUT/<camera>.png`` and ``OUT/cameras.json``.
* ``torchconic synth OUT --gesture G --cameras N --frames F --size WxH [--binary] [--noise S] [--seed S]``:
  a synthetic sequence written as a data folder plus ``ground_truth.jsonl`` (:mod:`torchconic.app.synth`).
* ``torchconic fit DATA OUT [--iterations N] [--device cpu|cuda] [--resume | --overwrite] [--start N]
  [--stop N] [--step N] [--smooth one-euro|savgol]``: frame-by-frame tracking into ``OUT/poses.jsonl``
  (:mod:`torchconic.app.tracking`), of every frame or of the frames ``start:stop:step`` (positions in
  the data's frame order, as a Python slice); ``--smooth`` also writes ``OUT/poses_smoothed.<method>.jsonl``
  (:mod:`torchconic.app.smoothing`).
* ``torchconic fit-many ROOT OUT [--workers N] [--ray [ADDRESS]] [fit options]``: every data folder
  under ROOT tracked as ``fit`` would, into ``OUT/<relative path>/``, on a local process pool or on Ray
  (:mod:`torchconic.app.batch`).
* ``torchconic overlay DATA OUT``: contours and shaded views, PNGs and an MP4 per camera
  (:mod:`torchconic.app.overlay`).
* ``torchconic evaluate OUT [--truth FILE]``: 3D joint errors, text and a plot (:mod:`torchconic.app.evaluation`).
* ``torchconic export OUT --format bvh|gltf|csv|npz|joints2d [--smooth one-euro|savgol] [--to PATH] [--fps F]``:
  a fit's poses as an animation or a table, default ``OUT/export/poses.<ext>`` (:mod:`torchconic.app.export`).
* ``torchconic cameras import FORMAT PATH... --out DATA/cameras.json [--size WxH] [--overwrite]``: a
  calibration of another tool (opencv, easymocap, anipose, colmap) as a camera file
  (:mod:`torchconic.app.camera_formats`); ``--out`` names the file.
* ``torchconic cameras check DATA [--out FOLDER]``: each camera's view of the others' frustums and centres,
  default ``DATA/camera_check/`` (:mod:`torchconic.app.camera_check`).
* ``torchconic calibrate DATA HAND.json [--hand BASE] [--frames N|NAME,NAME,...]``: the user's hand fitted to
  the silhouettes, written as a hand file (:mod:`torchconic.app.calibrate`).
* ``torchconic demo OUT``: synth, fit, evaluate and overlay a short 3-camera sequence.

``--hand`` takes a hand data file, or ``left`` / ``right`` for the built-in hands (``right``, the
default, is the paper's hand; ``left`` its mirror image, ``torchconic/data/left_hand.json``). The
words win over files of those names: give a file called ``left`` in the current folder as ``./left``.

Every command takes its output folder either as the positional ``OUT`` or as ``--out OUT``
(``calibrate``: its hand file; ``cameras import`` and ``cameras check``: ``--out`` only).
Bad input (a :class:`~torchconic.errors.TorchconicError`, or an ``OSError``) gives a one-line
``torchconic: error: ...`` message and exit status 2; what a command already wrote stays. Any
other exception is a bug and keeps its traceback. Ctrl-C gives one line and status 130.
Progress and the silhouette method go to stderr, results to stdout.
"""
from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import sys
from typing import Any, Callable, Dict, Iterator, List, Optional, Tuple

import numpy as np
import torch

from .. import cpu_kernel
from ..cameras import demo_cameras
from ..errors import TorchconicError
from ..hand import HandModel
from ..renderer import SilhouetteRenderer
from .allocator import keep_freed_memory
from .dataset import METHODS, Dataset, write_image
from .export import EXPORT_FORMATS
from .gestures import gesture_names
from .poses import POSE_KEYS, read_fit_poses, read_records
from .progress import ProgressBar
from .smoothing import SMOOTHERS
from .synth import synthesize
from .tracking import TRACKERS, TrackOptions, read_run, run_hand, track_folder, use_fit_threads

__all__ = ["CommandError", "build_parser", "console", "main", "parse_size"]

log = logging.getLogger("torchconic")

KERNEL_THREADS_HELP = ("threads of the C kernel (default: the idle cores, at most 2; its threads do not "
                       "spin between calls, unlike torch's)")


class CommandError(TorchconicError):
    """A user-facing error of a command's options: printed as one line, exit status 2."""


def parse_size(text: str) -> Tuple[int, int]:
    """``"320x240"`` -> ``(H, W) = (240, 320)``."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 320x240, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"image size must be positive, got {text!r}")
    return h, w


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _checked_number(text: str, ok: Callable[[float], bool], expected: str) -> float:
    """``text`` as a float where ``ok`` holds for it (text that is no number reads as NaN), else
    argparse's one-line error ``expected <expected>, got '<text>'``."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not ok(value):
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
    return value


def _unseen_gain(text: str) -> float:
    """``--unseen-gain``: a number in [0, 1] (:attr:`TrackOptions.unseen_gain`)."""
    return _checked_number(text, lambda v: 0 <= v <= 1, "a number in [0, 1]")


def _none_or_number(text: str, ok: Callable[[float], bool], expected: str) -> Optional[float]:
    """``none`` in any case (None: the option off), else :func:`_checked_number` of ``text``, its error
    ``expected 'none' or <expected>, got '<text>'``."""
    if text.strip().lower() == "none":
        return None
    return _checked_number(text, ok, f"'none' or {expected}")


def _share_or_none(text: str) -> Optional[float]:
    """``--release``, ``--reseed``: ``none`` (None: off) or a number in (0, 1) (:attr:`TrackOptions.release`,
    :attr:`TrackOptions.reseed`)."""
    return _none_or_number(text, lambda v: 0 < v < 1, "a number in (0, 1)")


def _margin_or_none(text: str) -> Optional[float]:
    """``--polish``: ``none`` (None: off) or a finite number of mm >= 0 (:attr:`TrackOptions.polish`)."""
    return _none_or_number(text, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0 (mm)")


def _weight_or_none(text: str) -> Optional[float]:
    """``--smoothness``: ``none`` (None: off) or a finite number > 0 (:attr:`TrackOptions.smoothness`)."""
    return _none_or_number(text, lambda v: math.isfinite(v) and v > 0, "a finite number > 0")


def _distance_or_none(text: str) -> Optional[float]:
    """``--retrack``: ``none`` (None: off) or a finite number of mm > 0 (:attr:`TrackOptions.retrack`)."""
    return _none_or_number(text, lambda v: math.isfinite(v) and v > 0, "a finite number > 0 (mm)")


# --smoothness not given: the tracker's own (the robust tracker's default, the paper's none).
# (Not a string: argparse would parse a string default with the option's type.)
_TRACKER_DEFAULT = object()


def _velocity_gain(text: str) -> float:
    """``--velocity-gain``: a finite number >= 0 (:attr:`TrackOptions.velocity_gain`)."""
    return _checked_number(text, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0")


def _hand_option(text: str) -> Optional[str]:
    """``--hand``: ``right`` (None: the built-in hand), ``left`` (the built-in left hand's file) or a file.

    ``left`` becomes the path of ``torchconic/data/left_hand.json``, so that ``run.json``, ``fit-many``'s
    workers and ``overlay`` load the same hand as any other hand file."""
    if text == "right":
        return None
    if text == "left":
        return HandModel.default_file("left")
    return text


def _load_hand(path: Optional[str]) -> HandModel:
    return HandModel.default() if path is None else HandModel.from_file(path)


def _frame_selection(start: Optional[int], stop: Optional[int], step: Optional[int]) -> Optional[slice]:
    """``--start/--stop/--step`` as the slice of the data's frames (None: all of them).

    The defaults are left out (``--start 0`` and ``--step 1`` select what no option does), so a run
    resumes whether they were spelt out or not."""
    for name, value, least in (("--start", start, 0), ("--stop", stop, 0), ("--step", step, 1)):
        if value is not None and value < least:
            raise CommandError(f"{name} must be >= {least}, got {value}")
    start = None if start == 0 else start
    step = None if step == 1 else step
    return None if start is None and stop is None and step is None else slice(start, stop, step)


def _device(name: str) -> str:
    if name == "cuda" and not torch.cuda.is_available():
        raise CommandError("--device cuda: CUDA is not available on this machine")
    return name


def _threads(count: int, kernel: Optional[int] = None) -> None:
    """``--threads N``: torch's CPU threads for the fit (see the README on why one is the default);
    ``--kernel-threads N``: the C kernel's (:func:`~torchconic.app.tracking.use_fit_threads`)."""
    use_fit_threads(count, kernel)


# ------------------------------------------------------------------------ commands

def cmd_render(args: argparse.Namespace) -> None:
    hand = _load_hand(args.hand)
    cameras = demo_cameras(args.cameras, args.size)
    renderer = SilhouetteRenderer(hand, cameras, tau=args.tau)
    with torch.no_grad():
        images = renderer(hand.rest_state(1, dtype=torch.float64))[0]
    os.makedirs(args.out, exist_ok=True)
    cameras.save(os.path.join(args.out, "cameras.json"))
    for name, image in zip(cameras.names, images):
        write_image(os.path.join(args.out, f"{name}.png"), (image.clamp(0, 1).numpy() * 255).round().astype(np.uint8))
    print(f"wrote {len(cameras)} images and cameras.json of the rest pose to {args.out}")


def _report_synth(out: str, info: Dict[str, Any]) -> None:
    """Print what :func:`~torchconic.app.synth.synthesize` wrote into ``out`` (its ``synth.json`` entries)."""
    images = "binary masks" if info["images"] == "mask" else "field images"
    print(f"wrote {info['frames']} frames of {info['gesture']!r} from {len(info['cameras'])} cameras "
          f"({info['width']}x{info['height']}, {images}) to {out}, "
          f"ground truth in {os.path.join(out, 'ground_truth.jsonl')}")


def cmd_synth(args: argparse.Namespace) -> None:
    _report_synth(args.out, synthesize(args.out, _load_hand(args.hand), args.gesture, args.cameras, args.frames,
                                       args.size, binary=args.binary, noise=args.noise, seed=args.seed,
                                       hand_file=args.hand, overwrite=args.overwrite))


@contextlib.contextmanager
def _progress_bar(label: str) -> Iterator[ProgressBar]:
    """A :class:`ProgressBar` that log lines erase first (:class:`_Handler`), closed on the way out."""
    bar = ProgressBar(label)
    _Handler.bar = bar
    try:
        yield bar
    finally:
        bar.close()
        _Handler.bar = None


def _fit(data: str, out: str, hand_file: Optional[str], options: TrackOptions, device: str, resume: bool,
         overwrite: bool, frames: Optional[slice] = None) -> Dict[str, Any]:
    """Track ``data`` (or ``frames`` of it) into ``out`` with a progress bar and print the summary; returns it."""
    hand = _load_hand(hand_file)
    with _progress_bar("fit") as bar:
        summary = track_folder(data, out, hand, options, hand_file=hand_file, device=device, resume=resume,
                               overwrite=overwrite, progress=bar, frames=frames)
    rate = summary["frames_per_second"]
    missing = summary["not_tracked"]
    print(f"tracked {summary['tracked']}/{summary['frames']} frames"
          + (f" ({summary['new_frames']} new in {summary['seconds']:.1f} s, {rate:.2f} frames/s)" if rate else
             " (nothing new to fit)")
          + (f"; {summary['steady_frames']} fitted from one start at {steady:.2f} frames/s"
             if (steady := summary.get("steady_frames_per_second")) and summary["steady_frames"] < summary["new_frames"]
             else "")
          + f"; {summary['converged']} converged"
          + (f"; not tracked: {', '.join(missing[:10])}{' ...' if len(missing) > 10 else ''}" if missing else "")
          + f"\nposes: {summary['poses']}")
    return summary


def _track_options(args: argparse.Namespace) -> TrackOptions:
    """The :class:`TrackOptions` of the fit options (:func:`_add_fit_options`), shared by fit and fit-many."""
    if args.resume and args.overwrite:
        raise CommandError("--resume and --overwrite exclude each other")
    options = dict(iterations=args.iterations, saturation=args.saturation, dtype=args.dtype,
                   silhouette=args.silhouette, threshold=args.threshold, limits=not args.no_limits,
                   placement=args.placement, velocity_gain=args.velocity_gain, unseen_gain=args.unseen_gain,
                   release=args.release, reseed=args.reseed, polish=args.polish, arm_refit=not args.no_arm_refit,
                   retrack=args.retrack, ignore_undecided=not args.count_undecided)
    if args.smoothness is not _TRACKER_DEFAULT:
        options["smoothness"] = args.smoothness
    return TrackOptions.paper(**options) if args.tracker == "paper" else TrackOptions(**options)


def cmd_fit(args: argparse.Namespace) -> None:
    options = _track_options(args)
    frames = _frame_selection(args.start, args.stop, args.step)
    _threads(args.threads, args.kernel_threads)
    try:
        _fit(args.data, args.out, args.hand, options, _device(args.device), args.resume, args.overwrite, frames)
    except KeyboardInterrupt:
        # main prints this one line instead of its plain "interrupted": what was kept and how to go on.
        raise KeyboardInterrupt(f"interrupted; the frames done are in {os.path.join(args.out, 'poses.jsonl')}, "
                                "rerun with --resume to continue") from None
    if args.smooth is not None:
        from .smoothing import write_smoothed_poses

        print(f"smoothed poses ({args.smooth}): {write_smoothed_poses(args.out, args.smooth)}")


def cmd_fit_many(args: argparse.Namespace) -> None:
    from .batch import BatchError, fit_many, format_table

    options = _track_options(args)
    device = _device(args.device)
    try:
        with _progress_bar("fit-many") as bar:
            summary = fit_many(args.root, args.out, options, hand_file=args.hand, device=device,
                               overwrite=args.overwrite, workers=args.workers, ray_address=args.ray, progress=bar)
    except KeyboardInterrupt:
        raise KeyboardInterrupt(f"interrupted; the frames done are in {args.out}, rerun the same command "
                                "(without --overwrite) to continue") from None
    print(format_table(summary) + f"summary: {os.path.join(args.out, 'summary.json')}")
    failed = summary["total"]["failed"]
    if failed:  # exit status 2, after every other recording was done
        raise BatchError(f"{failed} of {summary['total']['recordings']} recordings failed (see above); fix them "
                         "and rerun the same command to continue")


def _evaluate(out: str, truth: Optional[str]) -> Dict[str, Any]:
    from .evaluation import format_report, joint_errors, plot_errors, read_truth, to_json

    if truth is None:
        run = read_run(out)
        if not run.get("data"):
            raise CommandError(f"{out}: no run.json naming the data folder; give --truth FILE")
        truth = os.path.join(run["data"], "ground_truth.jsonl")
    poses, dropped = read_records(os.path.join(out, "poses.jsonl"), POSE_KEYS, drop_partial=True)
    if dropped:
        log.info("left out the partial last line of %s", os.path.join(out, "poses.jsonl"))
    result = joint_errors(poses, read_truth(truth), truth)
    report = format_report(result)
    paths = [os.path.join(out, f"evaluation.{ext}") for ext in ("txt", "json", "png")]
    with open(paths[0], "w", encoding="utf-8") as f:
        f.write(report)
    with open(paths[1], "w", encoding="utf-8") as f:
        f.write(to_json(result))
    write_image(paths[2], plot_errors(result))
    print(report, end="")
    print(f"mean joint error {result['mean_mm']:.2f} mm, max {result['max_mm']:.2f} mm over "
          f"{result['frames_evaluated']} frames; wrote {', '.join(paths)}")
    return result


def cmd_evaluate(args: argparse.Namespace) -> None:
    _evaluate(args.out, args.truth)


def _overlay(data: str, out: str, hand_file: Optional[str], fps: float) -> Dict[str, List[str]]:
    from .overlay import write_overlays

    hand = run_hand(out) if hand_file is None else _load_hand(hand_file)
    records = read_fit_poses(out, CommandError, "draw")
    dataset = Dataset.open(data)
    bar = ProgressBar("overlay")
    try:
        written = write_overlays(dataset, records, hand, out, fps=fps, progress=bar)
    finally:
        bar.close()
    print(f"wrote {len(written['png'])} PNGs and {len(written['mp4'])} MP4s to {os.path.join(out, 'overlay')}: "
          + ", ".join(written["mp4"]))
    return written


def cmd_overlay(args: argparse.Namespace) -> None:
    if not 0 < args.fps < float("inf"):
        raise CommandError(f"--fps must be positive and finite, got {args.fps}")
    _overlay(args.data, args.out, args.hand, args.fps)


def cmd_export(args: argparse.Namespace) -> None:
    from .export import export_run

    if not 0 < args.fps < float("inf"):
        raise CommandError(f"--fps must be positive and finite, got {args.fps}")
    written = export_run(args.out, args.format, args.to, args.smooth, fps=args.fps)
    what = args.format + ("" if args.smooth is None else f", smoothed by {args.smooth}")
    print(f"exported the poses of {os.path.join(args.out, 'poses.jsonl')} ({what}): {', '.join(written)}")


def cmd_cameras_import(args: argparse.Namespace) -> None:
    from .camera_formats import import_cameras

    if os.path.isdir(args.out):
        raise CommandError(f"--out {args.out}: is a folder; give the camera file to write, e.g. "
                           f"{os.path.join(args.out, 'cameras.json')}")
    if os.path.exists(args.out) and not args.overwrite:
        raise CommandError(f"--out {args.out}: exists; use --overwrite to replace it")
    cameras = import_cameras(args.format, args.paths, args.size)
    cameras.save(args.out)
    print(f"wrote {len(cameras)} cameras ({cameras.width}x{cameras.height}: {', '.join(cameras.names)}) "
          f"from {args.format} {' '.join(args.paths)} to {args.out}")


def cmd_cameras_check(args: argparse.Namespace) -> None:
    from .camera_check import check_cameras

    out = args.out if args.out is not None else os.path.join(args.data, "camera_check")
    paths = check_cameras(args.data, out)
    print(f"wrote {len(paths)} camera check images: {', '.join(paths)}")


def cmd_calibrate(args: argparse.Namespace) -> None:
    from .calibrate import calibrate_folder

    with _progress_bar("calibrate") as bar:
        summary = calibrate_folder(args.data, args.out, base_hand_file=args.hand, frames=args.frames, progress=bar)
    print(summary.get("message") or f"wrote the calibrated hand to {summary.get('hand', args.out)}")


def cmd_demo(args: argparse.Namespace) -> None:
    data, fit = os.path.join(args.out, "data"), os.path.join(args.out, "fit")
    _threads(args.threads, args.kernel_threads)
    print(f"1/4 synthesising a {args.frames}-frame binary {args.gesture!r} sequence from {args.cameras} cameras")
    _report_synth(data, synthesize(data, HandModel.default(), args.gesture, args.cameras, args.frames, args.size,
                                   binary=True, overwrite=True))
    print("2/4 tracking it")
    _fit(data, fit, None, TrackOptions(), _device(args.device), resume=False, overwrite=True)
    print("3/4 evaluating against the ground truth")
    result = _evaluate(fit, None)
    print("4/4 drawing overlays")
    written = _overlay(data, fit, None, 25.0)
    print(f"\ndemo done: mean 3D joint error {result['mean_mm']:.2f} mm (max {result['max_mm']:.2f} mm)\n"
          f"  data:     {data}\n  poses:    {os.path.join(fit, 'poses.jsonl')}\n"
          f"  errors:   {os.path.join(fit, 'evaluation.txt')}, {os.path.join(fit, 'evaluation.png')}\n"
          f"  overlays: {os.path.join(fit, 'overlay')} (PNGs; videos {', '.join(written['mp4'])})")


# ------------------------------------------------------------------------ parser

def _threshold(text: str) -> Optional[float]:
    if text == "otsu":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'otsu' or a number of 0-255, got {text!r}") from None
    if not 0 <= value <= 255:
        raise argparse.ArgumentTypeError(f"expected 'otsu' or a number of 0-255, got {text!r}")
    return value


class _CommandParser(argparse.ArgumentParser):
    """The parser of one command: positionals may come between options (``fit DATA --iterations 3 OUT``),
    and the output folder of :meth:`add_output` is given as the positional OUT or as ``--out OUT``."""

    _output = False
    _parsing = False

    def add_output(self, help: str) -> None:
        """The command's output folder, ``args.out``: ``OUT`` or ``--out OUT`` (both: the same folder)."""
        self.add_argument("out", nargs="?", metavar="OUT", help=f"{help} (or --out OUT)")
        self.add_argument("--out", dest="out_option", metavar="OUT", help="the same as the positional OUT")
        self._output = True

    def parse_known_args(self, args=None, namespace=None):
        """argparse's parse, with the positionals taken from anywhere among the options and ``out`` resolved."""
        # parse_known_intermixed_args parses through this method; a parser of subcommands (cameras) cannot intermix
        if self._parsing or self._subparsers is not None:
            return super().parse_known_args(args, namespace)
        self._parsing = True
        try:
            namespace, extras = self.parse_known_intermixed_args(args, namespace)
        finally:
            self._parsing = False
        if self._output:
            namespace.out = self._output_folder(namespace.out, vars(namespace).pop("out_option"))
        return namespace, extras

    def _output_folder(self, positional: Optional[str], option: Optional[str]) -> str:
        """The folder given as OUT or as ``--out``; a usage error (exit 2) for neither, or two that differ."""
        if positional is None and option is None:
            self.error("the following arguments are required: OUT (or --out OUT)")
        if positional is not None and option is not None and os.path.abspath(positional) != os.path.abspath(option):
            self.error(f"give the output folder once: OUT {positional} and --out {option} differ")
        return option if positional is None else positional


HAND_HELP = ("hand data file, or 'left' / 'right' for the built-in hands (default right; a file named left "
             "in the current folder: ./left)")


def _add_sequence_arguments(parser: argparse.ArgumentParser, size: Tuple[int, int]) -> None:
    """--gesture, --cameras, --frames and --size of a synthetic sequence (synth and demo)."""
    parser.add_argument("--gesture", choices=gesture_names(), default="fist", help="gesture (default fist)")
    parser.add_argument("--cameras", type=_positive_int, default=3, help="number of cameras (default 3)")
    parser.add_argument("--frames", type=_positive_int, default=25, help="number of frames (default 25)")
    parser.add_argument("--size", type=parse_size, default=size,
                        help=f"image size WxH (default {size[1]}x{size[0]})")


def _add_fit_options(parser: argparse.ArgumentParser, resume: str, overwrite: str) -> None:
    """The options of a fit, shared by fit and fit-many (``resume`` and ``overwrite``: their help texts)."""
    parser.add_argument("--hand", type=_hand_option, help=HAND_HELP)
    parser.add_argument("--iterations", type=int, default=TrackOptions.iterations,
                        help=f"LM iterations per frame, all parameters (default {TrackOptions.iterations})")
    parser.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="where to fit (default cpu)")
    parser.add_argument("--resume", action="store_true", help=resume)
    parser.add_argument("--overwrite", action="store_true", help=overwrite)
    parser.add_argument("--silhouette", choices=METHODS, default="auto",
                        help="how images become silhouettes (default auto: see the README)")
    parser.add_argument("--threshold", type=_threshold, default=None, metavar="otsu|T",
                        help="threshold for the threshold/background methods (default otsu)")
    parser.add_argument("--saturation", type=float, default=None,
                        help="renderer profile (default 0.5 for binary silhouettes, 1 for field images)")
    parser.add_argument("--dtype", choices=["float32", "float64"], default=TrackOptions.dtype,
                        help=f"fit precision (default {TrackOptions.dtype})")
    parser.add_argument("--no-limits", action="store_true", help="fit without the hand's joint limits")
    parser.add_argument("--tracker", choices=TRACKERS, default="robust",
                        help="robust (default): motion prediction, temporal prior, sharp profile and recovery "
                             "of suspect frames; paper: one start per frame from the previous pose, as in the "
                             "paper (see the README's robustness table)")
    parser.add_argument("--velocity-gain", type=_velocity_gain, default=TrackOptions.velocity_gain, metavar="G",
                        help="share of the last frame's motion the robust tracker's prediction carries on "
                             f"(default {TrackOptions.velocity_gain:g}: constant velocity; 0.75 held closing fists "
                             "better and lost faster random motion: see the README)")
    parser.add_argument("--unseen-gain", type=_unseen_gain, default=TrackOptions.unseen_gain, metavar="U",
                        help="the prediction's gain of a joint the last frame's silhouettes do not see, as a "
                             f"share of --velocity-gain (default {TrackOptions.unseen_gain:g}; 1: every joint "
                             "alike, the tracker of before; 0.75 holds closing fists better and loses fingers "
                             "passing through each other: see the README)")
    parser.add_argument("--release", type=_share_or_none, default=TrackOptions.release, metavar="R",
                        help="with 3 cameras or more, the robust tracker's fit refined again without the "
                             "temporal prior, kept where its silhouette cost is this share lower (e.g. 0.03; "
                             "default none: no release; it costs about a sixth of the rate: see the README)")
    parser.add_argument("--reseed", type=_share_or_none, default=TrackOptions.reseed, metavar="S",
                        help="the robust tracker's finger check also refits each finger from its re-seed of "
                             "lowest cost, kept where the silhouette cost is this share lower (default "
                             f"{TrackOptions.reseed:g}; none: no re-seeds, the tracker of before, e.g. to resume "
                             "its runs: see the README)")
    parser.add_argument("--polish", type=_margin_or_none, default=TrackOptions.polish, metavar="MM",
                        help="where the forearm was cut, the robust tracker's fit refined again on the frame "
                             f"cut afresh at the fit with this margin (default {TrackOptions.polish:g} mm; "
                             "none: no polish, the tracker of before, e.g. to resume its runs: see the README)")
    parser.add_argument("--no-arm-refit", action="store_true",
                        help="no refit of a suspect frame with the forearm modelled (the tracker of before, e.g. "
                             "to resume its runs; default: refitted where the cut leaves an arm: see the README)")
    parser.add_argument("--count-undecided", action="store_true",
                        help="the polish and the refinement count the pixels the forearm's cut leaves undecided "
                             "(1/2) in their data term, as the tracker of before did, e.g. to resume its runs "
                             "(default: left out there: see the README)")
    parser.add_argument("--smoothness", type=_weight_or_none, default=_TRACKER_DEFAULT, metavar="S",
                        help="the whole-sequence refinement: windows of frames refitted together with a prior "
                             "on every entry's acceleration of this strength (default "
                             f"{TrackOptions.smoothness:g} for the robust tracker, none for the paper's; none: each "
                             "frame's own fit, the tracker of before, e.g. to resume its runs: see the README)")
    parser.add_argument("--retrack", type=_distance_or_none, default=TrackOptions.retrack, metavar="MM",
                        help="the refinement's backward chains: frames it moved by more than this from their own "
                             f"fits are tracked again backwards from the frames after them (default "
                             f"{TrackOptions.retrack:g} mm; none: no chains, the tracker of before, e.g. to resume "
                             "its runs: see the README)")
    parser.add_argument("--placement", choices=["search", "hull"], default=TrackOptions.placement,
                        help="first frame without init.json: search the hand's orientation, or move the rest "
                             f"pose to the silhouettes' visual-hull centre (default {TrackOptions.placement})")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchconic", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_CommandParser)

    render = sub.add_parser("render", help="render the hand at rest from N cameras")
    render.add_output("output folder")
    render.add_argument("--hand", type=_hand_option, help=HAND_HELP)
    render.add_argument("--cameras", type=_positive_int, default=3, help="number of cameras (default 3)")
    render.add_argument("--size", type=parse_size, default=(240, 320), help="image size WxH (default 320x240)")
    render.add_argument("--tau", type=float, default=0.0, help="soft-min temperature (default 0: hard)")
    render.set_defaults(run=cmd_render)

    synth = sub.add_parser("synth", help="render a gesture sequence as a data folder with ground truth")
    synth.add_output("data folder to write")
    _add_sequence_arguments(synth, size=(240, 320))
    synth.add_argument("--binary", action="store_true",
                       help="write binary masks (default: the model's field as grey levels)")
    synth.add_argument("--noise", type=float, default=0.0, metavar="SIGMA",
                       help="std of Gaussian pixel noise, 1 = white (binary: re-thresholded); default 0")
    synth.add_argument("--seed", type=int, default=0, help="seed of the noise and of the hand's placement")
    synth.add_argument("--hand", type=_hand_option, help=HAND_HELP)
    synth.add_argument("--overwrite", action="store_true", help="replace a sequence synth wrote there before")
    synth.set_defaults(run=cmd_synth)

    fit = sub.add_parser("fit", help="track a data folder frame by frame")
    fit.add_argument("data", metavar="DATA", help="data folder (see the README's data layout)")
    fit.add_output("output folder for run.json, poses.jsonl, summary.json")
    _add_fit_options(fit, resume="continue the run in OUT where it stopped", overwrite="replace the run in OUT")
    fit.add_argument("--threads", type=_positive_int, default=1,
                     help="torch CPU threads (default 1: fastest for small images, and on a busy machine)")
    fit.add_argument("--kernel-threads", type=_positive_int, default=None, metavar="N", help=KERNEL_THREADS_HELP)
    fit.add_argument("--start", type=int, default=None, metavar="N",
                     help="first frame to track, a position in the data's frame order (default 0)")
    fit.add_argument("--stop", type=int, default=None, metavar="N",
                     help="track the frames before this position (default: to the end)")
    fit.add_argument("--step", type=int, default=None, metavar="N", help="track every N-th frame (default 1)")
    fit.add_argument("--smooth", choices=SMOOTHERS, default=None,
                     help="also write OUT/poses_smoothed.<method>.jsonl (poses.jsonl stays raw)")
    fit.set_defaults(run=cmd_fit)

    many = sub.add_parser("fit-many", help="track every data folder under ROOT, locally or on Ray")
    many.add_argument("root", metavar="ROOT", help="folder searched for data folders (folders holding cameras.json)")
    many.add_output("output root: OUT/<path of the data folder under ROOT>/ as fit writes it, OUT/summary.json")
    _add_fit_options(many, resume="continue every recording where it stopped (the default)",
                     overwrite="start every recording again")
    many.add_argument("--workers", type=_positive_int, default=None,
                      help="recordings at once (default: one per CPU; with --ray: as many as the cluster runs)")
    many.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                      help="run each recording as a Ray task on the cluster at ADDRESS (default: start a local "
                           "Ray); give OUT as --out, or put --ray last")
    many.set_defaults(run=cmd_fit_many)

    overlay = sub.add_parser("overlay", help="draw a fit on its input: PNGs and an MP4 per camera")
    overlay.add_argument("data", metavar="DATA", help="the data folder that was fitted")
    overlay.add_output("the fit's output folder (holds poses.jsonl); writes OUT/overlay/")
    overlay.add_argument("--hand", type=_hand_option,
                         help="hand data file, or left / right (default: the fit's, from run.json)")
    overlay.add_argument("--fps", type=float, default=25.0, help="video frame rate (default 25)")
    overlay.set_defaults(run=cmd_overlay)

    evaluate = sub.add_parser("evaluate", help="3D joint errors of a fit against ground truth")
    evaluate.add_output("the fit's output folder (holds poses.jsonl)")
    evaluate.add_argument("--truth", help="ground_truth.jsonl (default: the fitted data folder's)")
    evaluate.set_defaults(run=cmd_evaluate)

    export = sub.add_parser("export", help="a fit's poses as BVH, glTF, CSV, NPZ or per-view 2D joints")
    export.add_output("the fit's output folder (holds poses.jsonl); writes OUT/export/ unless --to")
    export.add_argument("--format", choices=EXPORT_FORMATS, required=True, help="what to write")
    export.add_argument("--smooth", choices=SMOOTHERS, default=None, help="smooth the poses first")
    export.add_argument("--to", metavar="PATH", default=None,
                        help="the file to write (default OUT/export/poses[_smoothed.METHOD].<ext>)")
    export.add_argument("--fps", type=float, default=25.0, help="frames per second of the animation (default 25)")
    export.set_defaults(run=cmd_export)

    cameras = sub.add_parser("cameras", help="import a calibration of another tool, or check cameras.json")
    actions = cameras.add_subparsers(dest="action", required=True, metavar="{import,check}", parser_class=_CommandParser)
    imported = actions.add_parser("import", help="convert a calibration file into a torchconic cameras.json")
    imported.add_argument("format", metavar="FORMAT", help="opencv, easymocap, anipose or colmap")
    imported.add_argument("paths", metavar="PATH", nargs="+",
                          help="the file or files of that format (easymocap: intri.yml extri.yml; colmap: "
                               "cameras.txt images.txt, or their folder)")
    imported.add_argument("--out", required=True, metavar="FILE", help="the camera file to write (DATA/cameras.json)")
    imported.add_argument("--size", type=parse_size, default=None,
                          help="image size WxH, for formats that do not store it")
    imported.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    imported.set_defaults(run=cmd_cameras_import)
    check = actions.add_parser("check", help="draw each camera's view of the other cameras (frustums, centres)")
    check.add_argument("data", metavar="DATA", help="data folder (cameras.json, and images or videos if any)")
    check.add_argument("--out", default=None, metavar="FOLDER", help="where to write (default DATA/camera_check/)")
    check.set_defaults(run=cmd_cameras_check)

    calibrate = sub.add_parser("calibrate", help="fit the user's hand shape to a data folder, as a hand file")
    calibrate.add_argument("data", metavar="DATA", help="data folder (see the README's data layout)")
    calibrate.add_output("the hand file to write (HAND.json)")
    calibrate.add_argument("--hand", type=_hand_option, metavar="BASE",
                           help="the hand to start from: a hand file, or left / right (default right)")
    calibrate.add_argument("--frames", default=None, metavar="N|NAME,NAME,...",
                           help="how many frames to calibrate on (chosen for diverse poses; default 10), or "
                                "their names")
    calibrate.set_defaults(run=cmd_calibrate)

    demo = sub.add_parser("demo", help="synth, fit, evaluate and overlay a short sequence")
    demo.add_output("output folder (data/ and fit/ inside; a previous demo there is replaced)")
    _add_sequence_arguments(demo, size=(120, 160))
    demo.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="where to fit (default cpu)")
    demo.add_argument("--threads", type=_positive_int, default=1,
                      help="torch CPU threads (default 1: fastest for small images, and on a busy machine)")
    demo.add_argument("--kernel-threads", type=_positive_int, default=None, metavar="N", help=KERNEL_THREADS_HELP)
    demo.set_defaults(run=cmd_demo)
    return parser


class _Handler(logging.StreamHandler):
    """Log lines as ``torchconic: message`` on the current stderr, erasing a progress bar first."""

    bar: Optional[ProgressBar] = None

    def __init__(self):
        super().__init__(sys.stderr)
        self.setFormatter(logging.Formatter("torchconic: %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        if self.bar is not None:
            self.bar.clear()
        super().emit(record)


def console(argv: Optional[List[str]] = None) -> int:
    """The ``torchconic`` command: :func:`main` in a process whose allocator keeps freed memory
    (:func:`~torchconic.app.allocator.keep_freed_memory`, measured to make a torch-path solver
    iteration about 20% faster); :func:`main` itself leaves the process as it finds it."""
    keep_freed_memory()
    return main(argv)


def main(argv: Optional[List[str]] = None) -> int:
    """Run the ``torchconic`` command ``argv`` (default ``sys.argv[1:]``) in this process; returns the exit status.

    Bad input prints one line and returns 2, Ctrl-C one line and 130; argparse's errors exit with 2;
    anything else propagates. The logging setup and torch's and the C kernel's thread counts are restored
    on return."""
    args = build_parser().parse_args(argv)
    threads = torch.get_num_threads()  # --threads is undone on return, for in-process callers
    kernel_threads = cpu_kernel.threads_setting()  # and --kernel-threads
    handler = _Handler()
    level, propagate = log.level, log.propagate  # restored on return too
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.propagate = False
    try:
        args.run(args)
    except (TorchconicError, OSError) as err:  # bad input; any other exception is a bug: its traceback stays
        message = " ".join(str(err).split())
        print(f"torchconic: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:  # a command may say more than "interrupted" (fit: where its frames are)
        print(f"torchconic: {str(err) or 'interrupted'}", file=sys.stderr)
        return 130
    finally:
        log.removeHandler(handler)
        log.setLevel(level)
        log.propagate = propagate
        torch.set_num_threads(threads)
        cpu_kernel.set_threads(kernel_threads)
    return 0


if __name__ == "__main__":  # python -m torchconic.app.cli: the same console() as python -m torchconic
    sys.exit(console())
