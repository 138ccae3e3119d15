"""How ``torchconic fit-many`` scales with workers, on the local pool and on a local Ray (a script, not a test).

    python scripts/fit_many_scaling.py                          # 8 recordings, 1 and 2 workers, pool and Ray
    python scripts/fit_many_scaling.py --recordings 4 --frames 10 --workers 1 2 4 --no-ray

Synthesises ``--recordings`` binary sequences (gestures in turn, seeds 0, 1, ...) under one root,
then, for each engine and worker count, tracks them all with :func:`torchconic.app.batch.fit_many`
into a fresh output root and times it. ``frames/s`` is all frames over the wall time of the
whole batch (worker start-up included: spawned processes importing torch, Ray's worker
processes); ``per task`` is the mean of the recordings' own frames/s (their fit loops only).
A local Ray is started for each worker count with that many CPUs (``ray.init`` is not timed) and
shut down after. Before and after, a pure-Python loop in 1 and in N processes measures how many
cores N processes actually get (the ceiling of the speed-up on a shared machine). With ``--repeats R`` the configurations run R rounds, interleaved, and the table
keeps each one's fastest (the least disturbed by other work on the machine; the load averages
before and after are printed). Every run's poses are checked to be identical to the first run's.
Prints a Markdown table for the README, with the machine and the command.
"""
from __future__ import annotations

import argparse
import filecmp
import multiprocessing
import os
import sys
import tempfile
import time

import torch

from torchconic.app.batch import fit_many
from torchconic.app.cli import parse_size
from torchconic.app.gestures import gesture_names
from torchconic.app.synth import synthesize
from torchconic.hand import HandModel

from measure_tracking import _cpu  # the machine line of the other measurements (scripts/ is on sys.path)


def _spin(_) -> float:
    """Seconds of a fixed pure-Python loop: a probe of how much CPU a process gets."""
    start, x = time.perf_counter(), 0
    for i in range(5_000_000):
        x += i
    return time.perf_counter() - start


def _parallel_capacity(workers: int) -> float:
    """How many cores ``workers`` processes of this session get at once (``workers`` on an idle machine).

    On a shared machine, and with Linux's per-session CPU shares (autogroup), it can be far less:
    the ceiling of any speed-up measured at the same time."""
    context = multiprocessing.get_context("spawn")
    with context.Pool(workers) as pool:
        pool.map(_spin, range(workers))  # start-up out of the way
        alone = min(pool.apply(_spin, (0,)) for _ in range(3))
        together = max(pool.map(_spin, range(workers)))
    return workers * alone / together


def _same_poses(first: str, other: str, names) -> bool:
    return all(filecmp.cmp(os.path.join(first, n, "poses.jsonl"), os.path.join(other, n, "poses.jsonl"),
                           shallow=False) for n in names)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--recordings", type=int, default=8)
    parser.add_argument("--frames", type=int, default=20, help="frames per recording (default 20)")
    parser.add_argument("--cameras", type=int, default=3)
    parser.add_argument("--size", type=parse_size, default=(120, 160), help="WxH (default 160x120)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=1, help="rounds; the fastest of each is kept (default 1)")
    parser.add_argument("--no-ray", action="store_true", help="the local pool only")
    parser.add_argument("--out", help="folder for the data and fits (default: a new temporary folder)")
    args = parser.parse_args()
    engines = ["pool"] + ([] if args.no_ray else ["ray"])
    if "ray" in engines:
        import ray  # the optional extra: pip install -e '.[ray]'

        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    base = args.out or tempfile.mkdtemp(prefix="fit_many_scaling_")
    root = os.path.join(base, "recordings")
    hand, gestures = HandModel.default(), gesture_names()
    names = [f"rec{k:02d}_{gestures[k % len(gestures)]}" for k in range(args.recordings)]
    for k, name in enumerate(names):
        synthesize(os.path.join(root, name), hand, gestures[k % len(gestures)], args.cameras, args.frames, args.size,
                   binary=True, seed=k, overwrite=True)
    total = args.recordings * args.frames
    load, capacity = os.getloadavg(), _parallel_capacity(max(args.workers))
    best, differs, first = {}, set(), None  # (engine, workers) -> its fastest (seconds, frames/s, per task)
    for _, engine, workers in [(r, e, w) for r in range(args.repeats) for e in engines for w in args.workers]:
        out = os.path.join(base, f"fit_{engine}_{workers}")
        if engine == "ray":
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        try:
            start = time.perf_counter()
            summary = fit_many(root, out, overwrite=True, workers=workers,
                               ray_address="local" if engine == "ray" else None)
            seconds = time.perf_counter() - start
        finally:
            if engine == "ray":
                ray.shutdown()
        assert summary["total"]["failed"] == 0 and summary["total"]["new_frames"] == total, summary["total"]
        first = first or out
        if not _same_poses(first, out, names):
            differs.add((engine, workers))
        rates = [row["frames_per_second"] for row in summary["recordings"]]
        if seconds < best.get((engine, workers), (float("inf"),))[0]:
            best[engine, workers] = (seconds, total / seconds, sum(rates) / len(rates))
        print(f"{engine} {workers} workers: {total} frames in {seconds:.1f} s, {total / seconds:.2f} frames/s",
              file=sys.stderr)
    rows = [(engine, workers, *best[engine, workers], (engine, workers) not in differs)
            for engine in engines for workers in args.workers]
    baseline = {engine: next(r[3] for r in rows if r[0] == engine) for engine in engines}
    print(f"Measured with `python scripts/{os.path.basename(__file__)} --recordings {args.recordings} --frames "
          f"{args.frames} --cameras {args.cameras} --size {args.size[1]}x{args.size[0]} --repeats {args.repeats}"
          f"{' --no-ray' if args.no_ray else ''}` "
          f"on {_cpu()} (load average {load[0]:.1f} before, {os.getloadavg()[0]:.1f} after; {max(args.workers)} "
          f"processes got {capacity:.2f} and {_parallel_capacity(max(args.workers)):.2f} cores' worth of CPU before "
          "and after), torch "
          f"{torch.__version__}, {'Ray ' + ray.__version__ if 'ray' in engines else 'no Ray'}; "
          f"{args.recordings} binary recordings of {args.frames} frames from {args.cameras} cameras at "
          f"{args.size[1]}x{args.size[0]}, default fit options, one torch thread per worker"
          + (f", fastest of {args.repeats} rounds" if args.repeats > 1 else "") + ".\n")
    print("| engine | workers | wall time (s) | frames/s | speed-up | per task (frames/s) | same poses |")
    print("|---|---:|---:|---:|---:|---:|---|")
    for engine, workers, seconds, rate, per_task, same in rows:
        label = "local pool" if engine == "pool" else "local Ray"
        print(f"| {label} | {workers} | {seconds:.1f} | {rate:.2f} | {rate / baseline[engine]:.2f}x | {per_task:.2f} "
              f"| {'yes' if same else 'NO'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
