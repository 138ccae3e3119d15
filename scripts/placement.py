"""First-frame placement without init.json: the global search against the visual-hull placement
(a script, not a test).

    python scripts/placement.py                       # 40 hands, 3 and 4 cameras, 320x240
    python scripts/placement.py --hands 10 --cameras 3 --seed 7

Each hand (:func:`turned_hands`, seeded) has a uniformly random root orientation and mildly bent
fingers, centred near the cameras' target; its binary silhouettes (alpha > 0) are the first frame.
Both placements (``TrackOptions(placement="search")`` and ``"hull"``) then fit that frame as the
tracker does (float32, default options), in the same run, one after the other per hand. A hand
is placed when every joint is within 5 mm of the truth. Prints a Markdown table for the README,
with the machine and the command; seconds are per first frame (placement and LM).
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
import torch

import torchconic as tc
from torchconic import cpu_kernel
from torchconic.app.gestures import gesture_states
from torchconic.app.synth import demo_cameras
from torchconic.app.tracking import TrackOptions, Tracker, track_sequence, use_fit_threads

PLACED_MM = 5.0


def turned_hands(hand, num: int, seed: int) -> torch.Tensor:
    """``num`` float64 states (num, D): a uniformly random root orientation (a normalised Gaussian
    quaternion), fingers mildly bent (the ``fist`` gesture up to 40% of the way, plus up to
    +-0.05 per entry, within the joint limits), the ellipsoids' mean centre within 20 mm (per
    axis) of the origin, the demo cameras' target. Assumes the default hand's layout (3 root
    rotation entries first)."""
    rng = np.random.default_rng(seed)
    fist = gesture_states(hand, "fist", 101)
    lower, upper = hand.joint_limits(torch.float64)
    states = []
    for _ in range(num):
        q = rng.normal(size=4)
        q *= np.sign(q[0]) / np.linalg.norm(q)
        x = fist[int(rng.integers(0, 41))].clone()
        x[6:] += torch.as_tensor(rng.uniform(-0.05, 0.05, hand.num_dof - 6))
        x = torch.maximum(torch.minimum(x, upper), lower)
        axis = np.linalg.norm(q[1:])
        x[3:6] = torch.as_tensor(q[1:] / axis * math.atan2(axis, q[0]))
        x[:3] += torch.as_tensor(rng.uniform(-20, 20, 3)) - hand.ellipsoids(x[None])[0][0].mean(0)
        states.append(x)
    return torch.stack(states)


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        return f"{names[0]}, {len(names)} cores" if names else "cpu"
    except OSError:
        return "cpu"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--hands", type=int, default=40, help="hands per camera count (default 40)")
    parser.add_argument("--cameras", type=int, nargs="+", default=[3, 4], help="camera counts (default 3 4)")
    parser.add_argument("--size", default="320x240", help="image size WxH (default 320x240)")
    parser.add_argument("--seed", type=int, default=2026, help="seed of the hands (default 2026)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as torchconic fit)")
    args = parser.parse_args()
    use_fit_threads(args.threads)  # as torchconic fit (the C kernel on the idle cores)
    width, height = (int(v) for v in args.size.lower().split("x"))
    hand = tc.HandModel.default()
    truth = turned_hands(hand, args.hands, args.seed)
    print(f"machine: {_cpu()}, torch {torch.__version__}, {args.threads} torch / {cpu_kernel.get_threads()} kernel "
          f"threads; "
          f"command: python scripts/{' '.join(['placement.py'] + sys.argv[1:])}\n")
    print("| cameras | placement | placed (every joint <= 5 mm) | median max joint error (mm) | s per first frame (mean / max) |")
    print("|---|---|---|---|---|")
    for num_cameras in args.cameras:
        cams = demo_cameras(num_cameras, (height, width))
        with torch.no_grad():
            targets = (tc.SilhouetteRenderer(hand, cams)(truth) > 0).float().numpy()
        trackers = {p: Tracker(hand, cams, TrackOptions(placement=p)) for p in ("search", "hull")}
        errors = {p: [] for p in trackers}
        seconds = {p: [] for p in trackers}
        for k in range(args.hands):
            for placement, tracker in trackers.items():  # interleaved: both see the same machine load
                start = time.perf_counter()
                fit = next(track_sequence(tracker, [targets[k]]))
                seconds[placement].append(time.perf_counter() - start)
                error = (hand.joints(fit.state.double()) - hand.joints(truth[k:k + 1])).norm(dim=-1).max()
                errors[placement].append(float(error))
            print(f"  hand {k}: search {errors['search'][-1]:.1f} mm {seconds['search'][-1]:.2f} s, "
                  f"hull {errors['hull'][-1]:.1f} mm {seconds['hull'][-1]:.2f} s", file=sys.stderr, flush=True)
        for placement in trackers:
            e, s = np.array(errors[placement]), np.array(seconds[placement])
            placed = int((e <= PLACED_MM).sum())
            print(f"| {num_cameras} | {placement} | {placed}/{len(e)} ({100 * placed / len(e):.0f}%) | "
                  f"{np.median(e):.1f} | {s.mean():.2f} / {s.max():.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
