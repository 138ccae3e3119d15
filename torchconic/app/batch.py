"""Many recordings at once (``torchconic fit-many``): each data folder under a root tracked as ``fit`` would.

:func:`fit_many` finds every data folder under ``root`` (a folder holding ``cameras.json``; the
walk does not go into a data folder, nor into ``out_root``) and runs
:func:`~torchconic.app.tracking.track_folder` on each, into ``out_root/<relative path>/``, with
the same options, so each output folder is what ``torchconic fit`` writes (bit-identical
``poses.jsonl``). Independent recordings parallelise perfectly, so there is no scheduler here:

* **Local** (the default): a :class:`concurrent.futures.ProcessPoolExecutor` of ``workers``
  processes started with ``spawn`` (a forked child of a process that has run torch can hang in
  torch's thread pools; spawn starts clean). Each worker runs one torch thread.
* **Ray** (``ray_address`` given; ``"local"`` starts a Ray on this machine with ``workers`` CPUs):
  one Ray task per recording, ``num_cpus=1`` (one torch thread), ``max_retries`` for a lost worker
  or node. An existing ``ray.init`` of the caller is used as it is (and not shut down). Ray is
  imported only here, so it is an optional extra (``pip install -e '.[ray]'``).

**Resuming.** Every recording runs with ``resume=True``: a finished one is a no-op, a partial one
continues from its last complete line (``poses.jsonl`` is synced frame by frame), so a killed
worker or driver loses at most the frames in flight, and the same command again continues every
recording. ``overwrite=True`` first deletes each recording's ``run.json``, ``poses.jsonl`` and
``summary.json`` (what ``fit --overwrite`` replaces) in the driver, and the tasks still resume:
a task that Ray retries, or the local pool reruns after a worker died, continues instead of
starting again. After an interrupted ``--overwrite`` run, rerun without ``--overwrite``.

**Failures.** A recording whose data is bad (a :class:`~torchconic.errors.TorchconicError` or an
``OSError``: malformed ``cameras.json``, an unreadable image, an output folder holding another
run) is logged as one error line, ``error: <recording>: <message>``, and the others go on; its
row in the summary says why. Any other exception is a bug and propagates with its traceback.
When a local worker process dies (killed, out of memory), the pool is rebuilt and the recordings
in flight continue, up to ``max_retries`` times (Ray's own retries do the same on Ray).

**Progress** is polled from the output files: the driver counts the complete lines of every
``poses.jsonl`` (reading only what was appended since the last poll), so it works the same for the
pool and for Ray (with ``out_root`` on a shared file system), costs the workers nothing, and
stays right across retries and resumes.

**Summary.** ``out_root/summary.json``: one row per recording (recording, frames, tracked,
new_frames, seconds, frames_per_second, error) and the totals; :func:`format_table` prints it.
"""
from __future__ import annotations

import json
import logging
import multiprocessing
import os
import signal
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable, Dict, Iterator, List, Optional, Tuple

import torch

from .. import cpu_kernel
from ..errors import TorchconicError
from ..hand import HandModel
from .allocator import keep_freed_memory
from .dataset import Dataset
from .tracking import TrackOptions, track_folder

__all__ = ["BatchError", "Recording", "find_recordings", "fit_many", "format_table", "track_recording"]

log = logging.getLogger(__name__)

POLL_SECONDS = 0.5  # how often the driver counts the frames written (the progress bar's resolution)
RAY_INSTALL = "pip install -e '.[ray]' (or pip install 'ray>=2.9')"
RUN_FILES = ("run.json", "poses.jsonl", "summary.json")  # what fit --overwrite replaces in an output folder


class BatchError(TorchconicError):
    """A batch that cannot start (no data folder under the root, no Ray); one line saying why."""


@dataclass(frozen=True)
class Recording:
    """One data folder of a batch: ``name`` (its path relative to the root), ``data`` and ``out`` (absolute)."""

    name: str
    data: str
    out: str


def find_recordings(root: str, out_root: str) -> List[Recording]:
    """Every data folder under ``root`` (one holding ``cameras.json``), sorted by relative path.

    The walk stops at a data folder (its subfolders are camera folders) and skips ``out_root``
    when it lies under ``root``.

    Raises:
        BatchError: ``root`` is not a folder, is itself a data folder (``fit``'s job: its output
            would collide with the batch's ``summary.json``), or holds no data folder.
    """
    if not os.path.isdir(root):
        raise BatchError(f"{root}: no such folder")
    root, out_root = os.path.abspath(root), os.path.abspath(out_root)
    if os.path.isfile(os.path.join(root, "cameras.json")):
        raise BatchError(f"{root}: is a data folder itself (holds cameras.json); track it with torchconic fit, "
                         "or give the folder above it")
    found = []
    for folder, dirs, files in os.walk(root):
        if "cameras.json" in files:
            found.append(os.path.relpath(folder, root))
            dirs[:] = []
            continue
        dirs[:] = [d for d in dirs if os.path.realpath(os.path.join(folder, d)) != os.path.realpath(out_root)]
    if not found:
        raise BatchError(f"{root}: no data folder (a folder holding cameras.json) under it")
    found.sort()
    return [Recording(name, os.path.join(root, name), os.path.join(out_root, name)) for name in found]


# ------------------------------------------------------------------------ the worker side

_worker_ready = False


def _setup_worker() -> None:
    """Once per worker process: one torch thread and one C kernel thread, the command's allocator setting,
    warnings to stderr."""
    global _worker_ready
    torch.set_num_threads(1)  # every task has one core; more threads would fight over it
    cpu_kernel.set_threads(1)
    if _worker_ready:
        return
    _worker_ready = True
    keep_freed_memory()  # as the torchconic command does: about 20% faster torch-path iterations
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("torchconic: %(message)s"))
    package = logging.getLogger("torchconic")
    package.addHandler(handler)
    package.setLevel(logging.WARNING)  # empty-silhouette warnings; not fit's per-recording info lines
    package.propagate = False


def track_recording(data: str, out: str, hand_file: Optional[str], options: TrackOptions,
                    device: str) -> Dict[str, Any]:
    """One recording in a worker: :func:`track_folder` with ``resume=True``; its summary, or ``{"error": line}``.

    Bad input is returned as a one-line message (so that it travels to the driver as data, whatever
    the engine); any other exception is a bug and propagates.
    """
    _setup_worker()
    try:
        hand = HandModel.default() if hand_file is None else HandModel.from_file(hand_file)
        return track_folder(data, out, hand, options, hand_file=hand_file, device=device, resume=True)
    except (TorchconicError, OSError) as err:
        return {"error": " ".join(str(err).split())}


def _init_pool_worker(parent: int, stop) -> None:
    """A pool worker: Ctrl-C is the driver's to handle, and the worker exits when the driver dies or says stop.

    Without the watch, a worker of a killed driver would go on writing its recording while a rerun
    writes it too; it exits within ``POLL_SECONDS`` instead (losing at most its frame in flight)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _setup_worker()

    def watch():
        while not stop.wait(POLL_SECONDS):
            if os.getppid() != parent:
                break
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


# ------------------------------------------------------------------------ the engines

Job = Tuple[Recording, tuple]  # a recording and track_recording's arguments for it
Results = Iterator[Tuple[Recording, Dict[str, Any]]]


def _pool_results(jobs: List[Job], workers: int, max_retries: int, tick: Callable[[], None]) -> Results:
    """Run the jobs on a local spawn process pool, yielding each (recording, result) as it ends."""
    context = multiprocessing.get_context("spawn")
    pending = jobs
    for attempt in range(max_retries + 1):
        if attempt:
            log.warning("a worker process died; restarting %d recordings where they stopped", len(pending))
        stop = context.Event()
        pool = ProcessPoolExecutor(min(workers, len(pending)), mp_context=context, initializer=_init_pool_worker,
                                   initargs=(os.getpid(), stop))
        try:
            futures = {pool.submit(track_recording, *args): (recording, args) for recording, args in pending}
            pending, running = [], set(futures)
            while running:
                done, running = wait(running, timeout=POLL_SECONDS, return_when=FIRST_COMPLETED)
                for future in done:
                    try:
                        result = future.result()
                    except BrokenProcessPool:  # a worker died: this recording goes again, resumed
                        pending.append(futures[future])
                        continue
                    yield futures[future][0], result
                tick()
        except BaseException:  # Ctrl-C, a bug, or the caller stopped: no worker may run on
            stop.set()
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
        if not pending:
            return
        pending.sort(key=lambda job: job[0].name)  # the order of the first submission
    for recording, _ in pending:
        yield recording, {"error": f"the worker process died {max_retries + 1} times (killed, or out of memory?); "
                                   "rerun to continue"}


def _import_ray():
    """The ``ray`` module, imported here only: Ray is an optional extra."""
    try:
        import ray
    except ImportError:
        raise BatchError(f"--ray needs Ray, which is not installed: {RAY_INSTALL}") from None
    return ray


def _ray_results(jobs: List[Job], workers: Optional[int], address: str, max_retries: int,
                 tick: Callable[[], None]) -> Results:
    """Run the jobs as Ray tasks (at most ``workers`` at a time), yielding each (recording, result) as it ends."""
    ray = _import_ray()
    started = not ray.is_initialized()
    if started:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # nothing leaves the machine unless asked
        local = {"num_cpus": workers} if address == "local" else {}
        ray.init(address=address, include_dashboard=False, logging_level=logging.WARNING, **local)
    task = ray.remote(num_cpus=1, max_retries=max_retries)(track_recording)
    waiting, running = list(jobs), {}
    limit = workers or len(jobs)
    try:
        while waiting or running:
            while waiting and len(running) < limit:
                recording, args = waiting.pop(0)
                running[task.remote(*args)] = recording
            ready, _ = ray.wait(list(running), num_returns=1, timeout=POLL_SECONDS)
            for ref in ready:
                recording = running.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayTaskError:  # an exception in track_recording: a bug, with its traceback
                    raise
                except ray.exceptions.RayError as err:  # lost beyond the retries: this recording fails
                    result = {"error": f"Ray task failed: {' '.join(str(err).split())[:300]}"}
                yield recording, result
            tick()
    finally:
        for ref in running:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


# ------------------------------------------------------------------------ the driver

class _FrameCounter:
    """Complete lines of a ``poses.jsonl``, read incrementally: only the bytes appended since the last call.

    A file replaced (``track_folder`` rewrites it atomically when it starts) or shortened is counted
    again from its start."""

    def __init__(self, path: str):
        self.path = path
        self.inode, self.offset, self.lines = None, 0, 0

    def __call__(self) -> int:
        try:
            with open(self.path, "rb") as f:
                status = os.fstat(f.fileno())
                if status.st_ino != self.inode or status.st_size < self.offset:
                    self.inode, self.offset, self.lines = status.st_ino, 0, 0
                f.seek(self.offset)
                data = f.read(status.st_size - self.offset)
        except FileNotFoundError:
            return 0
        self.offset += len(data)
        self.lines += data.count(b"\n")
        return self.lines


def _failure(recording: Recording, frames: Optional[int], error: str) -> Dict[str, Any]:
    """A failed recording's summary row, logged as one error line."""
    log.error("error: %s: %s", recording.name, error)
    return {"recording": recording.name, "frames": frames, "tracked": None, "new_frames": 0, "seconds": 0.0,
            "frames_per_second": None, "error": error}


def fit_many(root: str, out_root: str, options: TrackOptions = TrackOptions(), hand_file: Optional[str] = None,
             device: str = "cpu", overwrite: bool = False, workers: Optional[int] = None,
             ray_address: Optional[str] = None, max_retries: int = 3,
             progress: Optional[Callable[[int, int], None]] = None) -> Dict[str, Any]:
    """Track every data folder under ``root`` into ``out_root/<relative path>/`` (see the module docstring).

    Args:
        root, out_root: the folder to search for data folders, and the one to write the runs into.
        options, hand_file, device: as for :func:`~torchconic.app.tracking.track_folder` (each task
            loads the hand file itself, so it must be readable where the task runs).
        overwrite: start every recording again (else: continue each where it stopped).
        workers: local pool processes (default: the CPUs this process may use); with Ray, at most this
            many tasks at once (default: as many as the cluster runs) and a local Ray's CPUs.
        ray_address: None: the local pool; else a Ray address (``"local"``: start one here, ``"auto"``,
            ``"ray://host:10001"``, ...).
        max_retries: reruns of a recording whose worker process died (pool rebuilds; Ray task retries).
        progress: ``progress(done, total)`` over all frames of all recordings, about every ``POLL_SECONDS``.

    Returns:
        ``{"recordings": [row, ...], "total": {...}}``, also written to ``out_root/summary.json``; a
        row's ``error`` is None for a recording that succeeded.

    Raises:
        BatchError: no data folder under ``root``, or Ray asked for and not installed.
    """
    if ray_address is not None:
        _import_ray()  # before anything is read or deleted
    recordings = find_recordings(root, out_root)
    start = time.perf_counter()
    if workers is None and ray_address is None:
        workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    hand_file = None if hand_file is None else os.path.abspath(hand_file)
    rows: Dict[str, Dict[str, Any]] = {}
    sizes, counters, jobs = {}, {}, []
    for recording in recordings:
        try:  # the frame counts make the bar's total; a malformed folder fails here, before any work
            sizes[recording.name] = len(Dataset.open(recording.data))
        except (TorchconicError, OSError) as err:
            rows[recording.name] = _failure(recording, None, " ".join(str(err).split()))
            continue
        if overwrite:
            for name in RUN_FILES:
                if os.path.isfile(os.path.join(recording.out, name)):
                    os.remove(os.path.join(recording.out, name))
        counters[recording.name] = _FrameCounter(os.path.join(recording.out, "poses.jsonl"))
        jobs.append((recording, (recording.data, recording.out, hand_file, options, device)))
    total, shown, finished = sum(sizes.values()), -1, 0  # finished: the frames of the recordings that ended

    def tick():
        nonlocal shown
        done = finished + sum(min(count(), sizes[name]) for name, count in counters.items())
        if done > shown:  # new frames only (a rewrite at a recording's start may briefly show fewer lines)
            shown = done
            if progress:
                progress(done, total)

    tick()
    results = (_ray_results(jobs, workers, ray_address, max_retries, tick) if ray_address is not None else
               _pool_results(jobs, workers, max_retries, tick)) if jobs else iter(())
    for recording, result in results:
        if "error" in result:
            rows[recording.name] = _failure(recording, sizes[recording.name], result["error"])
        else:
            rows[recording.name] = {"recording": recording.name, **{key: result[key] for key in (
                "frames", "tracked", "new_frames", "seconds", "frames_per_second")}, "error": None}
        counters.pop(recording.name)
        finished += sizes[recording.name]  # done, or as far as it will get in this run
    tick()
    table = [rows[recording.name] for recording in recordings]
    seconds = time.perf_counter() - start
    new = sum(row["new_frames"] for row in table)
    summary = {"recordings": table, "total": {
        "recordings": len(table), "failed": sum(row["error"] is not None for row in table),
        "frames": sum(row["frames"] or 0 for row in table), "tracked": sum(row["tracked"] or 0 for row in table),
        "new_frames": new, "seconds": seconds, "frames_per_second": new / seconds if new else None,
        "engine": "local pool" if ray_address is None else f"ray ({ray_address})", "workers": workers}}
    os.makedirs(out_root, exist_ok=True)
    with open(os.path.join(out_root, "summary.json"), "w", encoding="utf-8") as f:
        json.dump(summary, f, indent=1)
        f.write("\n")
    return summary


def format_table(summary: Dict[str, Any]) -> str:
    """The summary of :func:`fit_many` as a text table: recording, frames, tracked, frames/s, failure."""
    def rate(value):
        return "-" if value is None else f"{value:.2f}"

    def count(value):
        return "-" if value is None else str(value)

    total = summary["total"]
    rows = [(row["recording"], count(row["frames"]), count(row["tracked"]), rate(row["frames_per_second"]),
             row["error"] or "") for row in summary["recordings"]]
    rows.append(("total", str(total["frames"]), str(total["tracked"]), rate(total["frames_per_second"]),
                 f"{total['failed']} of {total['recordings']} failed" if total["failed"] else ""))
    head = ("recording", "frames", "tracked", "frames/s", "failure")
    widths = [max(len(r[i]) for r in rows + [head]) for i in range(4)]
    lines = [f"{r[0]:<{widths[0]}}  {r[1]:>{widths[1]}}  {r[2]:>{widths[2]}}  {r[3]:>{widths[3]}}  {r[4]}".rstrip()
             for r in [head] + rows]
    return "\n".join(lines) + "\n"
