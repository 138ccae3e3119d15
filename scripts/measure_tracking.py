"""Tracking accuracy and speed on the paper's binary fist-closing sequence (a script, not a test).

    python scripts/measure_tracking.py                      # 6, 3 and 2 cameras, 50 frames, 320x240
    python scripts/measure_tracking.py --frames 10 --cameras 3

For each camera count: ``torchconic synth`` of the ``fist`` gesture (binary masks, seed 0), then
``torchconic fit`` with the default options, timed (frames/s counts the fit loop: reading the
images, silhouettes, fitting, writing poses, the first frame's search; "steady" counts only the
frames fitted from one start, summary.json's ``steady_frames_per_second``), then the 3D joint
errors against the ground truth.
Prints a Markdown table for the README, with the machine and the command.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile

import torch

import torchconic as tc
from torchconic.app.allocator import keep_freed_memory
from torchconic.app.cli import parse_size
from torchconic.app.evaluation import joint_errors
from torchconic.app.poses import POSE_KEYS, read_records
from torchconic.app.synth import synthesize
from torchconic.app.tracking import TrackOptions, track_folder, use_fit_threads


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        return f"{names[0]}, {len(names)} cores" if names else platform.processor()
    except OSError:
        return platform.processor() or platform.machine()


def main() -> int:
    keep_freed_memory()  # as the torchconic command does (torchconic/allocator.py)
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=50)
    parser.add_argument("--size", type=parse_size, default=(240, 320), help="WxH (default 320x240)")
    parser.add_argument("--cameras", type=int, nargs="+", default=[6, 3, 2])
    parser.add_argument("--gesture", default="fist")
    parser.add_argument("--out", help="folder for the data and fits (default: a new temporary folder)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1, as torchconic fit)")
    parser.add_argument("--dtype", default=TrackOptions.dtype, choices=["float32", "float64"])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    args = parser.parse_args()
    use_fit_threads(args.threads)  # as torchconic fit (the C kernel on the idle cores)
    out = args.out or tempfile.mkdtemp(prefix="torchconic-measure-")
    hand = tc.HandModel.default()
    H, W = args.size
    rows = []
    for cameras in args.cameras:
        data, fit = os.path.join(out, f"data_{cameras}"), os.path.join(out, f"fit_{cameras}")
        synthesize(data, hand, args.gesture, cameras, args.frames, (H, W), binary=True, seed=0, overwrite=True)
        summary = track_folder(data, fit, hand, TrackOptions(dtype=args.dtype), device=args.device, overwrite=True)
        poses = read_records(os.path.join(fit, "poses.jsonl"), POSE_KEYS)[0]
        result = joint_errors(poses, read_records(os.path.join(data, "ground_truth.jsonl"))[0])
        rows.append((cameras, result["mean_mm"], result["max_mm"], result["frames"][-1]["mean_mm"],
                     summary["frames_per_second"], summary["seconds"], summary["steady_frames_per_second"] or 0.0))
        print(f"{cameras} cameras: mean {rows[-1][1]:.2f} mm, max {rows[-1][2]:.2f} mm, last frame "
              f"{rows[-1][3]:.2f} mm, {rows[-1][4]:.2f} frames/s ({summary['seconds']:.2f} s; steady "
              f"{rows[-1][6]:.2f} frames/s over {summary['steady_frames']} frames)", file=sys.stderr, flush=True)
    device = torch.cuda.get_device_name() if args.device == "cuda" else _cpu()
    print(f"\nBinary {args.gesture} sequence, {args.frames} frames, {W}x{H}; {device}; torch {torch.__version__}, "
          f"{args.threads} thread(s), {args.dtype}\n")
    print("| cameras | mean joint error (mm) | max joint error (mm) | mean error, last frame (mm) | frames/s | steady frames/s |")
    print("|---:|---:|---:|---:|---:|---:|")
    for cameras, mean, worst, last, fps, _, steady in rows:
        print(f"| {cameras} | {mean:.2f} | {worst:.1f} | {last:.2f} | {fps:.2f} | {steady:.2f} |")
    print(f"\ncommand: python scripts/measure_tracking.py {' '.join(sys.argv[1:])}".rstrip())
    print(f"data and fits in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
