"""``torchconic fit-many``: each recording as ``fit`` gives it, bad ones reported, kills resumed; pool and Ray."""
import json
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import pytest

from torchconic.app import batch, cli
from torchconic.app.synth import synthesize
from torchconic.hand import HandModel

GOOD = ["fist", "spread", os.path.join("session2", "wave")]  # one nested a level deeper
RUN_FILES = ("poses.jsonl", "run.json")  # the files that must match fit's (summary.json has timings)
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """ROOT with three tiny recordings, one with a malformed cameras.json and one with a corrupt image,
    and each good recording's ``torchconic fit`` output (the reference)."""
    base = tmp_path_factory.mktemp("batch")
    root, reference = base / "root", base / "reference"
    hand = HandModel.default()
    for seed, name in enumerate(GOOD):
        synthesize(str(root / name), hand, os.path.basename(name), 2, 4, (60, 80), binary=True, seed=seed)
        assert cli.main(["fit", str(root / name), "--out", str(reference / name)]) == 0
    shutil.copytree(root / "fist", root / "bad_cameras")
    (root / "bad_cameras" / "cameras.json").write_text('{"cameras": [')
    shutil.copytree(root / "fist", root / "bad_image")
    (root / "bad_image" / "cam1" / "000002.png").write_bytes(b"not a png")
    return root, reference


def fit_many(capsys, *argv):
    """``torchconic fit-many ARGV`` in-process: (exit status, stdout, the error lines of stderr)."""
    status = cli.main(["fit-many", *map(str, argv)])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return status, out, [line for line in err.splitlines() if line.startswith("torchconic: error: ")]


def assert_same_as_fit(out, reference):
    for name in GOOD:
        for file in RUN_FILES:
            assert (out / name / file).read_bytes() == (reference / name / file).read_bytes(), (name, file)


def assert_bad_reported(status, errors):
    assert status == 2
    assert errors[0].startswith("torchconic: error: bad_cameras: ") and "cameras.json" in errors[0]
    assert errors[1].startswith("torchconic: error: bad_image: ") and "000002.png" in errors[1]
    assert errors[2] == ("torchconic: error: 2 of 5 recordings failed (see above); fix them and rerun the same "
                         "command to continue")
    assert len(errors) == 3


def test_pool_tracks_each_recording_as_fit_does(recordings, tmp_path, capsys):
    root, reference = recordings
    out = tmp_path / "out"
    status, table, errors = fit_many(capsys, root, "--out", out, "--workers", "2")
    assert_bad_reported(status, errors)
    assert_same_as_fit(out, reference)
    summary = json.loads((out / "summary.json").read_text())
    rows = {row["recording"]: row for row in summary["recordings"]}
    assert list(rows) == ["bad_cameras", "bad_image", "fist", "session2/wave", "spread"]
    assert all(rows[name]["frames"] == rows[name]["tracked"] == 4 and rows[name]["error"] is None for name in GOOD)
    assert rows["bad_image"]["frames"] == 4 and "the 2 frames before it are kept" in rows["bad_image"]["error"]
    assert len((out / "bad_image" / "poses.jsonl").read_text().splitlines()) == 2
    assert summary["total"]["failed"] == 2 and summary["total"]["frames"] == 12 + 4
    assert "session2/wave" in table and "2 of 5 failed" in table

    # --overwrite starts every recording again, to the same files.
    status, _, errors = fit_many(capsys, root, out, "--workers", "2", "--overwrite")
    assert_bad_reported(status, errors)
    assert_same_as_fit(out, reference)
    rows = {row["recording"]: row for row in json.loads((out / "summary.json").read_text())["recordings"]}
    assert all(rows[name]["new_frames"] == 4 for name in GOOD)


def test_killed_run_resumed_gives_the_same_files(recordings, tmp_path, capsys):
    root, reference = recordings
    out = tmp_path / "out"
    # The driver and its workers, killed together (SIGKILL: a lost machine) once some frames are written.
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([REPO, os.environ.get("PYTHONPATH", "")])}
    process = subprocess.Popen([sys.executable, "-m", "torchconic", "fit-many", str(root), "--out", str(out),
                                "--workers", "2"], env=env, start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    poses = [out / name / "poses.jsonl" for name in GOOD]
    deadline = time.time() + 600  # a bound for a hang only (a loaded machine can take over a minute)
    while process.poll() is None and time.time() < deadline:
        if any(p.exists() and p.read_bytes().count(b"\n") >= 1 for p in poses):
            break
        time.sleep(0.02)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    written = [p.read_bytes().count(b"\n") if p.exists() else 0 for p in poses]
    assert 1 <= sum(written) < 12  # killed part-way
    with open(out / "fist" / "poses.jsonl", "a") as f:
        f.write('{"frame": "0000')  # and as if killed in the middle of a line
    status, _, errors = fit_many(capsys, root, out, "--workers", "2")
    assert_bad_reported(status, errors)
    assert_same_as_fit(out, reference)
    rows = {row["recording"]: row for row in json.loads((out / "summary.json").read_text())["recordings"]}
    # Each 4-frame recording is one window of the refinement: one written in part starts again.
    assert [rows[name]["new_frames"] for name in GOOD] == [0 if w == 4 else 4 for w in written]


def test_a_killed_worker_is_replaced_and_its_recordings_continue(recordings, tmp_path, caplog):
    root, reference = recordings
    killed = []

    def kill_workers(done, total):
        """At the first frame written: kill every worker process of the pool."""
        if done and not killed:
            killed.extend(multiprocessing.active_children())
            for child in killed:
                os.kill(child.pid, signal.SIGKILL)

    summary = batch.fit_many(str(root), str(tmp_path / "out"), workers=2, progress=kill_workers)
    assert killed and "a worker process died; restarting" in caplog.text
    assert_same_as_fit(tmp_path / "out", reference)
    assert summary["total"]["failed"] == 2


def test_usage_errors_are_one_line(recordings, tmp_path, capsys, monkeypatch):
    root, _ = recordings
    (tmp_path / "empty" / "nested").mkdir(parents=True)
    status, _, errors = fit_many(capsys, tmp_path / "empty", tmp_path / "out")
    assert status == 2 and errors == [f"torchconic: error: {tmp_path / 'empty'}: no data folder (a folder holding "
                                      "cameras.json) under it"]
    status, _, errors = fit_many(capsys, root / "fist", tmp_path / "out")
    assert status == 2 and len(errors) == 1 and "is a data folder itself" in errors[0]
    status, _, errors = fit_many(capsys, root, tmp_path / "out", "--resume", "--overwrite")
    assert status == 2 and errors == ["torchconic: error: --resume and --overwrite exclude each other"]
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    status, _, errors = fit_many(capsys, root, "--out", tmp_path / "out", "--ray")
    assert status == 2 and errors == ["torchconic: error: --ray needs Ray, which is not installed: "
                                      "pip install -e '.[ray]' (or pip install 'ray>=2.9')"]
    assert not (tmp_path / "out" / "fist").exists()


def ray_task_processes():
    """The pids of the processes running a track_recording Ray task (Ray titles them ``ray::track_recording``)."""
    pids = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if f.read().startswith(b"ray::track_recording"):
                    pids.append(int(pid))
        except OSError:
            pass
    return pids


def test_ray_tracks_each_recording_as_fit_does_and_retries_killed_tasks(recordings, tmp_path, capsys, monkeypatch):
    ray = pytest.importorskip("ray")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    root, reference = recordings
    out = tmp_path / "out"
    killed = []

    def kill_tasks():
        """Once the first frame is written: kill the Ray worker processes running tasks (a lost node)."""
        # A bound for a hang only: on a loaded 2-core machine Ray's start and the first frame took
        # more than a minute, and a kill before any task runs tests nothing.
        deadline = time.time() + 600
        while time.time() < deadline and not any((out / name / "poses.jsonl").exists() and
                                                 (out / name / "poses.jsonl").read_bytes().count(b"\n")
                                                 for name in GOOD):
            time.sleep(0.02)
        killed.extend(ray_task_processes())
        for pid in killed:
            os.kill(pid, signal.SIGKILL)

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    killer = threading.Thread(target=kill_tasks, daemon=True)
    try:
        killer.start()
        status, _, errors = fit_many(capsys, root, "--out", out, "--ray")
        assert_bad_reported(status, errors)
        assert_same_as_fit(out, reference)
        assert ray.is_initialized()  # the caller's Ray is left running
    finally:
        ray.shutdown()
    killer.join()
    assert killed  # the tasks were retried, and resumed: the files are fit's
    assert json.loads((out / "summary.json").read_text())["total"]["engine"] == "ray (local)"
