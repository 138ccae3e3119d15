"""The paper's three kinds of experiment on synthetic data (a script, not a test; minutes on 2 cores).

    python scripts/reproduce_paper.py               # writes docs/results.md, docs/*.png, docs/results.json
    python scripts/reproduce_paper.py --frames 20   # quicker

Kaimakis & Lasenby (2007) section 5, with the hand closing into a fist:

1. *simulated data* rendered by the model itself (alpha images), 2 cameras;
2. *semi-realistic* binary silhouettes (the renders thresholded) with 2, 3 and 6 cameras;
3. binary silhouettes with a *model mismatch* (the data hand's bone lengths and ellipsoid
   radii differ from the fitted model's by a few percent) and pixel noise, with 3 and 6
   cameras, as a stand-in for real recordings.

Every experiment is tracked frame by frame (each frame from the previous estimate, the
first from the rest pose placed at the silhouettes' visual-hull centre) with and without
the hand file's joint limits. For each run: per-frame mean 3D joint error (mm) plotted
over the gesture, and mean, 95th percentile and max error, frames/s and iterations per frame.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import cv2
import numpy as np
import torch

import torchconic as tc
from torchconic.app.gestures import gesture_states
from torchconic.app.synth import demo_cameras
from torchconic.app.tracking import TrackOptions, Tracker

DOCS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs")


def mismatched_hand(hand: tc.HandModel, scale: float, seed: int) -> tc.HandModel:
    """The same hand with bone lengths and ellipsoid radii perturbed by up to +-scale (relative)."""
    rng = np.random.default_rng(seed)
    spec = hand.to_dict()
    for bone in spec["bones"]:
        bone["length"] *= 1 + rng.uniform(-scale, scale)
    for ell in spec["ellipsoids"]:
        ell["radii"] = [r * (1 + rng.uniform(-scale, scale)) for r in ell["radii"]]
    spec.pop("dof", None)
    return tc.HandModel(spec, source="mismatched hand")


def render_sequence(hand, cameras, states, binary: bool, noise: float, seed: int) -> torch.Tensor:
    """(F, C, H, W) targets: alpha renders, or binary silhouettes with a fraction `noise` of pixels flipped."""
    with torch.no_grad():
        images = tc.SilhouetteRenderer(hand, cameras)(states.double())
    if binary:
        images = (images > 0).double()
        if noise > 0:
            gen = torch.Generator().manual_seed(seed)
            flip = torch.rand(images.shape, generator=gen, dtype=torch.float64) < noise
            images = torch.where(flip, 1 - images, images)
    return images


def track(hand, cameras, targets, binary: bool, limits: bool):
    tracker = Tracker(hand, cameras, TrackOptions(limits=limits), binary=binary)
    x, errors_state, iterations = None, [], []
    t0 = time.perf_counter()
    for f in range(targets.shape[0]):
        target = tracker.target(targets[f].numpy())
        first = x is None
        init = tracker.place(target) if first else x
        fit = tracker.fit(target, init, first=first)
        x = fit.state
        errors_state.append(x.detach().double().cpu())
        iterations.append(fit.iterations)
    seconds = time.perf_counter() - t0
    return torch.cat(errors_state), seconds, iterations


def plot(curves, title: str, path: str, size=(300, 560)):
    """Per-frame mean joint error curves, drawn with OpenCV (no matplotlib dependency)."""
    H, W = size
    img = np.full((H, W, 3), 255, np.uint8)
    top = max(max(c) for _, c, _ in curves) * 1.1 + 1e-9
    frames = max(len(c) for _, c, _ in curves)
    left, right, up, down = 50, W - 10, 30, H - 35
    cv2.rectangle(img, (left, up), (right, down), (0, 0, 0), 1)
    for k in range(5):
        v = top * k / 4
        y = int(down - (down - up) * k / 4)
        cv2.putText(img, f"{v:.0f}" if top > 8 else f"{v:.1f}", (5, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    for i, (name, c, colour) in enumerate(curves):
        pts = np.stack([left + (right - left) * np.arange(len(c)) / max(frames - 1, 1),
                        down - (down - up) * np.asarray(c) / top], 1).astype(np.int32)
        cv2.polylines(img, [pts], False, colour, 2)
        cv2.putText(img, name, (left + 8, up + 16 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1)
    cv2.putText(img, title, (left, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.putText(img, "frame (hand closing into a fist) ->", (left, H - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.putText(img, "mm", (5, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.imwrite(path, img)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--size", default="320x240", help="image size WxH")
    parser.add_argument("--out", default=DOCS)
    args = parser.parse_args(argv)
    W, H = (int(v) for v in args.size.split("x"))
    os.makedirs(args.out, exist_ok=True)
    hand = tc.HandModel.default()
    truth = gesture_states(hand, "fist", args.frames)
    truth_joints = hand.joints(truth)
    data_hand = mismatched_hand(hand, 0.04, seed=3)
    experiments = [
        ("1 simulated", hand, 2, False, 0.0),
        ("2 binary", hand, 2, True, 0.0),
        ("2 binary", hand, 3, True, 0.0),
        ("2 binary", hand, 6, True, 0.0),
        ("3 mismatch+noise", data_hand, 3, True, 0.005),
        ("3 mismatch+noise", data_hand, 6, True, 0.005),
    ]
    colours = [(200, 0, 0), (0, 140, 0), (0, 0, 200), (160, 0, 160), (0, 130, 160), (90, 90, 90)]
    rows, curves = [], {}
    for name, data, num_cameras, binary, noise in experiments:
        cameras = demo_cameras(num_cameras, (H, W))
        targets = render_sequence(data, cameras, truth, binary, noise, seed=num_cameras)
        for limits in (False, True):
            states, seconds, iterations = track(hand, cameras, targets, binary, limits)
            per_frame = (hand.joints(states) - truth_joints).norm(dim=-1).mean(-1).numpy()
            all_errors = (hand.joints(states) - truth_joints).norm(dim=-1).flatten().numpy()
            row = dict(experiment=name, cameras=num_cameras, binary=binary, noise=noise, limits=limits,
                       mean_mm=float(all_errors.mean()), p95_mm=float(np.percentile(all_errors, 95)),
                       max_mm=float(all_errors.max()), fps=args.frames / seconds,
                       iterations_per_frame=float(np.mean(iterations)), per_frame_mean_mm=per_frame.tolist())
            rows.append(row)
            print(f"{name:18s} C={num_cameras} limits={'on ' if limits else 'off'}  mean {row['mean_mm']:6.2f} mm  "
                  f"p95 {row['p95_mm']:6.2f}  max {row['max_mm']:6.2f}  {row['fps']:5.2f} frames/s  "
                  f"{row['iterations_per_frame']:5.1f} it/frame", flush=True)
            curves.setdefault((name, limits), []).append((f"{num_cameras} cameras", per_frame, None))
    for i, ((name, limits), cs) in enumerate(sorted(curves.items())):
        cs = [(label, c, colours[k % len(colours)]) for k, (label, c, _) in enumerate(cs)]
        tag = name.split()[0] + ("_limits" if limits else "")
        plot(cs, f"experiment {name}, joint limits {'on' if limits else 'off'}: mean joint error",
             os.path.join(args.out, f"experiment{tag}.png"))
    machine = f"{platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__}, {torch.get_num_threads()} threads"
    lines = [f"Measured with `python scripts/reproduce_paper.py --frames {args.frames} --size {args.size}` on {machine}; "
             f"fist-closing gesture, {args.frames} frames, {W}x{H}, float32 tracker.", "",
             "| experiment | cameras | joint limits | mean (mm) | 95th pct (mm) | max (mm) | frames/s | iterations/frame |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['experiment']} | {r['cameras']} | {'on' if r['limits'] else 'off'} | {r['mean_mm']:.2f} | "
                     f"{r['p95_mm']:.2f} | {r['max_mm']:.2f} | {r['fps']:.2f} | {r['iterations_per_frame']:.1f} |")
    with open(os.path.join(args.out, "results.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump({"machine": machine, "frames": args.frames, "size": [W, H], "rows": rows}, f, indent=1)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
