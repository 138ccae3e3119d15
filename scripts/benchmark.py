"""Benchmark of the renderer, one solver iteration, and tracking (a script, never a test).

    python scripts/benchmark.py                 # headline table + sweep, JSON in benchmark_results/
    python scripts/benchmark.py --quick         # headline table only, fewer repeats
    python scripts/benchmark.py --device cuda --batch 1024   # on a GPU: also batch 1024 (poses/s)

Every figure is the median over repeats of wall time, measured in this run. The
reference paths (dense rasteriser with a dense Jacobian from torch.func.jvp, and
torch.func.jacfwd through the culled rasteriser) are timed in the same run, so
each speed-up is a ratio of numbers measured together. On CPU the fast path runs
the C kernel (torchconic/cpu_kernel.py); the same fast path in torch ops only
(``*_torch_ms``, the path CUDA and autograd take) is timed beside it, and the
tracker's error is compared with the torch path's in float64.

One solver iteration = what one LM iteration of ``tc.fit(..., linearize_trials=True)``
costs (the tracker's setting): render, residual and normal equations at the
state, and the damped solve for the step (the trial's own normal equations are
the next iteration's). The jacfwd and dense paths do the same work with their
own Jacobians.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import torch

import torchconic as tc
from torchconic import backend
from torchconic.app.allocator import keep_freed_memory
from torchconic.cameras import demo_cameras

TARGETS = {"iteration_ms": 4.0, "tracking_fps": 25.0, "speedup_vs_jacfwd": 50.0}


def _sync() -> None:
    """Wait for queued GPU work, so that wall time covers it."""
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


def median_ms(fn, repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        _sync()
        t0 = time.perf_counter()
        fn()
        _sync()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def _solve(JtJ, Jtr):
    n = JtJ.shape[-1]
    A = JtJ + 1e-3 * torch.diag_embed(JtJ.diagonal(dim1=-2, dim2=-1)) + 1e-9 * torch.eye(n, dtype=JtJ.dtype,
                                                                                         device=JtJ.device)
    return torch.linalg.solve(A, Jtr[..., None])[..., 0]


def _setup(num_cameras, size, batch, dtype, device):
    hand = tc.HandModel.default().to(device)
    cams = demo_cameras(num_cameras, size).to(device=device, dtype=dtype)
    gen = torch.Generator().manual_seed(0)
    x = hand.rest_state(batch, dtype=dtype, device=device)
    x[:, 3:] += (0.15 * torch.randn(batch, 23, generator=gen, dtype=dtype)).to(device)
    renderer = tc.SilhouetteRenderer(hand, cams)
    with torch.no_grad():
        target = (renderer(x + 0.02) > 0).to(dtype)
    return hand, cams, renderer, x, target


def iteration_fast(renderer, x, target):
    JtJ, Jtr, _ = renderer.normal_equations(x, target)
    return x + _solve(JtJ, Jtr)


def iteration_jacfwd(renderer, x, target):
    J = renderer.jacobian(x, method="jacfwd")
    with torch.no_grad():
        r = (target - renderer(x)).reshape(x.shape[0], -1)
        JtJ, Jtr = J.transpose(1, 2) @ J, (J.transpose(1, 2) @ r[..., None])[..., 0]
        return x + _solve(JtJ, Jtr)


def iteration_dense(dense, x, target):
    """The plain reference: dense rasteriser, Jacobian column by column with torch.func.jvp."""
    eye = torch.eye(x.shape[1], dtype=x.dtype, device=x.device)
    cols = [torch.func.jvp(dense, (x,), (eye[k].expand_as(x),))[1].reshape(x.shape[0], -1) for k in range(x.shape[1])]
    J = torch.stack(cols, -1)
    with torch.no_grad():
        r = (target - dense(x)).reshape(x.shape[0], -1)
        JtJ, Jtr = J.transpose(1, 2) @ J, (J.transpose(1, 2) @ r[..., None])[..., 0]
        return x + _solve(JtJ, Jtr)


def headline(args, dtype, device):
    hand, cams, renderer, x, target = _setup(3, (240, 320), 1, dtype, device)
    dense = tc.SilhouetteRenderer(hand, cams, method="dense")
    rows = {}
    with torch.no_grad():
        rows["render_ms"] = median_ms(lambda: renderer(x), args.repeats)
        rows["render_dense_ms"] = median_ms(lambda: dense(x), max(3, args.repeats // 5))
        rows["iteration_ms"] = median_ms(lambda: iteration_fast(renderer, x, target), args.repeats)
        with backend.torch_only():  # the same fast path in torch ops only (CUDA's and autograd's path)
            rows["render_torch_ms"] = median_ms(lambda: renderer(x), args.repeats)
            rows["iteration_torch_ms"] = median_ms(lambda: iteration_fast(renderer, x, target), args.repeats)
    rows["iteration_jacfwd_ms"] = median_ms(lambda: iteration_jacfwd(renderer, x, target), max(3, args.repeats // 5))
    if not args.quick:
        rows["iteration_dense_ms"] = median_ms(lambda: iteration_dense(dense, x, target), 3, warmup=0)
    rows["speedup_vs_torch"] = rows["iteration_torch_ms"] / rows["iteration_ms"]
    rows["speedup_vs_jacfwd"] = rows["iteration_jacfwd_ms"] / rows["iteration_ms"]
    if "iteration_dense_ms" in rows:
        rows["speedup_vs_dense"] = rows["iteration_dense_ms"] / rows["iteration_ms"]
    return rows


def tracking_fps(dtype, device, frames: int = 50, num_cameras: int = 3, size=(240, 320)):
    """Frames/s of the tracker (default options, hull placement) on a binary fist-closing sequence, in memory."""
    from torchconic.app.gestures import gesture_states
    from torchconic.app.tracking import TrackOptions, Tracker, track_sequence

    hand = tc.HandModel.default()
    cams = demo_cameras(num_cameras, size)
    truth = gesture_states(hand, "fist", frames)
    with torch.no_grad():
        targets = (tc.SilhouetteRenderer(hand, cams)(truth) > 0).double()
    # placement="hull": the steady tracking rate; the first-frame search (about 0.7 s once per
    # sequence, scripts/placement.py) would dominate a 50-frame sequence.
    options = TrackOptions(dtype=str(dtype).split(".")[-1], placement="hull")
    tracker = Tracker(hand, cams, options, binary=True, device=device)
    t0 = time.perf_counter()
    states = [fit.state.double().cpu() for fit in track_sequence(tracker, targets.numpy())]
    seconds = time.perf_counter() - t0
    error = (hand.joints(torch.cat(states)) - hand.joints(truth)).norm(dim=-1).mean().item()
    return frames / seconds, error


def sweep(args, dtype, device):
    results = []
    configs = [(3, (120, 160), 1), (3, (240, 320), 1), (3, (480, 640), 1)]
    configs += [(c, (240, 320), 1) for c in (1, 2, 4, 6)]
    configs += [(3, (240, 320), b) for b in (4, 16, 64, *args.batch)]
    for num_cameras, size, batch in configs:
        _, _, renderer, x, target = _setup(num_cameras, size, batch, dtype, device)
        with torch.no_grad():
            render = median_ms(lambda: renderer(x), max(3, args.repeats // 2))
            iteration = median_ms(lambda: iteration_fast(renderer, x, target), max(3, args.repeats // 2))
        row = dict(cameras=num_cameras, height=size[0], width=size[1], batch=batch, render_ms=render,
                   iteration_ms=iteration, poses_per_s=1000 * batch / iteration)
        print(f"  C={num_cameras} {size[1]}x{size[0]} B={batch:3d}: render {render:8.2f} ms  "
              f"iteration {iteration:8.2f} ms  ({row['poses_per_s']:.0f} pose-iterations/s)", flush=True)
        results.append(row)
    return results


def plot(results, path):
    """Time per iteration against work (pixels x cameras x batch), log-log, drawn with matplotlib (Agg)."""
    from torchconic.app.evaluation import new_figure

    def varied(r):  # which sweep of sweep() the row belongs to
        return "batch" if r["batch"] > 1 else ("cameras" if r["cameras"] != 3 else "size")

    figure = new_figure((360, 520))
    axes = figure.add_subplot()
    for kind, colour in {"size": "tab:blue", "cameras": "tab:green", "batch": "tab:red"}.items():
        rows = [r for r in results if varied(r) == kind]
        axes.scatter([r["cameras"] * r["height"] * r["width"] * r["batch"] for r in rows],
                     [r["iteration_ms"] for r in rows], s=22, color=colour, label=f"vary {kind}")
    axes.set_xscale("log")
    axes.set_yscale("log")
    axes.grid(which="both", color="0.92")
    axes.set_axisbelow(True)
    axes.tick_params(labelsize=7)
    axes.set_xlabel("pixels x cameras x batch", fontsize=8)
    axes.set_ylabel("ms per solver iteration", fontsize=8)
    axes.set_title("solver iteration time against work", fontsize=9)
    axes.legend(fontsize=7, loc="upper left")
    figure.tight_layout()
    figure.savefig(path)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="headline only, fewer repeats")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1, as torchconic fit)")
    parser.add_argument("--out", default="benchmark_results")
    parser.add_argument("--batch", type=int, action="append", default=[],
                        help="extra batch size for the sweep (repeatable), e.g. --device cuda --batch 1024")
    args = parser.parse_args(argv)
    keep_freed_memory()  # as the torchconic command does (torchconic/allocator.py)
    if args.quick:
        args.repeats = min(args.repeats, 7)
    torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    device = torch.device(args.device)
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, " \
              f"{torch.get_num_threads()} threads, {args.device}, {args.dtype}"
    print(f"torchconic benchmark on {machine}")
    print("Headline: default hand, 3 cameras 320x240, batch 1")
    rows = headline(args, dtype, device)
    for key, value in rows.items():
        target = ""
        if key == "iteration_ms":
            target = f"   (target <= {TARGETS['iteration_ms']} ms)"
        if key == "speedup_vs_jacfwd":
            target = f"   (target >= {TARGETS['speedup_vs_jacfwd']}x)"
        unit = "x" if key.startswith("speedup") else ""
        print(f"  {key:24s} {value:10.2f}{unit}{target}")
    if not args.quick:
        fps, error = tracking_fps(dtype, device)
        rows["tracking_fps"], rows["tracking_mean_joint_error_mm"] = fps, error
        print(f"  {'tracking_fps':24s} {fps:10.2f}   (target >= {TARGETS['tracking_fps']} frames/s; "
              f"50-frame binary fist, mean joint error {error:.2f} mm)")
        # The error's reference: the same tracker through the torch path, in float64 (the exact
        # algorithm) and in the run's dtype; the fast path in float64 should reproduce the first.
        fps64, error64 = tracking_fps(torch.float64, device)
        with backend.torch_only():
            ref_fps, ref_error = tracking_fps(torch.float64, device)
            ref_run_fps, ref_run_error = tracking_fps(dtype, device)
        rows.update(tracking_fps_float64=fps64, tracking_float64_mean_joint_error_mm=error64,
                    tracking_reference_fps=ref_fps, tracking_reference_mean_joint_error_mm=ref_error,
                    tracking_reference_run_dtype_fps=ref_run_fps,
                    tracking_reference_run_dtype_mean_joint_error_mm=ref_run_error)
        print(f"  {'tracking_fps_float64':24s} {fps64:10.2f}   (mean joint error {error64:.4f} mm)")
        print(f"  {'tracking_reference_fps':24s} {ref_fps:10.2f}   (torch path, float64: mean joint error "
              f"{ref_error:.4f} mm; {args.dtype}: {ref_run_fps:.2f} frames/s, {ref_run_error:.4f} mm)")
        print(f"  fast path vs reference, mean joint error: float64 {error64 - ref_error:+.4f} mm, "
              f"{args.dtype} {error - ref_error:+.4f} mm (the reference's own {args.dtype} run: "
              f"{ref_run_error - ref_error:+.4f} mm)")
    report = {"machine": machine, "headline": rows}
    if not args.quick:
        print("Sweep (time per render / per solver iteration):")
        report["sweep"] = sweep(args, dtype, device)
        os.makedirs(args.out, exist_ok=True)
        plot(report["sweep"], os.path.join(args.out, "scaling.png"))
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "benchmark.json"), "w") as f:
        json.dump(report, f, indent=1)
    print(f"wrote {args.out}/benchmark.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
