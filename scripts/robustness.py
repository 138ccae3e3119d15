"""Tracking robustness: the paper's tracker against the robust one, in the same run (a script, not a test).

    python scripts/robustness.py                       # the README's table and plot
    python scripts/robustness.py --frames 20 --seeds 0 --speeds 5 --cameras 3 --trackers paper robust

Sequences (binary silhouettes of the model's own hand, 320x240, float32, seeded):

* **random**: :func:`torchconic.app.synth.random_trajectory`, smooth random motion of the root
  and every finger within the joint limits at ``--speeds`` degrees of wrist turn per frame
  (the root also moves 1.2 mm and each finger joint up to 1.6 degrees per degree of wrist turn:
  5 is the issue's "brisk" motion), from ``--cameras`` cameras (:func:`~torchconic.cameras.demo_cameras`),
  ``--seeds`` sequences each. The fingers stop where they would pass into another part of the
  hand by more than ``--penetration-mm`` (1 mm; :func:`~torchconic.app.synth.kept_apart`); with
  ``--penetration-mm inf`` they sweep their limits through each other and the thumb through the
  palm, as in this script's measurements before (over 5 mm of overlap on half the frames, up to
  22 mm: a hidden finger then has no pose to be found at);
* **fist**: the closing fist of the paper's experiment (``gesture_states(hand, "fist")``) from
  ``--fist-cameras`` cameras.

Each mask gets speckle: every pixel flips with probability ``--speckle``. Every tracker starts
at the true first pose (this measures tracking; ``scripts/placement.py`` measures finding the
hand) and sees the same masks. Trackers (:class:`~torchconic.app.tracking.TrackOptions`), each
adding one part to the one before: ``paper`` (one start per frame from the previous pose, the
wide profile alone), ``motion`` (the constant-velocity prediction as the start), ``temporal``
(the temporal prior towards it), ``sharp`` (the annealed sharp profile, saturation 0.2), ``fine``
(a last stage on the sharper still 0.05 profile, which then judges the frames), ``recovery`` (suspect
frames refitted from many starts, re-acquisition) and ``robust`` (the default: all of them, the
forearm's erasing, which should cost nothing here: these masks have no forearm, and the
whole-sequence refinement, ``TrackOptions.smoothness``); and
``robust-border``, the default with an earlier erasing (only views whose data beyond the cut
reach the image border: ``forearm="erase-border"``); ``robust-plane``, the default with the erasing
of two sessions ago (the half-plane cut alone, no refit at the fit: ``forearm="erase-plane"``); and
``robust-nosweep``, the default without the recovery's finger sweep (``finger_sweep=False``);
and, only when named in ``--trackers``: ``robust-apart`` (3-4 times slower), the default with the
interpenetration prior (``interpenetration=1``); ``robust-previous``, the default before the
prediction was damped for entries the silhouettes do not see (``unseen_gain=1``);
``robust-release``, the default with the temporal prior released (``release=0.03``); and
``robust-noreseed``, the default without the finger check's re-seeds (``reseed=None``, the default
before them); ``robust-nosmooth``, the default without the whole-sequence refinement
(``smoothness=None``, the default before it); ``robust-noretrack``, the default without the
refinement's backward chains (``retrack=None``, the default before them). (``temporal``
and the trackers after it take the default's ``unseen_gain``.)

Per setting and tracker: the share of frames with every joint within 10 mm, the mean and worst
joint error, the longest loss (consecutive frames with some joint beyond 10 mm), the frames
the loss test flagged, and frames/s of the tracking loop (the fits and the loss signals; the
images are rendered beforehand). Writes ``robustness.json``, ``robustness.md`` (the table)
and ``robustness.png`` (success against speed) into ``--out``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Dict, List, Optional

import numpy as np
import torch

import torchconic as tc
from torchconic import cpu_kernel
from torchconic.app.allocator import keep_freed_memory
from torchconic.app.dataset import write_image
from torchconic.app.evaluation import figure_to_bgr, new_figure
from torchconic.app.gestures import gesture_states
from torchconic.app.synth import random_trajectory
from torchconic.app.tracking import PAPER_TRACKER, TrackOptions, Tracker, track_sequence, use_fit_threads
from torchconic.cameras import demo_cameras

from measure_tracking import _cpu  # the machine line of the other measurements (scripts/ is on sys.path)

# Each tracker adds one part to the one before it; "robust" is TrackOptions() (the default).
PAPER = PAPER_TRACKER
TRACKERS = {
    "paper": PAPER,
    "motion": {**PAPER, "motion": "velocity"},
    "temporal": {**PAPER, "motion": "velocity", "temporal": TrackOptions.temporal},
    "sharp": {**PAPER, "motion": "velocity", "temporal": TrackOptions.temporal,
              "sharp_saturation": TrackOptions.sharp_saturation},
    "fine": {**PAPER, "motion": "velocity", "temporal": TrackOptions.temporal,
             "sharp_saturation": TrackOptions.sharp_saturation, "fine_saturation": TrackOptions.fine_saturation},
    "recovery": {"forearm": "none", "smoothness": None},
    "robust": {},
    # The default before the forearm's erasing cut every view after a good frame: the same run's comparison.
    "robust-border": {"forearm": "erase-border"},
    # The default before the forearm's cut beside the hand and refit at the fit: the same run's comparison.
    "robust-plane": {"forearm": "erase-plane"},
    # The default before the recovery's finger sweep: the same run's comparison.
    "robust-nosweep": {"finger_sweep": False},
    # The default with the interpenetration prior (off by default): the same run's comparison.
    "robust-apart": {"interpenetration": 1.0},
    # The default before the prediction was damped where the silhouettes do not see an entry: the
    # same run's comparison.
    "robust-previous": {"unseen_gain": 1.0},
    # The default with the release of the temporal prior (TrackOptions.release; off by default).
    "robust-release": {"release": 0.03},
    # The default before the finger check's re-seeds (TrackOptions.reseed): the same run's comparison.
    "robust-noreseed": {"reseed": None},
    # The default before the whole-sequence refinement (TrackOptions.smoothness): the same run's comparison.
    "robust-nosmooth": {"smoothness": None},
    # The default without the refinement's backward chains (TrackOptions.retrack): the same run's comparison.
    "robust-noretrack": {"retrack": None},
}
# Measured only when named in --trackers.
ON_REQUEST = ("robust-apart", "robust-previous", "robust-release", "robust-noreseed", "robust-nosmooth",
              "robust-noretrack")
WITHIN_MM = 10.0


def render_masks(hand, cameras, states: torch.Tensor, speckle: float, seed: int) -> np.ndarray:
    """(F, C, H, W) float32 binary masks of ``states`` (F, D), each pixel flipped with probability ``speckle``."""
    renderer = tc.SilhouetteRenderer(hand, cameras)
    with torch.no_grad():
        masks = torch.cat([renderer(x) > 0 for x in states.split(8)]).numpy()
    flips = np.random.default_rng(seed).random(masks.shape) < speckle
    return (masks ^ flips).astype(np.float32)


def track(hand, cameras, masks: np.ndarray, truth: torch.Tensor, options: TrackOptions) -> Dict[str, float]:
    """Track ``masks`` from the true first pose; the errors against ``truth`` (F, D) and the rate."""
    tracker = Tracker(hand, cameras, options)
    init = truth[:1].to(tracker.dtype)
    start = time.perf_counter()
    fits = list(track_sequence(tracker, masks, init=init, refine=True))
    seconds = time.perf_counter() - start
    states = torch.cat([f.state for f in fits]).double()
    errors = (hand.joints(states) - hand.joints(truth)).norm(dim=-1)  # (F, J) mm
    worst = errors.amax(-1).numpy()
    lost, run = 0, 0
    for e in worst:
        run = run + 1 if e > WITHIN_MM else 0
        lost = max(lost, run)
    return {"within": float((worst <= WITHIN_MM).mean()), "mean_mm": float(errors.mean()),
            "max_mm": float(worst.max()), "longest_loss": lost, "suspect": sum(f.suspect for f in fits),
            "starts": sum(f.starts for f in fits), "fps": len(fits) / seconds}


def add_penetration_argument(parser: argparse.ArgumentParser, default: float) -> None:
    """``--penetration-mm`` (this script's and ``scripts/forearm.py``'s): the random motions' fingers stop
    where they would pass into another part by more than it (:func:`random_trajectory`'s
    ``penetration_mm``); ``inf``: they pass through. Check it with :func:`penetration`."""
    parser.add_argument("--penetration-mm", type=float, default=default,
                        help=f"the random motions' fingers stop where they would pass into another part by more "
                             f"than this (random_trajectory's penetration_mm; default {default:g}); inf: they pass "
                             f"through each other")


def penetration(parser: argparse.ArgumentParser, args) -> Optional[float]:
    """``--penetration-mm`` as :func:`random_trajectory` takes it (``inf``: None, no limit); a negative or
    NaN value is the parser's one-line error."""
    if not args.penetration_mm >= 0:
        parser.error(f"--penetration-mm must be >= 0 (inf: no limit), got {args.penetration_mm}")
    return None if math.isinf(args.penetration_mm) else args.penetration_mm


def settings(args, apart: Optional[float]) -> List[Dict]:
    """Every (sequence, cameras, seed) to measure, with its states (``apart``: :func:`penetration`)."""
    hand = tc.HandModel.default()
    out = []
    for speed in args.speeds:
        for cams in args.cameras:
            for seed in args.seeds:
                out.append({"sequence": "random", "speed": speed, "cameras": cams, "seed": seed,
                            "penetration_mm": apart,
                            "states": random_trajectory(hand, args.frames, speed, seed=seed, penetration_mm=apart)})
    fist = gesture_states(hand, "fist", args.fist_frames)
    for cams in args.fist_cameras:
        out.append({"sequence": "fist", "speed": None, "cameras": cams, "seed": 0, "states": fist})
    return out


def summarise(rows: List[Dict], trackers: List[str]) -> List[Dict]:
    """Rows grouped by (sequence, speed, cameras): seeds pooled (frame-weighted means, worst maxima)."""
    groups: Dict[tuple, List[Dict]] = {}
    for r in rows:
        groups.setdefault((r["sequence"], r["speed"], r["cameras"], r["tracker"]), []).append(r)
    table = []
    for (sequence, speed, cams, name), rs in groups.items():
        table.append({"sequence": sequence, "speed": speed, "cameras": cams, "tracker": name, "runs": len(rs),
                      "within": float(np.mean([r["within"] for r in rs])),
                      "mean_mm": float(np.mean([r["mean_mm"] for r in rs])),
                      "max_mm": float(max(r["max_mm"] for r in rs)),
                      "longest_loss": max(r["longest_loss"] for r in rs),
                      "suspect": sum(r["suspect"] for r in rs),
                      "fps": float(np.median([r["fps"] for r in rs]))})
    order = {t: i for i, t in enumerate(trackers)}
    table.sort(key=lambda r: (r["sequence"] != "random", r["speed"] or 0, r["cameras"], order[r["tracker"]]))
    return table


def markdown(table: List[Dict], header: str) -> str:
    lines = [header, "",
             "| sequence | cameras | tracker | frames within 10 mm | mean (mm) | worst (mm) | longest loss | "
             "flagged | frames/s |", "|---|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in table:
        name = f"random {r['speed']:g} deg/frame" if r["sequence"] == "random" else "fist"
        lines.append(f"| {name} | {r['cameras']} | {r['tracker']} | {100 * r['within']:.1f}% | {r['mean_mm']:.2f} | "
                     f"{r['max_mm']:.1f} | {r['longest_loss']} | {r['suspect']} | {r['fps']:.1f} |")
    return "\n".join(lines) + "\n"


def plot(table: List[Dict], path: str) -> None:
    """Success against speed: one panel per camera count, a line per tracker."""
    styles = {"paper": ("--", "0.45"), "motion": (":", "C1"), "temporal": ("-.", "C2"), "sharp": ((0, (1, 3)), "C4"),
              "fine": ((0, (3, 1, 1, 1)), "C5"),
              "recovery": ((0, (5, 1)), "C0"), "robust": ("-", "C3"), "robust-border": ("--", "C6"),
              "robust-nosweep": ("-.", "C7")}
    counts = sorted({r["cameras"] for r in table if r["sequence"] == "random"})
    figure = new_figure((360, 320 * max(1, len(counts))))
    for k, cams in enumerate(counts):
        axes = figure.add_subplot(1, len(counts), k + 1)
        for name, (style, colour) in styles.items():
            rs = sorted((r for r in table if r["sequence"] == "random" and r["cameras"] == cams and
                         r["tracker"] == name), key=lambda r: r["speed"])
            if rs:
                axes.plot([r["speed"] for r in rs], [100 * r["within"] for r in rs], linestyle=style, marker="o",
                          color=colour, label=name)
        axes.set_title(f"{cams} cameras", fontsize=9)
        axes.set_xlabel("wrist turn (degrees per frame)", fontsize=8)
        if k == 0:
            axes.set_ylabel("frames with every joint within 10 mm (%)", fontsize=8)
            axes.legend(fontsize=7)
        axes.set_ylim(0, 102)
        axes.grid(alpha=0.3)
        axes.tick_params(labelsize=7)
    figure.tight_layout()
    write_image(path, figure_to_bgr(figure))


def replot(out: str) -> None:
    """``--replot``: redraw ``out/robustness.png`` from ``out/robustness.json``."""
    with open(os.path.join(out, "robustness.json"), encoding="utf-8") as f:
        plot(json.load(f)["table"], os.path.join(out, "robustness.png"))


def main() -> int:
    keep_freed_memory()
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--fist-frames", type=int, default=40)
    parser.add_argument("--speeds", type=float, nargs="+", default=[2.0, 5.0, 10.0])
    parser.add_argument("--cameras", type=int, nargs="+", default=[2, 3, 4])
    parser.add_argument("--fist-cameras", type=int, nargs="*", default=[2, 3, 6])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--speckle", type=float, default=0.002)
    add_penetration_argument(parser, 1.0)
    parser.add_argument("--trackers", nargs="+", choices=list(TRACKERS),
                        default=[name for name in TRACKERS if name not in ON_REQUEST])
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--out", default="robustness")
    parser.add_argument("--replot", action="store_true", help="only redraw OUT/robustness.png from OUT/robustness.json")
    args = parser.parse_args()
    apart = penetration(parser, args)
    if args.replot:
        replot(args.out)
        return 0
    use_fit_threads()  # as torchconic fit: torch's ops on one thread, the C kernel on the idle cores
    W, H = (int(v) for v in args.size.split("x"))
    hand = tc.HandModel.default()
    os.makedirs(args.out, exist_ok=True)
    rows = []
    for setting in settings(args, apart):
        cameras = demo_cameras(setting["cameras"], (H, W))
        truth = setting.pop("states")
        masks = render_masks(hand, cameras, truth, args.speckle, setting["seed"] + 1000)
        for name in args.trackers:
            result = track(hand, cameras, masks, truth, TrackOptions(**TRACKERS[name]))
            rows.append({**setting, "tracker": name, **result})
            print(f"{setting['sequence']} speed {setting['speed']} cams {setting['cameras']} seed {setting['seed']} "
                  f"{name:9s}: within {100 * result['within']:5.1f}%  mean {result['mean_mm']:6.2f}  max "
                  f"{result['max_mm']:6.1f}  loss {result['longest_loss']:2d}  flagged {result['suspect']:2d}  "
                  f"{result['fps']:5.1f} fps", file=sys.stderr, flush=True)
    table = summarise(rows, args.trackers)
    fingers = "passing through each other" if apart is None else f"kept apart within {apart:g} mm"
    header = (f"Binary masks with {100 * args.speckle:g}% speckle, {W}x{H}, float32, {args.frames}-frame random "
              f"sequences (seeds {', '.join(map(str, args.seeds))}; fingers {fingers}) and the {args.fist_frames}-frame "
              f"fist; {_cpu()}; "
              f"torch {torch.__version__}, 1 torch thread, {cpu_kernel.get_threads()} kernel threads.\n"
              f"command: python scripts/robustness.py {' '.join(sys.argv[1:])}")
    text = markdown(table, header)
    with open(os.path.join(args.out, "robustness.md"), "w", encoding="utf-8") as f:
        f.write(text)
    with open(os.path.join(args.out, "robustness.json"), "w", encoding="utf-8") as f:
        json.dump({"rows": rows, "table": table}, f, indent=1)
    plot(table, os.path.join(args.out, "robustness.png"))
    print(text)
    print(f"wrote {args.out}/robustness.md, robustness.json, robustness.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
