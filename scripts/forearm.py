"""The forearm in the silhouettes: tracking with and without it, in the same run (a script, not a test).

    python scripts/forearm.py                               # the README's table
    python scripts/forearm.py --frames 20 --seeds 0 --ways plain arm erase

Sequences: :func:`torchconic.app.synth.random_trajectory` of the default hand (``--speed`` degrees
of wrist turn per frame, seeded; with ``--penetration-mm MM`` its fingers kept apart as in
``scripts/robustness.py``, whose default that is; here the default is ``inf``, the fingers passing
through each other, as this script's tables in the README were measured) for its 26 entries, and the wrist slowly flexing (+-``--flexion``
degrees) and deviating (+-half of it) relative to a ``--length`` mm forearm
(:func:`torchconic.forearm.with_forearm`; its radii across ``--width`` times the default's, a user's arm
that is not the arm the tracker's arm refit models); binary masks (``alpha > 0``), ``--size``, from
``--cameras`` cameras (:func:`~torchconic.cameras.demo_cameras`), rendered beforehand. The script
reports how many views show the forearm reaching the image border (as in real desk recordings).

Ways, each tracked by :class:`~torchconic.app.tracking.Tracker` with the default options from the
true first pose (``forearm`` as said):

* ``plain``: the same motion rendered without the forearm, ``forearm="none"`` (the reference);
* ``plain-erase``: the same with the tracker's erasing on (the default): what it costs a recording
  without a forearm;
* ``arm``: with the forearm, tracked with the plain 26-DOF hand, ``forearm="none"``: no handling;
* ``erase``: with the forearm, the tracker's own erasing (``forearm="erase"``, the default:
  :func:`torchconic.app.forearm.erase_forearm` at the expected pose, in every view after a good
  frame, else in the views where the data beyond the cut reach the border; the arm beside the hand
  too, and a suspect frame refitted once cut at its own fit);
* ``erase-counted`` (not in the default): the default with the cut's undecided pixels counted where a
  frame is refined (``ignore_undecided=False``, the default before this session);
* ``erase-plane``: the same with the half-plane cut alone and no refit (``forearm="erase-plane"``,
  the default two sessions ago);
* ``erase-border``: the half-plane with the border rule always (``forearm="erase-border"``, the
  default before that);
* ``cut`` (not in the default): every frame erased by the script at the previous fit with
  ``band=1``, a hard cut at each ``--margins`` value (no undecided band);
* ``model``: with the forearm, tracked with the forearm hand itself (28 DOF, the forearm's two
  entries starting at the truth's); only its first 26 joints are scored.

Per way: wrist (root joint) and fingertip errors (mean and worst, mm), the mean over all 26
joints, the share of frames with every joint within 10 mm, the frames the loss test flagged (each
one refitted from many starts by the recovery: the forearm's unexplained pixels make frames
suspect, which is what slows the unhandled tracker), and the erasing's cost per frame.
Writes ``forearm.json`` and ``forearm.md`` into ``--out``.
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
from torchconic.app.allocator import keep_freed_memory
from torchconic.app.forearm import erase_forearm
from torchconic.app.synth import random_trajectory
from torchconic.app.tracking import TrackOptions, Tracker, track_sequence, use_fit_threads
from torchconic.cameras import demo_cameras
from torchconic.forearm import with_forearm

# the same masks and motions as the robustness measurements (scripts/ is on sys.path)
from robustness import add_penetration_argument, penetration, render_masks

WITHIN_MM = 10.0
TIPS = ("distal_thumb", "distal_index", "distal_middle", "distal_ring", "distal_little")


def wrist_motion(frames: int, flexion_deg: float, seed: int) -> torch.Tensor:
    """(F, 2) the forearm's two entries (half-angle radians): slow sines of random phase, flexion up
    to +-flexion_deg and deviation up to +-flexion_deg / 2, about one swing per 40 frames."""
    rng = np.random.default_rng(seed + 7000)
    t = np.arange(frames) / 40.0
    phase = rng.uniform(0, 2 * math.pi, 2)
    half = math.radians(flexion_deg) / 2  # a state entry is half the angle (eq. 5)
    flex = half * np.sin(2 * math.pi * t + phase[0])
    dev = 0.5 * half * np.sin(2 * math.pi * 0.7 * t + phase[1])
    return torch.as_tensor(np.stack([flex, dev], 1))


def border_share(arm_masks: np.ndarray, hand_masks: np.ndarray) -> float:
    """Share of (frame, camera) views where forearm pixels (in the arm's masks, not the hand's) reach the border."""
    forearm = (arm_masks > 0) & ~(hand_masks > 0)
    edge = np.zeros(forearm.shape[-2:], dtype=bool)
    edge[[0, -1], :] = True
    edge[:, [0, -1]] = True
    return float((forearm & edge).any((-2, -1)).mean())


def track(hand, cameras, masks: np.ndarray, init: torch.Tensor, forearm: str, erase_with=None,
          margin: float = 0.0, band: float = 0.5, options: Optional[Dict] = None) -> Dict:
    """Fits (F, D) of ``masks`` from ``init`` (1, D) with ``TrackOptions(forearm=forearm, **options)``;
    with ``erase_with`` (the plain hand) the script first erases each frame's masks at the previous
    frame's fit itself (and times it)."""
    tracker = Tracker(hand, cameras, TrackOptions(forearm=forearm, **(options or {})))
    last = {"state": init.to(tracker.dtype), "ms": []}

    def targets():
        for m in masks:
            if erase_with is None:
                yield m
            else:
                start = time.perf_counter()
                clean = erase_forearm(m, cameras, erase_with, last["state"], margin_mm=margin, band=band)
                last["ms"].append(1e3 * (time.perf_counter() - start))
                yield clean

    fits = []
    start = time.perf_counter()
    # The refinement's fits come a window late, too late for a cut at the last pose (erase_with).
    for fit in track_sequence(tracker, targets(), init=init.to(tracker.dtype), refine=erase_with is None):
        last["state"] = fit.state  # read by targets() for the next frame
        fits.append(fit)
    seconds = time.perf_counter() - start
    return {"states": torch.cat([f.state for f in fits]).double(), "fps": len(fits) / seconds,
            "suspect": sum(f.suspect for f in fits),
            "erase_ms": float(np.mean(last["ms"])) if last["ms"] else None}


def score(hand, states: torch.Tensor, truth: torch.Tensor) -> Dict[str, float]:
    """Errors (mm) of the plain hand's joints at ``states[:, :D]`` against ``truth`` (F, D)."""
    D = hand.num_dof
    errors = (hand.joints(states[:, :D]) - hand.joints(truth)).norm(dim=-1)  # (F, J)
    tips = [hand.bone_names.index(name) + 1 for name in TIPS]
    return {"wrist_mean": float(errors[:, 0].mean()), "wrist_max": float(errors[:, 0].max()),
            "tips_mean": float(errors[:, tips].mean()), "tips_max": float(errors[:, tips].max()),
            "joints_mean": float(errors.mean()), "within": float((errors.amax(-1) <= WITHIN_MM).float().mean())}


def summarise(rows: List[Dict]) -> List[Dict]:
    """Seeds pooled per way: means of the means, worst of the maxima."""
    ways: Dict[str, List[Dict]] = {}
    for r in rows:
        ways.setdefault(r["way"], []).append(r)
    table = []
    for way, rs in ways.items():
        row = {"way": way, "runs": len(rs)}
        for key in ("wrist_mean", "tips_mean", "joints_mean", "within", "fps"):
            row[key] = float(np.mean([r[key] for r in rs]))
        for key in ("wrist_max", "tips_max"):
            row[key] = float(max(r[key] for r in rs))
        row["suspect"] = int(sum(r["suspect"] for r in rs))
        ms = [r["erase_ms"] for r in rs if r["erase_ms"] is not None]
        row["erase_ms"] = float(np.mean(ms)) if ms else None
        table.append(row)
    return table


def markdown(table: List[Dict], header: str) -> str:
    lines = [header, "", "| way | wrist mean (mm) | wrist max | fingertips mean | fingertips max | all joints mean | "
             "frames within 10 mm | flagged | erase ms/frame | frames/s |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in table:
        ms = f"{r['erase_ms']:.1f}" if r["erase_ms"] is not None else "-"
        lines.append(f"| {r['way']} | {r['wrist_mean']:.2f} | {r['wrist_max']:.1f} | {r['tips_mean']:.2f} | "
                     f"{r['tips_max']:.1f} | {r['joints_mean']:.2f} | {100 * r['within']:.1f}% | {r['suspect']} | "
                     f"{ms} | {r['fps']:.1f} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    keep_freed_memory()
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--speed", type=float, default=2.0, help="degrees of wrist turn per frame")
    parser.add_argument("--flexion", type=float, default=30.0, help="degrees of wrist flexion (+-)")
    parser.add_argument("--length", type=float, default=250.0, help="forearm length in mm")
    parser.add_argument("--width", type=float, default=1.0,
                        help="the forearm's radii across, times with_forearm's default (1.2 times the palm's widest)")
    parser.add_argument("--cameras", type=int, default=4)
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--margins", type=float, nargs="+", default=[10.0])
    parser.add_argument("--ways", nargs="+",
                        choices=["plain", "plain-erase", "arm", "erase", "erase-counted", "erase-plane", "erase-border",
                                 "cut", "model"],
                        default=["plain", "plain-erase", "arm", "erase", "erase-plane", "erase-border", "model"])
    add_penetration_argument(parser, math.inf)
    parser.add_argument("--out", default="forearm")
    args = parser.parse_args()
    if not (math.isfinite(args.width) and args.width > 0):
        parser.error(f"--width: expected a positive number, got {args.width:g}")
    apart = penetration(parser, args)
    use_fit_threads()  # as torchconic fit: torch's ops on one thread, the C kernel on the idle cores
    W, H = (int(v) for v in args.size.split("x"))
    hand = tc.HandModel.default()
    arm = with_forearm(hand, args.length)
    if args.width != 1.0:  # with_forearm's own default radii across (x, z), scaled
        arm = with_forearm(hand, args.length, [args.width * float(r) for r in arm.ellipsoid_radii[-1, [0, 2]]])
    cameras = demo_cameras(args.cameras, (H, W))
    os.makedirs(args.out, exist_ok=True)
    rows, borders = [], []
    for seed in args.seeds:
        truth = random_trajectory(hand, args.frames, args.speed, seed=seed, penetration_mm=apart)
        truth_arm = torch.cat([truth, wrist_motion(args.frames, args.flexion, seed)], 1)
        plain, masks = render_masks(hand, cameras, truth, 0.0, 0), render_masks(arm, cameras, truth_arm, 0.0, 0)
        borders.append(border_share(masks, plain))
        runs = []
        if "plain" in args.ways:
            runs.append(("plain", hand, plain, truth[:1], "none", None, 0.0, 0.5))
        if "plain-erase" in args.ways:
            runs.append(("plain, erasing on", hand, plain, truth[:1], "erase", None, 0.0, 0.5))
        if "arm" in args.ways:
            runs.append(("arm, no handling", hand, masks, truth[:1], "none", None, 0.0, 0.5))
        if "erase" in args.ways:
            runs.append(("arm, erased (default)", hand, masks, truth[:1], "erase", None, 0.0, 0.5))
        if "erase-counted" in args.ways:
            runs.append(("arm, erased, undecided counted", hand, masks, truth[:1], "erase", None, 0.0, 0.5,
                         {"ignore_undecided": False}))
        if "erase-plane" in args.ways:
            runs.append(("arm, erased by the half-plane alone", hand, masks, truth[:1], "erase-plane", None, 0.0, 0.5))
        if "erase-border" in args.ways:
            runs.append(("arm, erased at the border only", hand, masks, truth[:1], "erase-border", None, 0.0, 0.5))
        if "cut" in args.ways:
            runs += [(f"arm, hard cut {m:g} mm", hand, masks, truth[:1], "none", hand, m, 1.0) for m in args.margins]
        if "model" in args.ways:
            runs.append(("arm, model (28 DOF)", arm, masks, truth_arm[:1], "erase", None, 0.0, 0.5))
        for way, model, data, init, forearm, erase_with, margin, band, *options in runs:
            result = track(model, cameras, data, init, forearm, erase_with, margin, band, *options)
            row = {"way": way, "seed": seed, **score(hand, result["states"], truth), "fps": result["fps"],
                   "suspect": result["suspect"], "erase_ms": result["erase_ms"]}
            rows.append(row)
            print(f"seed {seed} {way:22s}: wrist {row['wrist_mean']:6.2f} / {row['wrist_max']:6.1f}  tips "
                  f"{row['tips_mean']:6.2f} / {row['tips_max']:6.1f}  joints {row['joints_mean']:6.2f}  within "
                  f"{100 * row['within']:5.1f}%  flagged {row['suspect']:2d}  {row['fps']:4.1f} fps", file=sys.stderr,
                  flush=True)
    table = summarise(rows)
    header = (f"Binary masks {W}x{H}, {args.cameras} cameras, {args.frames}-frame random sequences at "
              f"{args.speed:g} deg/frame (seeds {', '.join(map(str, args.seeds))}; fingers "
              f"{'passing through each other' if apart is None else f'kept apart within {apart:g} mm'}), "
              f"wrist flexing +-{args.flexion:g} "
              f"deg against a {args.length:g} mm forearm ({args.width:g} times the default width); forearm at "
              f"the image border in "
              f"{100 * float(np.mean(borders)):.0f}% of the views; default TrackOptions, true first pose; torch "
              f"{torch.__version__}, 1 thread.\ncommand: python scripts/forearm.py {' '.join(sys.argv[1:])}")
    text = markdown(table, header)
    with open(os.path.join(args.out, "forearm.md"), "w", encoding="utf-8") as f:
        f.write(text)
    with open(os.path.join(args.out, "forearm.json"), "w", encoding="utf-8") as f:
        json.dump({"rows": rows, "table": table, "border_share": borders}, f, indent=1)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
