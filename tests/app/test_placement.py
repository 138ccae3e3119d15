"""The first frame's global search (placement="search") and the per-frame distrust signals."""
import dataclasses
import importlib.util
import json
import math
import os
import shutil

import numpy as np
import pytest
import torch

import torchconic as tc
from torchconic.app.gestures import gesture_states
from torchconic.app.poses import POSE_KEYS, PoseFileError, read_records
from torchconic.app.synth import demo_cameras, synthesize
from torchconic.app.tracking import (SEARCH_ALTERNATIVES, SEARCH_RESWEEP_GAIN, SEARCH_RESWEEPS, TrackOptions, Tracker,
                                     rotation_candidates, track_folder, track_sequence)
from torchconic.errors import TorchconicError
from torchconic.multistart import _flexion, finger_groups
from torchconic.rotations import rotvec_to_quat

from test_tracking import hand, one_thread  # noqa: F401 (fixtures: the default hand, one torch thread)

_SCRIPT = os.path.join(os.path.dirname(__file__), "..", "..", "scripts", "placement.py")
_spec = importlib.util.spec_from_file_location("placement_script", _SCRIPT)
placement_script = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(placement_script)  # its turned_hands: the measured cases' generator


def _angles(a, b):
    """Rotation angles (degrees) between half-angle rotation vectors a (N, 3) and b (M, 3): (N, M)."""
    qa, qb = rotvec_to_quat(a.double()), rotvec_to_quat(b.double())
    return torch.rad2deg(2 * torch.acos((qa @ qb.T).abs().clamp(max=1)))


def test_rotation_candidates_cover_the_rotations():
    x = rotation_candidates(256)
    assert x.shape == (256, 3) and float(x.norm(dim=-1).max()) <= math.pi / 2 + 1e-9
    assert torch.equal(x, rotation_candidates(256))  # deterministic
    gen = torch.Generator().manual_seed(0)
    q = torch.randn(500, 4, generator=gen, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True) * torch.sign(q[:, :1])
    probe = q[:, 1:] / q[:, 1:].norm(dim=-1, keepdim=True) * torch.atan2(q[:, 1:].norm(dim=-1, keepdim=True), q[:, :1])
    nearest = _angles(probe, x).min(-1).values
    random = _angles(probe, probe[:256]).fill_diagonal_(360.0).min(-1).values  # 256 random rotations
    assert float(nearest.max()) < 36.0 and float(nearest.mean()) < 20.0, (nearest.max(), nearest.mean())
    assert float(nearest.max()) < float(random.max()) and float(nearest.mean()) < float(random.mean())


def test_search_finds_turned_hands_the_hull_placement_does_not(hand):
    cams = demo_cameras(3, (120, 160))
    truth = placement_script.turned_hands(hand, 3, seed=11)
    with torch.no_grad():
        targets = (tc.SilhouetteRenderer(hand, cams)(truth) > 0).float()
    search, hull = (Tracker(hand, cams, TrackOptions(placement=p)) for p in ("search", "hull"))
    errors = {}
    for name, tracker in (("search", search), ("hull", hull)):
        fits = [next(track_sequence(tracker, [targets[k]])) for k in range(len(truth))]
        errors[name] = torch.stack([(hand.joints(f.state.double()) - hand.joints(truth[k:k + 1])).norm(dim=-1).max()
                                    for k, f in enumerate(fits)])
        if name == "search":  # the search's starts, then per round the sweep's mix and the alternative
            per_round = 1 + (SEARCH_ALTERNATIVES > 0)
            first = TrackOptions().search_starts + per_round
            last = TrackOptions().search_starts + per_round * SEARCH_RESWEEPS
            assert all(first <= f.starts <= last and min(f.iou) > 0.9 for f in fits), [f.starts for f in fits]
    assert float(errors["search"].max()) < 5.0, errors
    assert float(errors["hull"].max()) > 20.0, errors


def test_the_search_ends_with_the_finger_sweep_or_else_the_recovery(hand):
    """The search's last step: the sweep of single entries fixes one wrong joint of a found pose
    (resweep); without finger_sweep the recovery's starts run there instead."""
    cams = demo_cameras(3, (120, 160))
    truth = placement_script.turned_hands(hand, 1, seed=5)
    target = (tc.SilhouetteRenderer(hand, cams)(truth) > 0).float()
    tracker = Tracker(hand, cams, TrackOptions())
    lower, _ = hand.joint_limits()
    wrong = truth.float().clone()
    s = hand.dof_names.index("proximal_middle.rz")
    wrong[0, s] = lower[s]  # the middle finger spread to its limit: LM keeps it on that branch
    found = tracker.fit(target, wrong)
    error = lambda x: float((hand.joints(x.double()) - hand.joints(truth)).norm(dim=-1).max())  # noqa: E731
    assert error(found.state) > 5.0  # one joint on a wrong branch: the test can fail
    fixed = tracker.resweep(target, found)
    assert error(fixed.state) < 2.0 and fixed.cost < found.cost
    assert fixed.starts == found.starts + 1 + (SEARCH_ALTERNATIVES > 0)  # the sweep's mix and the alternative
    # Nothing cheaper: the found pose stays.
    again = tracker.resweep(target, fixed)
    assert torch.equal(again.state, fixed.state) or again.cost < fixed.cost
    without = Tracker(hand, cams, TrackOptions(finger_sweep=False))
    fit = next(track_sequence(without, [target[0]]))
    assert fit.starts == TrackOptions().search_starts + TrackOptions().recovery_keep


def test_the_alternative_refines_the_cheapest_finger_re_seeds(hand):
    """Resweep's alternative: the finger re-seeds of a pose (each finger at each level, its spread
    as it is and at rest) screened at 1/factor, the cheapest refined by LM there, the best one: a
    ring finger bent the wrong way and turned sideways comes back to the truth, which is one of
    the re-seeds (half its range, the spread at rest)."""
    cams = demo_cameras(3, (120, 160))
    truth = placement_script.turned_hands(hand, 1, seed=5)
    lower, upper = hand.joint_limits(dtype=torch.float64)
    ring = finger_groups(hand)["proximal_ring"]
    flexion = _flexion(hand, ring)
    truth[0, flexion] = (lower + 0.5 * (upper - lower))[flexion]
    truth[0, ring & ~flexion] = hand.rest_state(1, dtype=torch.float64)[0, ring & ~flexion]
    target = (tc.SilhouetteRenderer(hand, cams)(truth) > 0).float()
    tracker = Tracker(hand, cams, TrackOptions())
    wrong = truth.float().clone()
    entries = flexion.nonzero().flatten()
    for entry, share in zip(entries.tolist(), (0.05, 0.95, 0.05)):  # straight, bent, straight: a wrong branch
        wrong[0, entry] = float(lower[entry] + share * (upper[entry] - lower[entry]))
    spread = (ring & ~flexion).nonzero().flatten()
    wrong[0, spread] = upper[spread].float()  # turned to its limit
    error = lambda x: float((hand.joints(x.double()) - hand.joints(truth)).norm(dim=-1).max())  # noqa: E731
    assert error(wrong) > 10.0  # the test can fail
    fine = tracker.search_factors()[2]
    found = tracker._alternative(tracker.target(target[0]), wrong, fine, keep=4)
    assert found.shape == (1, hand.num_dof) and error(found) < 2.0, error(found)


@pytest.mark.parametrize("helps,gain,calls", [(0, 0.5, 1), (2, 0.5, 3), (9, 0.5, SEARCH_RESWEEPS),
                                               (9, SEARCH_RESWEEP_GAIN / 2, 1)])
def test_the_search_sweeps_again_only_after_a_sweep_that_helped(hand, monkeypatch, helps, gain, calls):
    """Another round of the last sweep only after one that lowered the cost by SEARCH_RESWEEP_GAIN
    or more, at most SEARCH_RESWEEPS: a search whose first sweep finds nothing, or only polishes
    the pose (the last case), ends after it; what each round found is kept."""
    cams = demo_cameras(3, (60, 80))
    truth = placement_script.turned_hands(hand, 1, seed=5)
    target = (tc.SilhouetteRenderer(hand, cams)(truth) > 0).float()
    seen = []

    def resweep(self, target, fit):
        seen.append(fit.cost)
        better = len(seen) <= helps
        return dataclasses.replace(fit, cost=fit.cost * (1.0 - gain) if better else fit.cost, starts=fit.starts + 1)

    monkeypatch.setattr(Tracker, "resweep", resweep)
    fit = Tracker(hand, cams, TrackOptions()).search(Tracker(hand, cams, TrackOptions()).target(target[0]))
    assert len(seen) == calls and fit.starts == TrackOptions().search_starts + calls
    assert fit.cost == pytest.approx(seen[0] * (1.0 - gain) ** min(helps, calls), rel=1e-12)


def test_search_handles_a_root_with_fewer_axes(hand):
    spec = json.loads(json.dumps(hand.to_dict()))
    spec["bones"][0]["mobility"] = [0, 0, 1]  # the wrist turns about z only
    spec.pop("dof", None)
    flat = tc.HandModel(spec)
    assert int(flat.root_mask()[3:].sum()) == 1
    cams = demo_cameras(3, (120, 160))
    truth = flat.rest_state(1, dtype=torch.float64)
    truth[0, flat.root_mask().nonzero().flatten()[3]] = 0.9  # about 100 degrees about z
    with torch.no_grad():
        target = (tc.SilhouetteRenderer(flat, cams)(truth) > 0).float()
    tracker = Tracker(flat, cams, TrackOptions(search_rotations=64))
    assert tracker._root_rotations(64).shape == (64, 1)
    fit = tracker.search(tracker.target(target[0]))
    assert float((flat.joints(fit.state.double()) - flat.joints(truth)).norm(dim=-1).max()) < 5.0


def test_options_check_the_search_and_the_loss_test():
    with pytest.raises(TorchconicError, match="placement"):
        TrackOptions(placement="guess")
    with pytest.raises(TorchconicError, match="search_starts"):
        TrackOptions(search_starts=0)


# --------------------------------------------------------------------------- distrust signals

@pytest.fixture(scope="module")
def closing(hand):
    """3 cameras and 5 binary targets of a closing fist, then one whose pose jumped (turned 60 degrees)."""
    cams = demo_cameras(3, (90, 120))
    states = gesture_states(hand, "fist", 15)[:5]  # small steps: tracked well
    jumped = states[-1:].clone()
    jumped[0, 5] += math.radians(60) / 2
    with torch.no_grad():
        targets = (tc.SilhouetteRenderer(hand, cams)(torch.cat([states, jumped])) > 0).float().numpy()
    return cams, list(targets)


def test_frames_record_starts_iou_and_no_suspicion_when_tracked_well(closing, hand):
    cams, targets = closing
    tracker = Tracker(hand, cams, TrackOptions(placement="hull"))
    fits = list(track_sequence(tracker, targets[:5]))
    assert [f.starts for f in fits] == [1] * 5
    assert all(len(f.iou) == 3 and min(f.iou) > 0.9 and max(f.iou) <= 1.0 for f in fits), [f.iou for f in fits]
    assert not any(f.suspect for f in fits)
    record = tracker.record("000000", fits[0])
    assert list(record)[:len(POSE_KEYS)] == list(POSE_KEYS)
    assert record["starts"] == 1 and record["iou"] == list(fits[0].iou) and record["suspect"] is False


def test_a_frame_whose_pose_jumped_is_suspect(closing, hand):
    cams, targets = closing
    tracker = Tracker(hand, cams, TrackOptions(placement="hull", iterations=5, root_iterations=2))
    fits = list(track_sequence(tracker, targets))
    assert [f.suspect for f in fits] == [False] * 5 + [True], [(f.cost, min(f.iou)) for f in fits]
    # the cost rule alone: a cost far above the recent ones
    lost = fits[-1]
    lost.iou = (1.0, 1.0, 1.0)
    assert tracker.suspect(lost, [f.cost for f in fits[:5]])
    assert not tracker.suspect(lost, [f.cost for f in fits[:2]])  # too little history: IoU only
    blank = track_sequence(tracker, [targets[0] * np.array([1, 0, 1])[:, None, None]])
    untracked = next(blank)
    assert not untracked.tracked and untracked.starts == 0 and untracked.iou[1] == 0.0 and not untracked.suspect


@pytest.fixture(scope="module")
def sequence(tmp_path_factory, hand):
    root = str(tmp_path_factory.mktemp("placement") / "data")
    synthesize(root, hand, "spread", 3, 4, (90, 120), binary=True, seed=3)
    return root


def test_resume_of_a_run_written_without_the_new_keys(sequence, hand, tmp_path):
    # unseen_gain 1: the records of before had no seen shares either (a resume without them predicts
    # as unseen_gain 1 does; test_tracking checks a resume with them); nor any refinement
    before = dict(unseen_gain=1.0, smoothness=None)
    full = str(tmp_path / "full")
    track_folder(sequence, full, hand, TrackOptions(**before))
    records = read_records(os.path.join(full, "poses.jsonl"), POSE_KEYS)[0]
    assert all({"starts", "iou", "suspect"} <= set(r) for r in records)
    assert records[0]["starts"] >= TrackOptions().search_starts + 1 + (SEARCH_ALTERNATIVES > 0)
    assert records[1]["starts"] == 1
    old = str(tmp_path / "old")
    shutil.copytree(full, old)
    with open(os.path.join(old, "run.json")) as f:
        run = json.load(f)
    for key in ("placement", "search_rotations", "search_starts", "search_iterations", "suspect_iou", "suspect_cost",
                "suspect_window"):
        del run["options"][key]
    with open(os.path.join(old, "run.json"), "w") as f:
        json.dump(run, f)
    with open(os.path.join(old, "poses.jsonl"), "w") as f:
        for r in records[:2]:
            f.write(json.dumps({k: r[k] for k in POSE_KEYS}) + "\n")
    # an older run.json meant the hull placement
    with pytest.raises(Exception, match="placement 'hull' vs 'search'"):
        track_folder(sequence, old, hand, TrackOptions(**before), resume=True)
    summary = track_folder(sequence, old, hand, TrackOptions(placement="hull", **before), resume=True)
    assert summary["new_frames"] == 2
    resumed = read_records(os.path.join(old, "poses.jsonl"), POSE_KEYS)[0]
    assert [list(r) for r in resumed[:2]] == [list(POSE_KEYS)] * 2
    assert all(r["starts"] == 1 and len(r["iou"]) == 3 and r["suspect"] is False for r in resumed[2:]), \
        [(r["starts"], r["suspect"]) for r in resumed[2:]]
    assert [r["state"] for r in resumed[2:]] == [r["state"] for r in records[2:]]  # from the same poses


def test_pose_files_check_the_new_keys_where_present(tmp_path):
    line = {"frame": "0", "state": [0.0], "joints": [[0.0, 0.0, 0.0]], "cost": 1.0, "iterations": 1,
            "converged": True, "tracked": True}
    path = tmp_path / "poses.jsonl"
    for key, value, message in (("iou", [1.5], "iou: expected a list of numbers in"),
                                ("starts", -1, "starts: expected a count of starts"),
                                ("suspect", 1, "suspect: expected true or false")):
        path.write_text(json.dumps({**line, key: value}) + "\n")
        with pytest.raises(PoseFileError, match=message):
            read_records(str(path), POSE_KEYS)
    path.write_text(json.dumps({**line, "starts": 4, "iou": [0.9, 1.0], "suspect": False}) + "\n")
    assert read_records(str(path), POSE_KEYS)[0][0]["iou"] == [0.9, 1.0]


def test_the_search_split_over_threads_finds_the_same_pose(hand, monkeypatch):
    from torchconic.app import tracking
    cams = demo_cameras(3, (120, 160))
    truth = placement_script.turned_hands(hand, 1, seed=5)
    with torch.no_grad():
        target = (tc.SilhouetteRenderer(hand, cams)(truth) > 0).float()
    tracker = Tracker(hand, cams, TrackOptions())
    seen = set()
    split = tracking._in_threads

    def watched(work, x, threads=None):
        def recorded(part):
            seen.add(__import__("threading").current_thread().name)
            return work(part)
        return split(recorded, x, threads)

    monkeypatch.setattr(tracking, "_in_threads", watched)
    fits = {}
    for threads in (1, 2, 3):
        monkeypatch.setattr(tracking, "_search_threads", lambda threads=threads: threads)
        fits[threads] = tracker.search(tracker.target(target[0]))
    assert "torchconic-search" in seen  # the shares did run in other threads
    for threads in (2, 3):  # every state's result is its own: the same pose, bit for bit
        assert torch.equal(fits[threads].state, fits[1].state)
        assert fits[threads].cost == fits[1].cost and fits[threads].iou == fits[1].iou


def test_in_threads_keeps_the_order_writes_into_the_states_and_raises_a_share_error():
    from torchconic.app.tracking import _in_threads
    x = torch.arange(10.0)[:, None].repeat(1, 3)

    def work(part):
        part[:, 0] += 100  # a view: written into x
        return part[:, 1].clone()

    parts = _in_threads(work, x, threads=3)
    assert len(parts) == 3 and torch.equal(torch.cat(parts), torch.arange(10.0))
    assert torch.equal(x[:, 0], torch.arange(10.0) + 100)
    assert len(_in_threads(work, x[:1], threads=2)) == 1  # never more shares than states

    def failing(part):
        if float(part[0, 1]) > 0:
            raise ValueError("share failed")
        return part

    with pytest.raises(ValueError, match="share failed"):
        _in_threads(failing, x, threads=2)


def test_the_search_takes_a_second_thread_only_for_an_idle_core(monkeypatch):
    from torchconic.app import tracking
    monkeypatch.setattr(tracking.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    for load, threads in ((0.0, 2), (1.0, 2), (1.4, 2), (1.6, 1), (2.0, 1), (6.0, 1)):
        monkeypatch.setattr(tracking.os, "getloadavg", lambda load=load: (load, load, load))
        assert tracking._search_threads() == threads, load
    monkeypatch.setattr(tracking.os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    monkeypatch.setattr(tracking, "SEARCH_THREADS", 1)
    assert tracking._search_threads() == 1  # never above the cap
    monkeypatch.setattr(tracking, "SEARCH_THREADS", 2)
    monkeypatch.setattr(tracking.os, "sched_getaffinity", lambda pid: {0}, raising=False)
    assert tracking._search_threads() == 1  # one core: no split


def test_the_search_lm_fits_each_distinct_state_once_and_finds_what_one_batch_does(hand, monkeypatch):
    from torchconic.app import tracking
    cams = demo_cameras(3, (120, 160))
    truth = placement_script.turned_hands(hand, 1, seed=8)
    with torch.no_grad():
        target = (tc.SilhouetteRenderer(hand, cams)(truth) > 0).float()
    tracker = Tracker(hand, cams, TrackOptions(search_starts=3))
    target = tracker.target(target[0])
    x = tracker.candidates()[::97][:5]
    tracker.screen(target, x, 2, rounds=1)
    x = torch.cat([x, x[1:3], x[:1]])  # 8 states, 5 distinct
    batches = []
    refine = tracker._refine
    monkeypatch.setattr(tracker, "_refine", lambda t, init, *a: batches.append(init.shape[0]) or refine(t, init, *a))
    monkeypatch.setattr(tracking, "_search_threads", lambda: 1)
    found = tracker._search_lm(target, x, 2)
    assert batches == [5]
    whole = refine(target, x, *tracking.SEARCH_LM, 2)  # the unsplit, undeduplicated batch
    assert torch.equal(found, whole.state[whole.cost.argsort()[:3]])


def test_the_search_ends_with_the_recovery_around_its_pose(hand, monkeypatch):
    """With recovery on and no finger sweep, the searched pose goes through Tracker.recover (the per-finger re-seeds: the
    search's usual miss is one finger on a wrong branch) from that pose; with it off, not at all."""
    cams = demo_cameras(3, (60, 80))
    truth = placement_script.turned_hands(hand, 1, seed=5)
    with torch.no_grad():
        target = (tc.SilhouetteRenderer(hand, cams)(truth) > 0).float()
    calls = []
    original = Tracker.recover

    def recover(self, target, fit, start, *args, **kwargs):
        calls.append((fit.state.clone(), start.clone()))
        return original(self, target, fit, start, *args, **kwargs)

    monkeypatch.setattr(Tracker, "recover", recover)
    options = TrackOptions(finger_sweep=False)  # with it, Tracker.resweep (tested above) instead
    fit = Tracker(hand, cams, options).search(target)
    assert len(calls) == 1 and torch.equal(calls[0][0], calls[0][1])  # around the searched pose itself
    assert fit.cost <= float(Tracker(hand, cams, options).judge.cost(calls[0][0], target)[0]) + 1e-3
    calls.clear()
    Tracker(hand, cams, TrackOptions()).search(target)
    Tracker(hand, cams, TrackOptions(recovery=False)).search(target)
    assert calls == []
