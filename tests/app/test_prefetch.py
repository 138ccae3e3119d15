"""Reading silhouettes ahead in a background thread (Dataset.prefetched, SilhouettePrefetch) and its use by
track_folder: the same arrays and poses as reading in the caller's thread, errors at their own frame."""
import json
import os
import shutil
import threading
import time

import numpy as np
import pytest

from torchconic.app import tracking
from torchconic.app.dataset import DataError, Dataset, SilhouettePrefetch
from torchconic.app.poses import POSE_KEYS, read_records
from torchconic.app.synth import synthesize
from torchconic.app.tracking import TrackOptions, track_folder
from torchconic.errors import TorchconicError

from test_tracking import hand, one_thread  # noqa: F401 (fixtures: the default hand, one torch thread)
from test_video import _folder as video_folder

FRAMES = 8


@pytest.fixture(scope="module")
def data(tmp_path_factory, hand):
    root = str(tmp_path_factory.mktemp("prefetch") / "data")
    synthesize(root, hand, "spread", 3, FRAMES, (90, 120), binary=True, seed=3)
    return root


@pytest.fixture
def data_copy(data, tmp_path):
    shutil.copytree(data, tmp_path / "data")
    return str(tmp_path / "data")


def _reference(dataset, indices):
    return [dataset.silhouettes(k) for k in indices]


def _counting(dataset):
    """Make ``dataset.silhouettes`` count its calls (from whichever thread) in the returned list."""
    calls = []
    original = dataset.silhouettes

    def silhouettes(f):
        calls.append(f)
        return original(f)

    dataset.silhouettes = silhouettes
    return calls


@pytest.mark.parametrize("depth", [0, 1, 3])
def test_prefetched_silhouettes_are_the_same_arrays(data, depth):
    dataset = Dataset.open(data)
    indices = [1, 2, 3, 5, 7]
    expected = _reference(dataset, indices)
    with dataset.prefetched(indices, depth) as frames:
        got = list(frames)
    assert [g[0] for g in got] == indices
    for (_, sil, empty), (ref, ref_empty) in zip(got, expected):
        assert sil.dtype == ref.dtype and np.array_equal(sil, ref) and empty == ref_empty


def test_prefetch_reads_ahead_in_another_thread_but_no_further_than_its_depth(data):
    dataset = Dataset.open(data)
    dataset.choose_methods()
    threads = []
    original = dataset.silhouettes

    def silhouettes(f):
        threads.append(threading.current_thread())
        return original(f)

    dataset.silhouettes = silhouettes
    frames = dataset.prefetched(range(FRAMES), depth=2)
    assert not threads  # nothing read before the first frame is asked for
    next(frames)
    deadline = time.monotonic() + 120  # a bound for a hang only
    while len(threads) < 4 and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.2)
    # the frame taken, 2 waiting in the queue and one read that waits for room: never all 8
    assert len(threads) == 4
    assert all(t is not threading.current_thread() for t in threads)
    frames.close()
    assert frames._thread is None
    assert not any(t.name == "torchconic-prefetch" for t in threading.enumerate())
    with pytest.raises(StopIteration):  # closed: nothing more
        next(frames)


def test_a_bad_file_is_raised_at_its_frame_after_the_frames_before_it(data_copy):
    bad = os.path.join(data_copy, "cam1", "000004.png")
    with open(bad, "wb") as f:
        f.write(b"not a png")
    dataset = Dataset.open(data_copy)
    calls = _counting(dataset)
    taken = []
    with pytest.raises(DataError, match=f"^{bad}: cannot decode image"):
        for index, _, _ in dataset.prefetched(range(FRAMES), depth=3):
            taken.append(index)
    assert taken == [0, 1, 2, 3]
    assert calls == [0, 1, 2, 3, 4]  # nothing read after the bad frame
    assert not any(t.name == "torchconic-prefetch" for t in threading.enumerate())


def test_a_negative_depth_is_refused(data):
    with pytest.raises(TorchconicError, match="prefetch depth must be >= 0, got -1"):
        SilhouettePrefetch(Dataset.open(data), range(3), -1)


def test_video_cameras_are_prefetched_sequentially(tmp_path):
    root = video_folder(tmp_path / "video", counts=(12, 12))
    reference = Dataset.open(root)
    expected = _reference(reference, range(12))
    dataset = Dataset.open(root)
    got = list(dataset.prefetched(range(2, 12, 2), depth=2))
    assert [g[0] for g in got] == list(range(2, 12, 2))
    for (k, sil, empty) in got:
        assert np.array_equal(sil, expected[k][0]) and empty == expected[k][1]
    assert [reader.seeks for reader in dataset.videos] == [0, 0]  # small forward gaps are grabbed, never sought


def _fit(data, out, hand, **kwargs):
    return track_folder(data, out, hand, TrackOptions(), overwrite=True, **kwargs)


def _record_reading_threads(monkeypatch):
    """The threads that read silhouettes from now on (Dataset.silhouettes patched to note its caller)."""
    calls = []
    original = Dataset.silhouettes

    def silhouettes(self, f):
        calls.append(threading.current_thread())
        return original(self, f)

    monkeypatch.setattr(Dataset, "silhouettes", silhouettes)
    return calls


def test_track_folder_poses_are_bit_identical_with_and_without_prefetch(data, tmp_path, hand, monkeypatch):
    with_prefetch = _fit(data, str(tmp_path / "a"), hand)
    monkeypatch.setattr(tracking, "PREFETCH_FRAMES", 0)
    calls = _record_reading_threads(monkeypatch)
    without = _fit(data, str(tmp_path / "b"), hand)
    assert calls and all(t is threading.main_thread() for t in calls)  # depth 0: the unprefetched path
    a = read_records(str(tmp_path / "a" / "poses.jsonl"), POSE_KEYS)[0]
    b = read_records(str(tmp_path / "b" / "poses.jsonl"), POSE_KEYS)[0]
    assert len(a) == len(b) == FRAMES
    for ra, rb in zip(a, b):
        assert ra == rb  # every key: state, joints, cost, iterations, starts, iou, suspect
    assert with_prefetch["frames"] == without["frames"] == FRAMES


def test_track_folder_reads_in_a_background_thread(data, tmp_path, hand, monkeypatch):
    calls = _record_reading_threads(monkeypatch)
    _fit(data, str(tmp_path / "a"), hand)
    assert len(calls) == FRAMES and all(t.name == "torchconic-prefetch" for t in calls)


def test_track_folder_bad_file_mid_run_keeps_the_frames_before_it(data_copy, tmp_path, hand):
    bad = os.path.join(data_copy, "cam0", "000003.png")
    with open(bad, "wb") as f:
        f.write(b"")
    out = str(tmp_path / "out")
    with pytest.raises(DataError) as err:
        _fit(data_copy, out, hand)
    message = str(err.value)
    assert message.startswith(f"{bad}: cannot decode image") and "\n" not in message
    assert f"the 3 frames before it are kept in {os.path.join(out, 'poses.jsonl')}" in message
    assert len(read_records(os.path.join(out, "poses.jsonl"), POSE_KEYS)[0]) == 3
    assert not any(t.name == "torchconic-prefetch" for t in threading.enumerate())


def test_summary_reports_the_whole_loop_rate_and_the_steady_rate(data, tmp_path, hand):
    out = str(tmp_path / "out")
    summary = _fit(data, out, hand)
    records = read_records(os.path.join(out, "poses.jsonl"), POSE_KEYS)[0]
    assert summary["frames_per_second"] == summary["new_frames"] / summary["seconds"]  # never redefined
    steady = [r for r in records if r["tracked"] and r["starts"] == 1]
    assert records[0]["starts"] > 1  # the first frame's search is not steady
    assert summary["steady_frames"] == len(steady) and 0 < len(steady) < FRAMES
    assert 0 < summary["steady_seconds"] < summary["seconds"]
    assert summary["steady_frames_per_second"] == summary["steady_frames"] / summary["steady_seconds"]
    with open(os.path.join(out, "summary.json")) as f:
        assert json.load(f) == summary


def test_an_error_while_fitting_stops_the_reading_thread(data, tmp_path, hand, monkeypatch):
    calls = []
    original = tracking.Tracker.record

    def record(self, frame, fit):
        calls.append(frame)
        if len(calls) == 2:
            raise KeyboardInterrupt  # as Ctrl-C in the middle of a run
        return original(self, frame, fit)

    monkeypatch.setattr(tracking.Tracker, "record", record)
    try:
        _fit(data, str(tmp_path / "out"), hand)
    except KeyboardInterrupt:
        # while the traceback (and so track_folder's frame) is alive: the thread is gone already,
        # not left blocked, reading ahead, until the traceback is freed
        assert not any(t.name == "torchconic-prefetch" for t in threading.enumerate())
    else:
        pytest.fail("KeyboardInterrupt not raised")
    assert len(read_records(str(tmp_path / "out" / "poses.jsonl"), POSE_KEYS)[0]) == 1
