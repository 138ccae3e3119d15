"""Benchmark of the renderer, one solver iteration, and tracking (a script, never a test).

    python scripts/benchmark.py                 # headline table + sweep, JSON in benchmark_results/
    python scripts/benchmark.py --quick         # headline table only, fewer repeats
    python scripts/benchmark.py --device cuda --batch 1024   # on a GPU: also batch 1024 (poses/s)
    python scripts/benchmark.py --learning      # the learning section only (renderer under autograd)
    python scripts/benchmark.py --tracking      # the tracking rate only: default and paper's tracker, same run
                                                # (also the default on one kernel thread, and with its
                                                # reduction and LM step as the torch references)
    python scripts/benchmark.py --search        # the first-frame search only: its LM batches compact
                                                # (FitOptions.compact) against every row, same run

Every figure is the median over repeats of wall time, measured in this run. The
reference paths (dense rasteriser with a dense Jacobian from torch.func.jvp, and
torch.func.jacfwd through the culled rasteriser) are timed in the same run, so
each speed-up is a ratio of numbers measured together. On CPU the fast path runs
the C kernel (torchconic/cpu_kernel.py); the same fast path in torch ops only
(``*_torch_ms``, the path CUDA and autograd take) is timed beside it, and the
tracker's error is compared with the torch path's in float64.

The learning section times the renderer as a layer under autograd (hard and soft mode):
forward, forward + backward (``image.backward(grad)``: the renderer's own cost) and a training
step (batch 32: forward, L2 loss against target silhouettes, backward, an Adam step on the
poses), per pose, the fast path (the C kernel's render and VJP) and the torch reference in
the same run, on ``--learning-threads`` torch threads (default: all cores, torch's default),
each figure as the min and the median of the repeats (the min is the less noisy one on a
shared machine).

One solver iteration = what one LM iteration of ``tc.fit(..., linearize_trials=True)``
costs (the tracker's setting): render, residual and normal equations at the
state, and the damped solve for the step (the trial's own normal equations are
the next iteration's). The jacfwd and dense paths do the same work with their
own Jacobians.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import sys
import time
from typing import Optional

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


def tracking_fps(dtype, device, frames: int = 50, num_cameras: int = 3, size=(240, 320), paper: bool = False,
                 kernel_threads=None, options=None):
    """Frames/s of the tracker (default options, or the paper's with ``paper``; hull placement; ``options``:
    a dict of other :class:`TrackOptions` fields) on a binary fist-closing sequence, in memory, and its
    mean joint error; the C kernel on ``kernel_threads`` threads (None: as ``torchconic fit`` gives it,
    the idle cores up to ``KERNEL_THREADS``)."""
    from torchconic import cpu_kernel
    from torchconic.app.tracking import KERNEL_THREADS, idle_threads

    saved = cpu_kernel.threads_setting()
    cpu_kernel.set_threads(idle_threads(KERNEL_THREADS) if kernel_threads is None else kernel_threads)
    try:
        return _tracking_fps(dtype, device, frames, num_cameras, size, paper, options or {})
    finally:
        cpu_kernel.set_threads(saved)


def _tracking_fps(dtype, device, frames, num_cameras, size, paper, options):
    from torchconic.app.gestures import gesture_states
    from torchconic.app.tracking import TrackOptions, Tracker, track_sequence

    hand = tc.HandModel.default()
    cams = demo_cameras(num_cameras, size)
    truth = gesture_states(hand, "fist", frames)
    with torch.no_grad():
        targets = (tc.SilhouetteRenderer(hand, cams)(truth) > 0).double()
    # placement="hull": the steady tracking rate; the first-frame search (about 0.7 s once per
    # sequence, scripts/placement.py) would dominate a 50-frame sequence.
    settings = dict(dtype=str(dtype).split(".")[-1], placement="hull", **options)
    options = TrackOptions.paper(**settings) if paper else TrackOptions(**settings)
    tracker = Tracker(hand, cams, options, binary=True, device=device)
    t0 = time.perf_counter()
    states = [fit.state.double().cpu() for fit in track_sequence(tracker, targets.numpy(), refine=True)]
    seconds = time.perf_counter() - t0
    error = (hand.joints(torch.cat(states)) - hand.joints(truth)).norm(dim=-1).mean().item()
    return frames / seconds, error


LEARNING_TARGETS = {"soft_forward_ms": 1.5, "hard_forward_backward_ms": 2.0, "soft_forward_backward_ms": 3.0,
                    "batch16_over_batch1": 0.6}
LEARNING_TAU = 0.05


def min_median_ms(fn, repeats: int, warmup: int = 1):
    """(min, median) wall time and min CPU time (this process, all threads) of ``fn`` in ms over ``repeats`` calls.

    On a machine shared with other processes the wall time includes their time slices; the CPU
    time does not (it is the work done), so the two together say what the cores gave.
    """
    for _ in range(warmup):
        fn()
    times, cpu = [], []
    for _ in range(repeats):
        _sync()
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        _sync()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1000 * min(times), 1000 * statistics.median(times), 1000 * min(cpu)


def _learning_case(batch, tau, dtype, device):
    """A renderer (3 cameras 320x240), a batch of poses and its target silhouettes (other poses)."""
    hand, cams, _, x, _ = _setup(3, (240, 320), batch, dtype, device)
    renderer = tc.SilhouetteRenderer(hand, cams, tau=tau)
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        target = (tc.SilhouetteRenderer(hand, cams)(x + 0.05 * torch.randn(x.shape, generator=gen, dtype=dtype)
                                                    .to(device)) > 0).to(dtype)
    return renderer, x, target


def _learning_fns(renderer, x, target):
    """forward, forward + backward (a fixed cotangent) and a training step (L2 loss, Adam on the poses)."""
    grad = torch.randn(target.shape, generator=torch.Generator().manual_seed(2), dtype=x.dtype).to(x.device)
    poses = torch.nn.Parameter(x.clone())
    optimizer = torch.optim.Adam([poses], lr=1e-3)

    def forward():
        with torch.no_grad():
            renderer(x)

    def forward_backward():
        xg = x.clone().requires_grad_()
        renderer(xg).backward(grad)

    def step():
        optimizer.zero_grad()
        loss = ((renderer(poses) - target) ** 2).mean()
        loss.backward()
        optimizer.step()

    return {"forward": forward, "forward_backward": forward_backward, "step": step}


def learning(args, dtype, device):
    """Per-pose ms of the renderer under autograd, fast path and torch reference, hard and soft (see the docstring)."""
    threads = args.learning_threads or os.cpu_count() or 1
    saved = torch.get_num_threads()
    torch.set_num_threads(threads)
    repeats, ref_repeats = max(5, args.repeats // 2), 3
    rows = []
    try:
        for mode, tau in (("hard", 0.0), ("soft", LEARNING_TAU)):
            for batch in (1, 16, 32):
                renderer, x, target = _learning_case(batch, tau, dtype, device)
                for path in ("fast", "torch"):
                    fns = _learning_fns(renderer, x, target)
                    kinds = ["step"] if batch == 32 else ["forward", "forward_backward"]
                    row = dict(mode=mode, batch=batch, path=path, threads=threads)
                    for kind in kinds:
                        if path == "torch":
                            with backend.torch_only():
                                best, median, cpu = min_median_ms(fns[kind], ref_repeats)
                        else:
                            best, median, cpu = min_median_ms(fns[kind], repeats)
                        row[f"{kind}_min_ms"], row[f"{kind}_median_ms"] = best / batch, median / batch
                        row[f"{kind}_cpu_ms"] = cpu / batch
                    if path == "fast" and batch == 16:  # the same on one thread: what the threads bring
                        torch.set_num_threads(1)
                        best, median, cpu = min_median_ms(fns["forward_backward"], repeats)
                        torch.set_num_threads(threads)
                        row["forward_backward_1thread_min_ms"] = best / batch
                        row["forward_backward_1thread_median_ms"] = median / batch
                        row["forward_backward_1thread_cpu_ms"] = cpu / batch
                    rows.append(row)
                    cells = "  ".join(f"{k:>16s} {row[k + '_min_ms']:8.3f} / {row[k + '_median_ms']:8.3f} "
                                      f"(cpu {row[k + '_cpu_ms']:7.3f})" for k in kinds)
                    print(f"  {mode:4s} B={batch:2d} {path:5s} {cells}", flush=True)
        # The L2 loss's own forward + backward at batch 32 (torch ops on B * C * H * W pixels, either path).
        image = torch.rand(32, 3, 240, 320, dtype=dtype, device=device, requires_grad=True)
        target = (torch.rand(32, 3, 240, 320, dtype=dtype, device=device) > 0.5).to(dtype)
        loss_min, loss_median, _ = min_median_ms(lambda: ((image - target) ** 2).mean().backward(), repeats)
    finally:
        torch.set_num_threads(saved)
    summary = _learning_summary(rows)
    summary.update(loss_step_min_ms=loss_min / 32, loss_step_median_ms=loss_median / 32, threads=threads)
    return {"rows": rows, "summary": summary}


def _learning_summary(rows):
    """The figures the targets name (min over repeats, ms per pose), and the fast path's speed-ups."""
    at = {(r["mode"], r["batch"], r["path"]): r for r in rows}
    out = {}
    for mode in ("hard", "soft"):
        fast16, ref16, fast1 = at[mode, 16, "fast"], at[mode, 16, "torch"], at[mode, 1, "fast"]
        out[f"{mode}_forward_ms"] = fast16["forward_min_ms"]
        out[f"{mode}_forward_backward_ms"] = fast16["forward_backward_min_ms"]
        out[f"{mode}_batch16_over_batch1"] = fast16["forward_backward_min_ms"] / fast1["forward_backward_min_ms"]
        out[f"{mode}_threads_speedup"] = fast16["forward_backward_1thread_min_ms"] / fast16["forward_backward_min_ms"]
        # CPU time per pose, batch 16 on one thread over batch 1: the work batching saves, whatever the load
        out[f"{mode}_cpu_batch16_over_batch1"] = fast16["forward_backward_1thread_cpu_ms"] / fast1[
            "forward_backward_cpu_ms"]
        out[f"{mode}_forward_backward_speedup_vs_torch"] = ref16["forward_backward_min_ms"] / fast16[
            "forward_backward_min_ms"]
        out[f"{mode}_step_ms"] = at[mode, 32, "fast"]["step_min_ms"]
        out[f"{mode}_step_speedup_vs_torch"] = at[mode, 32, "torch"]["step_min_ms"] / out[f"{mode}_step_ms"]
    return out


def print_learning(summary):
    t = LEARNING_TARGETS
    print(f"  per pose at batch 16 ({summary['threads']} threads), fast path, min over repeats:")
    print(f"    soft forward          {summary['soft_forward_ms']:8.3f} ms   (target <= {t['soft_forward_ms']} ms; "
          f"hard {summary['hard_forward_ms']:.3f} ms)")
    for mode in ("hard", "soft"):
        print(f"    {mode} forward+backward {summary[f'{mode}_forward_backward_ms']:8.3f} ms   (target <= "
              f"{t[f'{mode}_forward_backward_ms']} ms; {summary[f'{mode}_forward_backward_speedup_vs_torch']:.1f}x "
              f"the torch path)")
        print(f"    {mode} batch 16 / batch 1 {summary[f'{mode}_batch16_over_batch1']:8.2f}      (target <= "
              f"{t['batch16_over_batch1']}; threads vs 1 thread {summary[f'{mode}_threads_speedup']:.2f}x; CPU time "
              f"per pose, 1 thread: {summary[f'{mode}_cpu_batch16_over_batch1']:.2f})")
        print(f"    {mode} training step    {summary[f'{mode}_step_ms']:8.3f} ms   (batch 32; "
              f"{summary[f'{mode}_step_speedup_vs_torch']:.1f}x the torch path)")
    print(f"    L2 loss forward+backward alone {summary['loss_step_min_ms']:.3f} ms per pose (batch 32, torch ops)")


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
    parser.add_argument("--kernel-threads", type=int, default=None,
                        help="the C kernel's threads while tracking (default: as torchconic fit, the idle cores up to 2)")
    parser.add_argument("--out", default="benchmark_results")
    parser.add_argument("--batch", type=int, action="append", default=[],
                        help="extra batch size for the sweep (repeatable), e.g. --device cuda --batch 1024")
    parser.add_argument("--learning", action="store_true", help="the learning section only")
    parser.add_argument("--tracking", action="store_true",
                        help="the tracking rate only: the default tracker (also on one kernel thread, and with the "
                             "torch reduction and LM step) and the paper's in the same run, best of 3")
    parser.add_argument("--search", action="store_true",
                        help="the first-frame search only: its LM batches compact (FitOptions.compact, the tracker's "
                             "default) against every row, alternating per hand, 4 cameras 320x240")
    parser.add_argument("--learning-threads", type=int, default=0,
                        help="torch CPU threads for the learning section (default: all cores)")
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
    if args.learning:
        return _learning_only(args, dtype, device)
    if args.tracking:
        return _tracking_only(dtype, device, args.kernel_threads)
    if args.search:
        return _search_only(dtype, device, repeats=3 if args.quick else 5)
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
        fps, error = tracking_fps(dtype, device, kernel_threads=args.kernel_threads)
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
        report["learning"] = _learning_section(args, dtype, device)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "benchmark.json"), "w") as f:
        json.dump(report, f, indent=1)
    print(f"wrote {args.out}/benchmark.json")
    return 0


def _learning_section(args, dtype, device):
    print("Learning: the renderer under autograd, 3 cameras 320x240, ms per pose (min / median; forward, "
          "forward+backward at batch 1 and 16, training step at batch 32):")
    result = learning(args, dtype, device)
    print_learning(result["summary"])
    return result


def _tracking_only(dtype, device, kernel_threads=None, repeats: int = 3) -> int:
    """``--tracking``: the default tracker against the paper's (``TrackOptions.paper``), and the default
    tracker with its C kernel on one thread (as before the kernel split its tiles), alternating, best of
    ``repeats``."""
    from torchconic.app.tracking import KERNEL_THREADS, idle_threads

    threads = idle_threads(KERNEL_THREADS) if kernel_threads is None else kernel_threads
    runs = {"default": dict(kernel_threads=threads), "default, 1 kernel thread": dict(kernel_threads=1),
            "default, kernel calls as before": dict(kernel_threads=threads, path="parts"),
            "default, torch reduction + step": dict(kernel_threads=threads, path="torch tail"),
            "default, IoU by the render": dict(kernel_threads=threads, path="iou render"),
            "default with the release": dict(kernel_threads=threads, options=dict(release=0.03)),
            "previous default (no re-seeds)": dict(kernel_threads=threads, options=dict(reseed=None)),
            "paper": dict(paper=True, kernel_threads=threads)}
    best = {}
    for _ in range(repeats):
        for name, settings in runs.items():
            options = {k: v for k, v in settings.items() if k != "path"}
            with _kernel_path(settings.get("path")):
                fps, error = tracking_fps(dtype, device, **options)
            if fps > best.get(name, (0.0, 0.0))[0]:
                best[name] = (fps, error)
    for name, (fps, error) in best.items():
        print(f"  tracking_fps, {name + ' tracker':40s} {fps:8.2f}   (target >= {TARGETS['tracking_fps']} frames/s; "
              f"50-frame binary fist, 3 cameras 320x240, mean joint error {error:.2f} mm)")
    fastest = best["default"][0]
    print(f"  (kernel threads: {threads}; the default tracker on them against one: "
          f"{fastest / best['default, 1 kernel thread'][0]:.2f}x; against the normal equations as four kernel "
          f"calls and the trial in torch ops around the kernel's step: "
          f"{fastest / best['default, kernel calls as before'][0]:.2f}x; against their reduction and "
          f"the LM step in torch ops: {fastest / best['default, torch reduction + step'][0]:.2f}x; against the "
          f"IoU counted from the render's image in torch ops: {fastest / best['default, IoU by the render'][0]:.2f}x; "
          f"against "
          f"itself with the release: {fastest / best['default with the release'][0]:.2f}x, and the "
          f"previous default (without the finger check's re-seeds): "
          f"{fastest / best['previous default (no re-seeds)'][0]:.2f}x)")
    return 0


def _search_only(dtype, device, repeats: int, hands: int = 6, num_cameras: int = 4) -> int:
    """``--search``: :meth:`~torchconic.app.tracking.Tracker.search` of ``hands`` turned hands
    (``scripts/placement.py``'s, seed 4242), its LM batches compact (``tracking.COMPACT_LM``, the
    default) and on every row, alternating per hand; per way the median over ``repeats`` of the
    seconds for all hands. Fails (exit 1) if the two ways find other poses."""
    from placement import turned_hands

    from torchconic.app import tracking

    hand = tc.HandModel.default()
    cams = demo_cameras(num_cameras, (240, 320))
    with torch.no_grad():
        targets = (tc.SilhouetteRenderer(hand, cams)(turned_hands(hand, hands, 4242)) > 0).float().to(device)
    tracking.use_fit_threads(1)
    options = tracking.TrackOptions(dtype=str(dtype).removeprefix("torch."))
    tracker = tracking.Tracker(hand, cams, options, device=device)
    seconds, states = {True: [], False: []}, {}
    default = tracking.COMPACT_LM
    try:
        for _ in range(repeats):
            for compact in (True, False):
                tracking.COMPACT_LM = compact
                start = time.perf_counter()
                states[compact] = torch.cat([tracker.search(tracker.target(t)).state for t in targets])
                _sync()
                seconds[compact].append(time.perf_counter() - start)
    finally:
        tracking.COMPACT_LM = default
    on, off = statistics.median(seconds[True]), statistics.median(seconds[False])
    print(f"  first-frame search, {hands} turned hands, {num_cameras} cameras 320x240, median of {repeats}:")
    print(f"    LM batches compact (default)   {on / hands:8.3f} s per first frame")
    print(f"    LM batches on every row        {off / hands:8.3f} s per first frame   (compact: {off / on:.2f}x)")
    same = torch.equal(states[True], states[False])
    print(f"    the same poses both ways: {'yes' if same else 'NO'}")
    return 0 if same else 1


@contextlib.contextmanager
def _kernel_path(path: Optional[str]):
    """The tracker's normal equations and LM step on a slower path, the naive ones timed in the same run:
    ``"parts"``: the normal equations as the four kernel calls from Python (``cpu_kernel.hand_equations_in_parts``)
    instead of the one, and each LM trial state as the loop's torch ops around the kernel's step
    (``solvers._trial`` instead of ``cpu_kernel.lm_trial``): the path before both;
    ``"torch tail"``: that with the reduction as its torch reference
    (``jacobian.moments_from_sums`` + ``reduced_normal_equations``) and the solver's own LM step ops instead of
    the kernel's ``moment_equations`` and ``lm_step``; ``"iou render"``: the IoU's counts from the render's
    image in torch ops (``renderer._overlap_reference``) instead of ``cpu_kernel.silhouette_overlap``, the path
    before it; None: as it is."""
    if path is None:
        yield
        return
    from torchconic import cpu_kernel, jacobian, solvers
    from torchconic.renderer import _overlap_reference

    saved = (cpu_kernel.hand_equations, cpu_kernel.lm_trial, cpu_kernel.moment_equations, cpu_kernel.lm_step,
             cpu_kernel.silhouette_overlap)

    def reduction(sums, tangents, directions):
        moments, g = jacobian.moments_from_sums(sums.to(tangents.dtype))
        return jacobian.reduced_normal_equations(tangents.flatten(0, 2), directions, moments, g)

    def step(JtJ, Jtr, free, lam, diag_floor):
        return solvers._METHODS["lm"].torch_step(JtJ, Jtr, free, lam, solvers.FitOptions(diag_floor=diag_floor))

    def trial(JtJ, Jtr, x, lower, upper, mask, running, lam, diag_floor, bounded):
        return solvers._trial(solvers._METHODS["lm"], JtJ, Jtr, x, lower, upper, mask, running, lam,
                              solvers.FitOptions(diag_floor=diag_floor), bounded)

    def overlap(center, precision, valid, image_size, settings, target, above, band, threads=None):
        image = cpu_kernel.field_raster(center, precision, valid, image_size, settings).image
        return _overlap_reference(image > 0, target, above, band)

    if path == "iou render":
        cpu_kernel.silhouette_overlap = overlap
    else:
        cpu_kernel.hand_equations, cpu_kernel.lm_trial = cpu_kernel.hand_equations_in_parts, trial
        if path == "torch tail":
            cpu_kernel.moment_equations, cpu_kernel.lm_step = reduction, step
    try:
        yield
    finally:
        (cpu_kernel.hand_equations, cpu_kernel.lm_trial, cpu_kernel.moment_equations, cpu_kernel.lm_step,
         cpu_kernel.silhouette_overlap) = saved


def _learning_only(args, dtype, device):
    report = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                         f"torch {torch.__version__}, {args.device}, {args.dtype}",
              "learning": _learning_section(args, dtype, device)}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "learning.json"), "w") as f:
        json.dump(report, f, indent=1)
    print(f"wrote {args.out}/learning.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
