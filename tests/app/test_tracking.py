import dataclasses
import json
import math
import os
import shutil

import cv2
import numpy as np
import pytest
import torch

import torchconic as tc
from torchconic.app import tracking
from torchconic.app.dataset import DataError, Dataset
from torchconic.app.gestures import gesture_states
from torchconic.app.poses import POSE_KEYS, read_records
from torchconic.app.synth import demo_cameras, random_trajectory, synthesize
from torchconic.app.tracking import FrameFit, RunError, TrackHistory, TrackOptions, Tracker, prepare_run, read_run, run_description, \
    hull_centres, refine_sequence, track_folder, track_sequence, visual_hull_centre
from torchconic.errors import TorchconicError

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


def test_hull_centres_of_masks_are_those_of_their_float64_weights():
    """Masks take the float32 sums (exact counts): the same points, to the bit, as the same
    silhouettes given as float64 weights (the general path), for a batch with empty cameras and
    an empty set."""
    cams = demo_cameras(4, (30, 40))
    masks = torch.rand(6, 4, 30, 40, generator=torch.Generator().manual_seed(3)) > 0.8
    masks[1] = False
    masks[2, :3] = False  # one camera left: no point
    masks[4, 1] = False
    points, ok = hull_centres(cams, masks)
    reference, reference_ok = hull_centres(cams, masks.double())
    assert ok.tolist() == [True, False, False, True, True, True] and torch.equal(ok, reference_ok)
    assert torch.equal(points, reference)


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
        assert list(r)[:len(POSE_KEYS)] == list(POSE_KEYS)  # then the distrust signals
        assert r["starts"] >= 1 and len(r["iou"]) == 3 and min(r["iou"]) > 0.9 and r["suspect"] is False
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
    track_folder(data, str(tmp_path / "out"), hand, TrackOptions(iterations=0, first_root_iterations=0, sharp_iterations=0, fine_iterations=0,
                                                                   smoothness=None))
    record = read_records(str(tmp_path / "out" / "poses.jsonl"), POSE_KEYS)[0][0]
    assert record["state"] == pytest.approx(wrong[0].tolist(), abs=1e-4)


@pytest.mark.parametrize("kept", [2, 3])
def test_resume_after_an_interruption_gives_the_same_poses(sequence, hand, tmp_path, monkeypatch, kept):
    # Windows of 4 refined frames, 2 of them emitted at a time: the full run writes frames 0-1
    # after frame 3's fit, then 2-5. Killed while writing frame `kept`: after the window (2), or
    # within the next (3: the resume starts again at that window's first frame, 2).
    monkeypatch.setattr(tracking, "REFINE_WINDOW", 4)
    monkeypatch.setattr(tracking, "REFINE_OVERLAP", 2)
    out = str(tmp_path / "full")
    track_folder(sequence, out, hand)
    records = read_records(os.path.join(out, "poses.jsonl"), POSE_KEYS)[0]
    assert all("tracked_state" in r for r in records)
    part = str(tmp_path / "part")
    shutil.copytree(out, part)
    with open(os.path.join(part, "poses.jsonl")) as f:
        lines = f.readlines()
    with open(os.path.join(part, "poses.jsonl"), "w") as f:
        f.writelines(lines[:kept])
        f.write(lines[kept][:40])  # killed in the middle of writing frame `kept`
    summary = track_folder(sequence, part, hand, resume=True)
    assert summary["new_frames"] == FRAMES - 2
    assert read_records(os.path.join(part, "poses.jsonl"), POSE_KEYS)[0] == records


def test_a_bad_file_mid_run_keeps_the_refined_frames_before_it_and_resumes_to_the_same_poses(
        full_run, sequence, hand, tmp_path):
    _, _, records = full_run
    data = str(tmp_path / "data")
    shutil.copytree(sequence, data)
    bad = os.path.join(data, "cam1", "000003.png")
    good = open(bad, "rb").read()
    with open(bad, "wb") as f:
        f.write(b"not a png")
    out = str(tmp_path / "out")
    with pytest.raises(DataError, match="the 3 frames before it are kept"):
        track_folder(data, out, hand)
    kept = read_records(os.path.join(out, "poses.jsonl"), POSE_KEYS)[0]
    assert len(kept) == 3 and all("tracked_state" in r for r in kept)  # refined with the frames read
    with open(bad, "wb") as f:
        f.write(good)
    track_folder(data, out, hand, resume=True)  # their window starts again at frame 0
    assert read_records(os.path.join(out, "poses.jsonl"), POSE_KEYS)[0] == records


def test_resume_without_the_refinement_continues_after_the_last_frame(sequence, hand, tmp_path):
    out = str(tmp_path / "full")
    options = TrackOptions(smoothness=None)
    track_folder(sequence, out, hand, options)
    records = read_records(os.path.join(out, "poses.jsonl"), POSE_KEYS)[0]
    assert not any("tracked_state" in r for r in records)
    with open(os.path.join(out, "poses.jsonl")) as f:
        lines = f.readlines()
    with open(os.path.join(out, "poses.jsonl"), "w") as f:
        f.writelines(lines[:3])
    summary = track_folder(sequence, out, hand, options, resume=True)
    assert summary["new_frames"] == FRAMES - 3
    assert read_records(os.path.join(out, "poses.jsonl"), POSE_KEYS)[0] == records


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


def test_a_run_json_from_before_the_finger_sweep(full_run, sequence, hand, tmp_path):
    """An older run.json has no finger_sweep: it meant none, so a robust run there is another run
    (its poses would differ), while the paper's tracker (no recovery, no sweep) resumes."""
    out, _, records = full_run
    frames = [r["frame"] for r in records]
    for name, options, differs in (("robust", TrackOptions(), r"\(finger_sweep False vs True\)"),
                                   ("paper", TrackOptions.paper(), None)):
        _check_older_run(tmp_path / name, sequence, hand, frames, options, options, ["finger_sweep"], differs)


def _check_older_run(folder, sequence, hand, frames, before, now, missing, differs):
    """A run folder whose run.json has ``before``'s options without the keys ``missing`` (an older
    version's): resuming it with ``now`` is refused naming ``differs`` (a regex), or, when None, resumes."""
    old = run_description(sequence, hand, None, before)
    for key in missing:
        del old["options"][key]
    folder.mkdir()
    (folder / "run.json").write_text(json.dumps(old))
    (folder / "poses.jsonl").write_text("")
    new = run_description(sequence, hand, None, now)
    if differs:
        with pytest.raises(RunError, match=r"holds a different run " + differs + "; use --overwrite"):
            prepare_run(str(folder), new, frames, resume=True, overwrite=False)
    else:
        assert prepare_run(str(folder), new, frames, resume=True, overwrite=False) == []


def test_a_run_json_from_before_reacquire_rotations(full_run, sequence, hand, tmp_path):
    """An older run.json has no reacquire_rotations: its re-acquisition screened search_rotations
    orientations, so it is the same run only with both counts as then."""
    out, _, records = full_run
    frames = [r["frame"] for r in records]
    cases = ((TrackOptions(search_rotations=256), TrackOptions(), r"\(search_rotations 256 vs 1024\)"),
             (TrackOptions(), TrackOptions(), r"\(reacquire_rotations 1024 vs 256\)"),
             (TrackOptions(search_rotations=256), TrackOptions(search_rotations=256), None))
    for k, (before, now, differs) in enumerate(cases):
        _check_older_run(tmp_path / str(k), sequence, hand, frames, before, now, ["reacquire_rotations"], differs)


def test_a_run_json_from_before_velocity_gain(full_run, sequence, hand, tmp_path):
    """An older run.json has no velocity_gain: its prediction was the constant-velocity step (gain 1,
    the default), so a run with another gain there is another run, and the paper's tracker (no
    prediction, whose gain decides nothing) resumes whatever the gains."""
    out, _, records = full_run
    frames = [r["frame"] for r in records]
    cases = ((TrackOptions(), TrackOptions(velocity_gain=0.75), r"\(velocity_gain 1.0 vs 0.75\)"),
             (TrackOptions(), TrackOptions(), None),
             (TrackOptions.paper(), TrackOptions.paper(), None),
             (TrackOptions.paper(velocity_gain=0.5), TrackOptions.paper(), None))
    for k, (before, now, differs) in enumerate(cases):
        missing = ["velocity_gain"] if k < 3 else []  # the last: a run.json that records its gain
        _check_older_run(tmp_path / str(k), sequence, hand, frames, before, now, missing, differs)


def test_options_are_checked():
    with pytest.raises(TorchconicError, match="saturation"):
        TrackOptions(saturation=0.0)
    with pytest.raises(TorchconicError, match="dtype"):
        TrackOptions(dtype="float16")
    with pytest.raises(TorchconicError, match="iterations"):
        TrackOptions(iterations=-1)
    for gain in (-0.1, math.nan, math.inf):
        with pytest.raises(TorchconicError, match="velocity_gain"):
            TrackOptions(velocity_gain=gain)
    for gain in (-0.1, 1.5, math.nan):
        with pytest.raises(TorchconicError, match=r"unseen_gain must be a share in \[0, 1\]"):
            TrackOptions(unseen_gain=gain)
    for share in (0.0, 1.0, -0.1, math.nan):
        with pytest.raises(TorchconicError, match=r"release must be None or a share in \(0, 1\)"):
            TrackOptions(release=share)
    with pytest.raises(TorchconicError, match="release_iterations must be >= 1"):
        TrackOptions(release_iterations=0)
    assert TrackOptions(release=None).release is None
    for share in (0.0, 1.0, -0.1, math.nan):
        with pytest.raises(TorchconicError, match=r"reseed must be None or a share in \(0, 1\)"):
            TrackOptions(reseed=share)
    assert TrackOptions(reseed=None).reseed is None and TrackOptions().reseed == 0.03
    for margin in (-1.0, math.inf, math.nan):
        with pytest.raises(TorchconicError, match=r"polish must be None or a finite margin >= 0 \(mm\)"):
            TrackOptions(polish=margin)
    assert TrackOptions(polish=None).polish is None and TrackOptions(polish=0.0).polish == 0.0
    assert TrackOptions().polish == 5.0
    for value in (1, 0, "yes", None):
        with pytest.raises(TorchconicError, match="arm_refit must be True or False"):
            TrackOptions(arm_refit=value)
    assert TrackOptions().arm_refit is True and TrackOptions(arm_refit=False).arm_refit is False
    for weight in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(TorchconicError, match="smoothness must be None or a finite weight > 0"):
            TrackOptions(smoothness=weight)
    with pytest.raises(TorchconicError, match="smooth_iterations must be >= 1"):
        TrackOptions(smooth_iterations=0)
    assert TrackOptions().smoothness == 100.0 and TrackOptions(smoothness=None).smoothness is None
    assert TrackOptions.paper().smoothness is None
    for distance in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(TorchconicError, match=r"retrack must be None or a finite distance > 0 \(mm\)"):
            TrackOptions(retrack=distance)
    assert TrackOptions().retrack == 4.0 and TrackOptions(retrack=None).retrack is None


def test_read_run_gives_one_line_errors(tmp_path):
    assert issubclass(RunError, TorchconicError)
    assert read_run(str(tmp_path)) == {}
    path = tmp_path / "run.json"
    path.write_text('{"format": ')
    with pytest.raises(RunError, match=r"run.json: invalid JSON at line 1 column 12: .*; use --overwrite to "
                                       r"replace the run$"):
        read_run(str(tmp_path))
    path.write_text("[1]")
    with pytest.raises(RunError, match=r"run.json: expected a JSON object; use --overwrite to replace the run$"):
        read_run(str(tmp_path))


# --------------------------------------------------------------------------- the policy without a folder

@pytest.fixture(scope="module")
def in_memory(hand):
    """3 cameras and 4 binary (C, H, W) numpy targets of a closing fist, rendered in memory."""
    cams = demo_cameras(3, (90, 120))
    states = gesture_states(hand, "fist", 4)
    with torch.no_grad():
        targets = (tc.SilhouetteRenderer(hand, cams)(states) > 0).float().numpy()
    return cams, list(targets)


def _states(fits):
    return [fit.state[0].tolist() for fit in fits]


def test_track_sequence_gives_track_folders_poses(full_run, sequence, hand):
    _, _, records = full_run
    dataset = Dataset.open(sequence)
    targets = [dataset.silhouettes(k)[0] for k in range(FRAMES)]  # in memory: the policy sees no folder
    tracker = Tracker(hand, dataset.cameras, TrackOptions(), binary=True)
    fits = list(track_sequence(tracker, targets, refine=True))
    assert _states(fits) == [r["state"] for r in records]
    assert [tracker.record(r["frame"], fit) for r, fit in zip(records, fits)] == records


def test_track_sequence_carries_empty_frames_and_restarts_until_tracked(in_memory, hand):
    cams, targets = in_memory
    tracker = Tracker(hand, cams, TrackOptions(iterations=3))
    blank, one_blind = np.zeros_like(targets[0]), targets[2] * np.array([1, 0, 1])[:, None, None]
    fits = list(track_sequence(tracker, [blank, targets[1], targets[2], one_blind, targets[3]]))
    assert [f.tracked for f in fits] == [False, True, True, False, True]
    assert [f.empty for f in fits] == [(0, 1, 2), (), (), (1,), ()]
    rest = hand.rest_state(1, dtype=torch.float32)
    assert torch.equal(fits[0].state, rest) and fits[0].iterations == 0 and not fits[0].converged
    # the first tracked frame starts as the first one: placed, with first_root_iterations
    assert _states(fits[1:2]) == _states(track_sequence(tracker, targets[1:2]))
    assert torch.equal(fits[3].state, fits[2].state) and fits[3].cost > 0
    history = TrackHistory()
    for fit in fits[:4]:
        history.update(fit)
    after = track_sequence(tracker, targets[3:4], history=history)
    assert _states(fits[4:]) == _states(after)  # from the carried pose, as a continuation
    # a given start is used for the first tracked frame, and carried before it
    start = rest.clone()
    start[0, :3] += 60.0
    frozen = Tracker(hand, cams, TrackOptions(iterations=0, first_root_iterations=0, sharp_iterations=0, fine_iterations=0))
    fits = list(track_sequence(frozen, [blank, targets[1]], init=start))
    assert torch.equal(fits[0].state, start) and torch.equal(fits[1].state, start)


def test_track_sequence_is_lazy_and_resumable(in_memory, hand):
    cams, targets = in_memory
    tracker = Tracker(hand, cams, TrackOptions(iterations=5))
    taken = []

    def stream():  # a live source: each frame is produced only when the tracker asks for it
        for target in targets:
            taken.append(len(taken))
            yield torch.as_tensor(target)

    fits = track_sequence(tracker, stream())
    first = next(fits)
    assert len(taken) == 1 and first.tracked and first.state.shape == (1, hand.num_dof)
    rest = list(fits)
    assert len(taken) == len(targets)
    whole = _states([first] + rest)
    history = TrackHistory()
    part = list(track_sequence(tracker, targets[:2], history=history))
    assert history.state is part[-1].state and history.any_tracked
    part += track_sequence(tracker, targets[2:], history=history)
    assert _states(part) == whole
    # the history rebuilt from saved records continues the same way (what --resume does)
    records = [tracker.record(f"{k:06d}", fit) for k, fit in enumerate(part[:2])]
    rebuilt = TrackHistory.from_records(records, tracker.options.suspect_window, tracker.dtype)
    assert _states(list(track_sequence(tracker, targets[2:], history=rebuilt))) == whole[2:]


def test_tracker_leaves_the_callers_hand_where_it_is(hand):
    buffers = dict(hand.named_buffers())
    tracker = Tracker(hand, demo_cameras(2, (30, 40)), TrackOptions(), device="cpu")
    assert tracker.hand is not hand
    assert all(b is buffers[name] and b.device.type == "cpu" for name, b in hand.named_buffers())
    assert all(torch.equal(b, buffers[name]) for name, b in tracker.hand.named_buffers())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_tracker_on_cuda_keeps_the_callers_hand_on_the_cpu(hand):
    buffers = dict(hand.named_buffers())
    tracker = Tracker(hand, demo_cameras(2, (30, 40)), TrackOptions(), device="cuda")
    assert all(b.device.type == "cuda" for b in tracker.hand.buffers())
    assert all(b is buffers[name] and b.device.type == "cpu" for name, b in hand.named_buffers())


def test_history_from_older_records_has_no_ious():
    """Records of older runs (no ``iou`` / ``suspect``) are good frames of unknown IoU: their costs
    and states count, and no IoU is made up for them (an IoU of 1 made the next frames' look fallen)."""
    old = {"frame": "0", "state": [0.0] * 26, "cost": 5.0, "iterations": 3, "converged": True, "tracked": True}
    new = {**old, "frame": "1", "cost": 6.0, "iou": [0.97, 0.95, 0.99], "suspect": False}
    history = TrackHistory.from_records([old, old], window=10, dtype=torch.float32)
    assert list(history.recent_costs) == [5.0, 5.0] and len(history.good_states) == 2 and history.last_good
    assert list(history.recent_ious) == []
    history = TrackHistory.from_records([old, new], window=10, dtype=torch.float32)
    assert list(history.recent_costs) == [5.0, 6.0] and list(history.recent_ious) == [0.95]


def test_the_seen_shares_are_recorded_and_a_rebuilt_history_predicts_with_them(in_memory, hand):
    """unseen_gain < 1: every tracked frame gets its seen shares (D, in [0, 1]), its record carries
    them, and the history rebuilt from the records continues as the uninterrupted run (--resume);
    unseen_gain 1 (the tracker of before) neither computes nor writes them."""
    cams, targets = in_memory
    init = gesture_states(hand, "fist", 4)[:1].float()
    tracker = Tracker(hand, cams, TrackOptions(iterations=5, unseen_gain=0.5))
    assert tracker.weighs_seen and Tracker(hand, cams, TrackOptions()).weighs_seen  # the default's 0.75
    assert not Tracker(hand, cams, TrackOptions(unseen_gain=1.0)).weighs_seen
    whole = list(track_sequence(tracker, targets, init=init))
    for fit in whole:
        assert len(fit.seen) == hand.num_dof and all(0.0 <= s <= 1.0 for s in fit.seen), fit.seen
    records = [tracker.record(f"{k:06d}", fit) for k, fit in enumerate(whole[:2])]
    assert all(r["seen"] == list(fit.seen) for r, fit in zip(records, whole))
    rebuilt = TrackHistory.from_records(records, tracker.options.suspect_window, tracker.dtype)
    assert rebuilt.seen == whole[1].seen
    assert _states(list(track_sequence(tracker, targets[2:], history=rebuilt))) == _states(whole[2:])
    before = Tracker(hand, cams, TrackOptions(iterations=5, unseen_gain=1.0))
    fit = next(track_sequence(before, targets, init=init))
    assert fit.seen == () and "seen" not in before.record("000000", fit)


def test_a_run_json_from_before_unseen_gain(full_run, sequence, hand, tmp_path):
    """An older run.json has no unseen_gain: every entry had the velocity gain (unseen_gain 1, not
    today's default), so another unseen_gain is another run, except for the paper's tracker (no prediction)."""
    out, _, records = full_run
    frames = [r["frame"] for r in records]
    cases = ((TrackOptions(), TrackOptions(), r"\(unseen_gain 1.0 vs 0.75\)"),
             (TrackOptions(), TrackOptions(unseen_gain=1.0), None),
             (TrackOptions.paper(unseen_gain=0.5), TrackOptions.paper(), None))
    for k, (before, now, differs) in enumerate(cases):
        _check_older_run(tmp_path / str(k), sequence, hand, frames, before, now, ["unseen_gain"] * (k < 2), differs)


def test_a_run_json_from_before_release(full_run, sequence, hand, tmp_path):
    """An older run.json has no release: no fit was released (None, the default), so another release
    is another run, except without the temporal prior (the paper's tracker: nothing to release)."""
    out, _, records = full_run
    frames = [r["frame"] for r in records]
    cases = ((TrackOptions(), TrackOptions(release=0.03), r"\(release None vs 0.03\)"),
             (TrackOptions(), TrackOptions(), None),
             (TrackOptions.paper(), TrackOptions.paper(release=0.03), None),
             (TrackOptions.paper(release=0.1), TrackOptions.paper(), None))
    for k, (before, now, differs) in enumerate(cases):
        _check_older_run(tmp_path / str(k), sequence, hand, frames, before, now, ["release"] * (k < 3), differs)


def test_a_run_json_from_before_polish(full_run, sequence, hand, tmp_path):
    """An older run.json has no polish: no fit was polished (None, not today's default), so another
    polish is another run, except where the forearm is not cut by the default rule (``forearm`` other
    than "erase": nothing to polish)."""
    out, _, records = full_run
    frames = [r["frame"] for r in records]
    cases = ((TrackOptions(), TrackOptions(), r"\(polish None vs 5.0\)"),
             (TrackOptions(), TrackOptions(polish=None), None),
             (TrackOptions.paper(), TrackOptions.paper(), None),
             (TrackOptions(forearm="erase-plane", polish=2.0), TrackOptions(forearm="erase-plane"), None))
    for k, (before, now, differs) in enumerate(cases):
        _check_older_run(tmp_path / str(k), sequence, hand, frames, before, now, ["polish"] * (k < 3), differs)


def test_a_run_json_from_before_arm_refit(full_run, sequence, hand, tmp_path):
    """An older run.json has no arm_refit: no frame was refitted with the arm modelled (False, not
    today's default), so another arm_refit is another run, except where the forearm is not cut by the
    default rule (``forearm`` other than "erase", the paper's tracker too: no refit)."""
    out, _, records = full_run
    frames = [r["frame"] for r in records]
    cases = ((TrackOptions(), TrackOptions(), r"\(arm_refit False vs True\)"),
             (TrackOptions(), TrackOptions(arm_refit=False), None),
             (TrackOptions.paper(), TrackOptions.paper(), None),
             (TrackOptions(forearm="erase-border", arm_refit=False), TrackOptions(forearm="erase-border"), None))
    for k, (before, now, differs) in enumerate(cases):
        _check_older_run(tmp_path / str(k), sequence, hand, frames, before, now, ["arm_refit"] * (k < 3), differs)


def test_a_run_json_from_before_smoothness(full_run, sequence, hand, tmp_path):
    """An older run.json has no smoothness nor smooth_iterations: no frame was refined (None, not
    today's default), so another smoothness is another run; its iterations decide nothing then."""
    out, _, records = full_run
    frames = [r["frame"] for r in records]
    both = ["smoothness", "smooth_iterations"]
    cases = ((TrackOptions(), TrackOptions(), r"\(smoothness None vs 100.0\)"),
             (TrackOptions(), TrackOptions(smoothness=None), None),
             (TrackOptions(smoothness=None, smooth_iterations=3), TrackOptions(smoothness=None), None),
             (TrackOptions.paper(), TrackOptions.paper(), None))
    for k, (before, now, differs) in enumerate(cases):
        _check_older_run(tmp_path / str(k), sequence, hand, frames, before, now, both * (k != 2), differs)


def test_a_run_json_from_before_retrack(full_run, sequence, hand, tmp_path):
    """An older run.json has no retrack: its refinement ran no backward chains (None, not today's
    default), so another retrack is another run, except without the refinement (the paper's tracker)."""
    out, _, records = full_run
    frames = [r["frame"] for r in records]
    cases = ((TrackOptions(), TrackOptions(), r"\(retrack None vs 4.0\)"),
             (TrackOptions(), TrackOptions(retrack=None), None),
             (TrackOptions(smoothness=None, retrack=2.0), TrackOptions(smoothness=None), None),
             (TrackOptions.paper(), TrackOptions.paper(), None))
    for k, (before, now, differs) in enumerate(cases):
        _check_older_run(tmp_path / str(k), sequence, hand, frames, before, now, ["retrack"] * (k != 2), differs)


def test_a_run_json_from_before_ignore_undecided(full_run, sequence, hand, tmp_path):
    """An older run.json has no ignore_undecided: the forearm cut's undecided pixels were counted (False,
    not today's default), so another value is another run, except without any cut (forearm "none",
    the paper's tracker too)."""
    out, _, records = full_run
    frames = [r["frame"] for r in records]
    cases = ((TrackOptions(), TrackOptions(), r"\(ignore_undecided False vs True\)"),
             (TrackOptions(), TrackOptions(ignore_undecided=False), None),
             (TrackOptions(forearm="none"), TrackOptions(forearm="none"), None),
             (TrackOptions.paper(), TrackOptions.paper(), None))
    for k, (before, now, differs) in enumerate(cases):
        _check_older_run(tmp_path / str(k), sequence, hand, frames, before, now, ["ignore_undecided"], differs)


class _Refiner:
    """A stand-in :class:`Tracker` for :func:`refine_sequence`: records each window and marks its fits."""

    device, dtype = torch.device("cpu"), torch.float64

    def __init__(self):
        self.calls = []

    def refine(self, targets, fits, fixed, end, frames=None):
        assert frames is None  # the stream gave no frames as given
        self.calls.append(([int(t[0, 0, 0, 0]) for t in targets.split(1)],
                           None if fixed is None else fixed[:, 0].tolist(), end))
        return [dataclasses.replace(f, state=f.state + 1000, tracked_state=f.state) for f in fits]


def _frame(k, tracked=True):
    target = torch.full((1, 1, 2, 2), float(k), dtype=torch.float64)
    state = torch.full((1, 3), float(k), dtype=torch.float64)
    return target, FrameFit(state, 0.0, 1, True, tracked)


def test_refine_sequence_windows(monkeypatch):
    """Windows of REFINE_WINDOW frames, the last REFINE_OVERLAP refined again with the next and emitted
    then; the two refined poses before a window held; an untracked frame ends the window (its last
    frame then held at its own fit, ``end``), carries the refined pose over, and holds nothing after
    it; every frame comes out once, in order."""
    monkeypatch.setattr(tracking, "REFINE_WINDOW", 4)
    monkeypatch.setattr(tracking, "REFINE_OVERLAP", 1)
    frames = [_frame(k) for k in range(8)]
    frames[5][1].state = frames[4][1].state.clone()  # frame 5 carries frame 4's pose over
    frames[5] = (frames[5][0], dataclasses.replace(frames[5][1], tracked=False))
    refiner = _Refiner()
    out = list(refine_sequence(refiner, iter(frames), fixed=torch.tensor([[-7.0, 0, 0]], dtype=torch.float64)))
    assert refiner.calls == [([0, 1, 2, 3], [-7.0], False),         # emits 0-2, keeps 3
                             ([3, 4], [1001.0, 1002.0], True),  # ended by the untracked frame 5
                             ([6, 7], None, True)]              # nothing held across it; the end emits all
    assert [float(f.state[0, 0]) for f in out] == [1000, 1001, 1002, 1003, 1004, 1004, 1006, 1007]
    assert out[5].tracked_state is not None and float(out[5].tracked_state[0, 0]) == 4  # what tracking carried


def test_refine_sequence_without_refinement_passes_the_fits_through(in_memory, hand):
    cams, targets = in_memory
    for options in (TrackOptions.paper(), TrackOptions(smoothness=None)):
        tracker = Tracker(hand, cams, options)
        assert not tracker.refines
        plain = list(track_sequence(tracker, targets))
        assert _states(list(track_sequence(tracker, targets, refine=True))) == _states(plain)
        assert all(f.tracked_state is None for f in plain)
    assert not Tracker(hand, cams, TrackOptions(), binary=False).refines  # field images: as the temporal prior


def test_the_last_frame_of_a_stream_takes_its_refined_pose_where_that_fits_it_better(in_memory, hand):
    """The closing fist's own fits: the refined last frame fits its silhouettes better than its own fit
    (the rule's free branch), so it is not held; the frames are refined all at once."""
    cams, targets = in_memory
    tracker = Tracker(hand, cams, TrackOptions())
    own = list(track_sequence(tracker, targets))
    refined = list(track_sequence(tracker, targets, refine=True))
    last = tracker.target(targets[-1])
    assert refined[-1].cost <= float(tracker.judge.cost(own[-1].state, last)[0])
    assert not torch.equal(refined[-1].state, refined[-1].tracked_state)


def test_the_last_frame_of_a_stream_is_held_where_its_refined_pose_fits_it_worse(in_memory, hand, monkeypatch):
    """The stream's last frame is first held at its own fit (``after``) while the window is refitted;
    then the frames before it are refitted with it free, which is taken only where the last frame
    fits its silhouettes at least as well as its own fit (here made to fit worse: held, its cost its
    own). A window that is not the stream's end is refitted once, all its frames free."""
    cams, targets = in_memory
    tracker = Tracker(hand, cams, TrackOptions(retrack=None))
    own = list(track_sequence(tracker, targets))
    T = torch.cat([tracker.target(t) for t in targets])
    init = torch.cat([f.state for f in own])
    real, calls = tracker._refit, []

    def worse_free_end(targets, init, fixed, after=None):
        result = real(targets, init, fixed, after)
        if after is None:  # the free end: its last frame made to fit worse than any own fit
            result.cost[-1] = 1e9
        calls.append((init.clone(), after, result))
        return result

    monkeypatch.setattr(tracker, "_refit", worse_free_end)
    fits = tracker.refine(T, own, end=True)
    assert len(calls) == 2 and torch.equal(calls[0][0], init[:-1]) and torch.equal(calls[0][1], init[-1:])
    assert calls[1][1] is None and torch.equal(calls[1][0], torch.cat([calls[0][2].state, init[-1:]]))
    assert torch.equal(fits[-1].state, init[-1:]) and torch.equal(fits[-1].tracked_state, init[-1:])
    assert fits[-1].cost == pytest.approx(float(tracker.judge.cost(init[-1:], T[-1:])[0]))
    for k, fit in enumerate(fits[:-1]):
        assert torch.equal(fit.state[0], calls[0][2].state[k]) and fit.cost == float(calls[0][2].cost[k])
    calls.clear()
    middle = tracker.refine(T, own, end=False)
    assert len(calls) == 1 and calls[0][1] is None and not torch.equal(middle[-1].state, init[-1:])


def test_the_free_end_refits_only_the_frames_just_before_the_last(hand, monkeypatch):
    """On a long window the free end refits the last REFINE_OVERLAP + 1 frames, the two before them held."""
    cams = demo_cameras(2, (24, 32))
    tracker = Tracker(hand, cams, TrackOptions(retrack=None))
    F = tracking.REFINE_OVERLAP + 5
    states = hand.rest_state(F, dtype=torch.float32) + torch.linspace(0, 1, F)[:, None]
    calls = []

    def record(targets, init, fixed, after=None):
        calls.append((init.shape[0], None if fixed is None else fixed.clone(), after))
        return tc.sequence.SequenceFit(init, torch.zeros(init.shape[0]), 0.0, 1, True)

    monkeypatch.setattr(tracker, "_refit", record)
    out, costs = tracker._free_end(torch.zeros(F, 2, 24, 32), states, torch.zeros(F), None)
    start = F - 1 - tracking.REFINE_OVERLAP
    assert calls == [(tracking.REFINE_OVERLAP + 1, calls[0][1], None)]
    assert torch.equal(calls[0][1], states[start - 2:start])
    assert torch.equal(out, states)  # the tail's last cost (0) is within its own (0): taken, here unchanged


def _retracker(hand, monkeypatch):
    """A :class:`Tracker` whose frame fit is a stand-in that returns its start: a chain then carries
    the pose it starts from down the frames it refits."""
    tracker = Tracker(hand, demo_cameras(1, (8, 8)), TrackOptions())
    monkeypatch.setattr(tracker, "fit", lambda target, init: FrameFit(init[:1].clone(), 0.0, 1, True, True))
    return tracker


def test_retrack_runs_back_from_each_run_of_moved_frames_until_a_frame_agrees(hand, monkeypatch):
    """Frames 1-2 and 4 moved more than ``retrack`` (4 mm) by the refinement. A chain starts from the
    refined pose after each run of moved frames: from frame 5's it refits 4, then 3, which the
    refinement left in place. Where 3's refit lands within RETRACK_AGREE_MM of its refined pose the
    chain ends there (3 keeps its own fit) and the next starts from 3's refined pose, refitting 2
    and 1, and ends at 0; where it lands farther off, the chain goes on through 3, 2, 1 to 0."""
    tracker = _retracker(hand, monkeypatch)
    tracked = hand.rest_state(6, dtype=torch.float32)
    for shift, agrees in ((1.0, True), (3.0, False)):
        refined = tracked.clone()
        refined[1:3, 0] += 10.0  # moved: every joint 10 mm
        refined[4, 0] += 6.0
        refined[3, 0] += shift  # left in place (under 4 mm): 1 or 3 mm from frame 5's pose (its own fit)
        starts, fitted, _ = tracker.retrack(torch.zeros(6, 1, 8, 8), tracked, refined, torch.full((6,), math.inf))
        assert fitted.tolist() == [1, 1, 1, 1, 1, 0]
        assert torch.equal(starts[4], refined[5]) and torch.equal(starts[0], tracked[0])
        assert torch.equal(starts[5], tracked[5])
        if agrees:
            assert torch.equal(starts[3], tracked[3])
            assert torch.equal(starts[2], refined[3]) and torch.equal(starts[1], refined[3])
        else:
            assert all(torch.equal(starts[k], refined[5]) for k in (1, 2, 3))


def test_retrack_ends_a_chain_where_its_fit_explains_the_frame_worse_than_the_refined_pose(hand, monkeypatch):
    """A backward fit whose cost on its frame exceeds the refined pose's there has lost the hand: the
    chain ends without taking it (frame 1 here; frame 2, before it, is taken), and the data given
    back is the targets as they were (no frame cut)."""
    tracker = _retracker(hand, monkeypatch)
    tracked = hand.rest_state(4, dtype=torch.float32)
    refined = tracked.clone()
    refined[:3, 0] += 10.0  # frames 0-2 moved; the chain starts from frame 3's refined pose
    costs = torch.full((4,), math.inf)
    costs[1] = -1.0  # below any cost: frame 1's backward fit explains it worse
    targets = torch.rand(4, 1, 8, 8)
    starts, fitted, data = tracker.retrack(targets, tracked, refined, costs)
    assert fitted.tolist() == [0, 1, 1, 0]
    assert torch.equal(starts[2], refined[3]) and torch.equal(starts[1], tracked[1])
    assert torch.equal(starts[0], tracked[0]) and torch.equal(data, targets)


def test_retrack_cuts_the_frames_as_given_afresh_at_each_backward_fit(hand, monkeypatch):
    """With the frames as given (the forearm cut): each backward fit fits its frame cut at its start,
    and the frame cut at the fit becomes that frame's data; a frame given as None keeps its target."""
    tracker = _retracker(hand, monkeypatch)
    tracked = hand.rest_state(3, dtype=torch.float32)
    refined = tracked.clone()
    refined[:2, 0] += 10.0
    targets = torch.zeros(3, 1, 8, 8)
    cuts, fitted_on = [], []

    def cut_at(frame, target, state):
        cuts.append((frame, float(state[0, 0])))
        return torch.full_like(target, float(frame) + len(cuts))

    monkeypatch.setattr(tracker, "cut_at", cut_at)
    monkeypatch.setattr(tracker, "fit", lambda target, init: (fitted_on.append(float(target.max())),
                                                              FrameFit(init[:1].clone(), 0.0, 1, True, True))[1])
    starts, fitted, data = tracker.retrack(targets, tracked, refined, torch.full((3,), math.inf), [10, None, None])
    assert fitted.tolist() == [1, 1, 0]
    assert cuts == [(10, float(refined[2, 0])), (10, float(refined[2, 0]))]  # frame 0 only: at its start, its fit
    assert fitted_on == [0.0, 11.0]  # frame 1 on its target; frame 0 on the first cut
    assert float(data[0].max()) == 12.0 and float(data[1].max()) == 0.0 and torch.equal(data[2], targets[2])


def test_retrack_fits_each_frame_from_the_pose_after_it_and_the_backward_prediction(hand, monkeypatch):
    """A backward fit's starts: the pose of the frame after it and the constant-velocity prediction
    backwards from the two after it (the refined ones where the chain starts)."""
    tracker = _retracker(hand, monkeypatch)
    starts_seen = []
    monkeypatch.setattr(tracker, "fit", lambda target, init: (starts_seen.append(init.clone()),
                                                              FrameFit(init[:1].clone(), 0.0, 1, True, True))[1])
    tracked = hand.rest_state(5, dtype=torch.float32)
    refined = tracked.clone()
    refined[:, 0] += torch.tensor([10.0, 10.0, 0.5, 1.0, 1.5])  # frames 0-1 moved; 2-4 a steady drift
    tracker.retrack(torch.zeros(5, 1, 8, 8), tracked, refined, torch.full((5,), math.inf))
    assert [s.shape[0] for s in starts_seen] == [2, 2]
    assert torch.equal(starts_seen[0][0], refined[2]) and torch.equal(starts_seen[0][1], 2 * refined[2] - refined[3])
    assert torch.equal(starts_seen[1][0], refined[2]) and torch.equal(starts_seen[1][1], refined[2])  # stood still


def test_retrack_runs_nothing_where_no_frame_moved_far_or_none_follows_it(hand, monkeypatch):
    tracker = _retracker(hand, monkeypatch)
    tracked = hand.rest_state(4, dtype=torch.float32)
    refined = tracked.clone()
    refined[:, 0] += 3.9  # under retrack (4 mm)
    starts, fitted, _ = tracker.retrack(torch.zeros(4, 1, 8, 8), tracked, refined, torch.full((4,), math.inf))
    assert starts is None and fitted.tolist() == [0, 0, 0, 0]
    refined[-1, 0] += 10.0  # moved, but the window's last frame: no refined frame after it to start from
    starts, fitted, _ = tracker.retrack(torch.zeros(4, 1, 8, 8), tracked, refined, torch.full((4,), math.inf))
    assert starts is None and fitted.tolist() == [0, 0, 0, 0]


def test_retrack_finds_first_frames_the_forward_tracking_lost(hand):
    """Brisk random motion (seed 9, 3 cameras): from the true first pose the forward tracking keeps a
    thumb 20 mm off in its first frames, which the refinement alone pulls only part of the way back;
    the backward chains from the frames that see it bring them within 5 mm, and count a start more."""
    truth = random_trajectory(hand, 40, 5.0, seed=9, penetration_mm=1.0)[:16]
    cams = demo_cameras(3, (240, 320))
    with torch.no_grad():
        masks = torch.cat([tc.SilhouetteRenderer(hand, cams)(x) > 0 for x in truth.split(8)]).float().numpy()
    worst = {}
    for retrack in (None, TrackOptions.retrack):
        tracker = Tracker(hand, cams, TrackOptions(retrack=retrack))
        fits = list(track_sequence(tracker, list(masks), init=truth[:1].float(), refine=True))
        states = torch.cat([f.state for f in fits]).double()
        worst[retrack] = (hand.joints(states) - hand.joints(truth)).norm(dim=-1).amax(-1)
        if retrack is not None:
            plain = [f.starts for f in track_sequence(tracker, list(masks), init=truth[:1].float())]
            assert [f.starts for f in fits][:3] == [k + 1 for k in plain[:3]]
    assert float(worst[None][0]) > 10.0
    assert float(worst[TrackOptions.retrack].max()) < 5.0


def test_refined_frames_report_their_own_cost_and_iou(in_memory, hand):
    cams, targets = in_memory
    tracker = Tracker(hand, cams, TrackOptions())
    assert tracker.refines
    own = list(track_sequence(tracker, targets))
    refined = list(track_sequence(tracker, targets, refine=True))
    assert _states([f for f in own]) == [f.tracked_state[0].tolist() for f in refined]
    assert any(not torch.equal(a.state, b.state) for a, b in zip(own, refined))
    for target, fit in zip(targets, refined):
        t = tracker.target(target)
        assert fit.cost == pytest.approx(float(tracker.judge.cost(fit.state, t)[0]), rel=1e-4)
        assert fit.iou == tracker.iou(t, fit.state)
        assert fit.seconds > 0
        record = tracker.record("f", fit)
        assert record["tracked_state"] == fit.tracked_state[0].tolist()


def test_a_run_json_from_before_reseed(full_run, sequence, hand, tmp_path):
    """An older run.json has no reseed: its finger check fitted no re-seeds (None, not today's default),
    so another reseed is another run, except without the finger check (the paper's tracker)."""
    out, _, records = full_run
    frames = [r["frame"] for r in records]
    cases = ((TrackOptions(), TrackOptions(), r"\(reseed None vs 0.03\)"),
             (TrackOptions(), TrackOptions(reseed=None), None),
             (TrackOptions.paper(), TrackOptions.paper(), None),
             (TrackOptions(finger_check=None, reseed=0.1), TrackOptions(finger_check=None), None))
    for k, (before, now, differs) in enumerate(cases):
        _check_older_run(tmp_path / str(k), sequence, hand, frames, before, now, ["reseed"] * (k < 3), differs)
