import json
import os
import shutil

import cv2
import numpy as np
import pytest
import torch

import torchconic as tc
from torchconic.app.poses import POSE_KEYS, read_records
from torchconic.app.synth import demo_cameras, synthesize
from torchconic.app.tracking import RunError, TrackOptions, Tracker, prepare_run, run_description, track_folder, \
    visual_hull_centre

FRAMES = 6


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small problems: one thread is fastest, and safe on a shared machine
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def hand():
    return tc.HandModel.default()


@pytest.fixture(scope="module")
def sequence(tmp_path_factory, hand):
    root = str(tmp_path_factory.mktemp("tracking") / "data")
    synthesize(root, hand, "spread", 3, FRAMES, (90, 120), binary=True, seed=3)
    return root


@pytest.fixture(scope="module")
def full_run(sequence, hand, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("tracking") / "full")
    summary = track_folder(sequence, out, hand)
    return out, summary, read_records(os.path.join(out, "poses.jsonl"), POSE_KEYS)[0]


def _truth(sequence):
    return read_records(os.path.join(sequence, "ground_truth.jsonl"))[0]


def _errors(records, truth):
    return np.stack([np.linalg.norm(np.array(r["joints"]) - np.array(t["joints"]), axis=-1)
                     for r, t in zip(records, truth)])


def test_visual_hull_centre_finds_a_point_seen_by_every_camera():
    cams = demo_cameras(4, (60, 80))
    point = torch.tensor([12.0, -20.0, 7.0], dtype=torch.float64)
    uv = cams.project_points(point).numpy()
    sil = np.zeros((4, 60, 80), np.float32)
    for c in range(4):
        cv2.circle(sil[c], tuple(int(round(v * 16)) for v in uv[c]), 4 * 16, 1.0, -1, cv2.LINE_8, 4)
    found = visual_hull_centre(cams, torch.as_tensor(sil))
    assert (found - point).norm() < 1.0
    # one camera: the ray alone does not fix the point; the given depth does
    depth = (cams.R[0] @ point + cams.t[0])[2]
    one = visual_hull_centre(cams, torch.as_tensor(sil * np.array([1, 0, 0, 0])[:, None, None]),
                             depths=torch.full((4,), float(depth)))
    assert (one - point).norm() < 1.0
    assert visual_hull_centre(cams, torch.zeros(4, 60, 80)) is None


def test_place_moves_the_rest_pose_onto_the_silhouettes(hand):
    cams = demo_cameras(3, (90, 120))
    truth = hand.rest_state(1, dtype=torch.float64)
    truth[0, :3] += torch.tensor([25.0, -15.0, 20.0], dtype=torch.float64)
    with torch.no_grad():
        target = (tc.SilhouetteRenderer(hand, cams)(truth) > 0).float()
    tracker = Tracker(hand, cams, TrackOptions())
    placed = tracker.place(target)
    assert (placed[0, :3].double() - truth[0, :3]).norm() < 2.0
    assert torch.equal(placed[0, 3:], hand.rest_state(1)[0, 3:])


def test_tracks_a_sequence(full_run, sequence):
    out, summary, records = full_run
    assert [r["frame"] for r in records] == [f"{k:06d}" for k in range(FRAMES)]
    for r in records:
        assert list(r) == list(POSE_KEYS)
        assert len(r["state"]) == 26 and np.array(r["joints"]).shape == (26, 3)
        assert r["tracked"] is True and r["iterations"] > 0 and r["cost"] >= 0
    err = _errors(records, _truth(sequence))
    assert err.mean() < 1.5 and err.max() < 6.0, (err.mean(), err.max())
    assert summary["tracked"] == FRAMES and summary["frames_per_second"] > 0
    with open(os.path.join(out, "run.json")) as f:
        run = json.load(f)
    assert run["data"] == os.path.abspath(sequence) and run["options"]["saturation"] is None
    assert run["silhouettes"] == {"cam0": "mask", "cam1": "mask", "cam2": "mask"}


def test_float64_gives_the_same_accuracy(sequence, hand, tmp_path):
    track_folder(sequence, str(tmp_path), hand, TrackOptions(dtype="float64"))
    err = _errors(read_records(str(tmp_path / "poses.jsonl"), POSE_KEYS)[0], _truth(sequence))
    assert err.mean() < 1.5


def test_empty_silhouette_frame_carries_the_pose_over(sequence, hand, tmp_path, caplog):
    data = str(tmp_path / "data")
    shutil.copytree(sequence, data, ignore=shutil.ignore_patterns("00000[4-9].png"))
    blank = os.path.join(data, "cam2", "000002.png")
    cv2.imwrite(blank, np.zeros((90, 120), np.uint8))
    track_folder(data, str(tmp_path / "out"), hand)
    records = read_records(str(tmp_path / "out" / "poses.jsonl"), POSE_KEYS)[0]
    assert [r["tracked"] for r in records] == [True, True, False, True]
    assert records[2]["state"] == records[1]["state"] and records[2]["iterations"] == 0
    assert not records[2]["converged"] and records[2]["cost"] > 0
    assert f"{blank}: empty silhouette; frame 000002 not tracked, previous pose carried over" in caplog.text
    assert _errors(records[3:], _truth(sequence)[3:4]).mean() < 1.5


def test_init_json_starts_the_first_frame(sequence, hand, tmp_path):
    data = str(tmp_path / "data")
    shutil.copytree(sequence, data, ignore=shutil.ignore_patterns("00000[1-9].png"))
    wrong = hand.rest_state(1, dtype=torch.float64)
    wrong[0, :3] += 60.0  # far from the data: visible only if init.json is used
    with open(os.path.join(data, "init.json"), "w") as f:
        json.dump({"state": wrong[0].tolist()}, f)
    track_folder(data, str(tmp_path / "out"), hand, TrackOptions(iterations=0, first_root_iterations=0))
    record = read_records(str(tmp_path / "out" / "poses.jsonl"), POSE_KEYS)[0][0]
    assert record["state"] == pytest.approx(wrong[0].tolist(), abs=1e-4)


def test_resume_after_an_interruption_gives_the_same_poses(full_run, sequence, hand, tmp_path):
    out, _, records = full_run
    part = str(tmp_path / "part")
    shutil.copytree(out, part)
    with open(os.path.join(part, "poses.jsonl")) as f:
        lines = f.readlines()
    with open(os.path.join(part, "poses.jsonl"), "w") as f:
        f.writelines(lines[:2])
        f.write(lines[2][:40])  # killed in the middle of writing frame 2
    summary = track_folder(sequence, part, hand, resume=True)
    assert summary["new_frames"] == FRAMES - 2
    assert read_records(os.path.join(part, "poses.jsonl"), POSE_KEYS)[0] == records


def test_output_folder_checks(full_run, sequence, hand, tmp_path):
    out, _, records = full_run
    frames = [r["frame"] for r in records]
    same = run_description(sequence, hand, None, TrackOptions())
    with pytest.raises(RunError, match=r"already holds this run \(6 of 6 frames\); use --resume"):
        prepare_run(out, same, frames, resume=False, overwrite=False)
    assert prepare_run(out, same, frames, resume=True, overwrite=False) == records
    assert prepare_run(out, same, frames, resume=False, overwrite=True) == []
    other = run_description(sequence, hand, None, TrackOptions(iterations=7))
    for resume in (False, True):
        with pytest.raises(RunError, match=r"holds a different run \(iterations 30 vs 7\); use --overwrite"):
            prepare_run(out, other, frames, resume=resume, overwrite=False)
    with pytest.raises(RunError, match="frame '000000' is not the data's frame 'a'"):
        prepare_run(out, same, ["a"] + frames[1:], resume=True, overwrite=False)
    stray = tmp_path / "stray"
    stray.mkdir()
    (stray / "poses.jsonl").write_text("")
    with pytest.raises(RunError, match="not a torchconic fit folder"):
        prepare_run(str(stray), same, frames, resume=True, overwrite=False)
    assert prepare_run(str(tmp_path / "new"), same, frames, resume=True, overwrite=False) == []


def test_options_are_checked():
    with pytest.raises(ValueError, match="saturation"):
        TrackOptions(saturation=0.0)
    with pytest.raises(ValueError, match="dtype"):
        TrackOptions(dtype="float16")
    with pytest.raises(ValueError, match="iterations"):
        TrackOptions(iterations=-1)
