"""Synthetic data: recovery trials and written sequences."""
import json
import math
import os

import pytest
import torch

import torchconic as tc
from torchconic.app.dataset import DataError
from torchconic.app.synth import kept_apart, random_trajectory, recovery_trials, synthesize
from torchconic.cameras import demo_cameras
from torchconic.errors import TorchconicError
from torchconic.priors import Interpenetration


def test_recovery_trials_ranges_and_seeding():
    hand = tc.HandModel.default()
    truth, init = recovery_trials(hand, 200, seed=3, rot_deg=4.0, pos_mm=4.0)
    again, _ = recovery_trials(hand, 200, seed=3)
    assert torch.equal(truth, again) and truth.shape == init.shape == (200, 26)
    assert truth[:, 3:].abs().max() <= 0.3
    assert (truth[:, :3] - hand.rest_state(1, dtype=torch.float64)[:, :3]).abs().max() <= 10
    assert (init - truth)[:, 3:].abs().max() <= math.radians(4.0) / 2 + 1e-12
    assert (init - truth)[:, :3].abs().max() <= 4.0


def test_demo_cameras_look_at_the_hand():
    hand = tc.HandModel.default()
    cams = demo_cameras(3, (60, 80))
    with torch.no_grad():
        images = tc.SilhouetteRenderer(hand, cams)(hand.rest_state(1, dtype=torch.float64))
    assert ((images > 0).flatten(2).float().mean(-1) > 0.05).all()  # every camera sees the hand


def test_synthesize_writes_the_layout_and_ground_truth(tmp_path):
    hand = tc.HandModel.default()
    synthesize(str(tmp_path / "d"), hand, "fist", num_cameras=2, num_frames=3, image_size=(30, 40), binary=True)
    cams = tc.Cameras.load(tmp_path / "d" / "cameras.json")
    assert len(cams) == 2 and cams.image_size == (30, 40)
    for name in cams.names:
        assert sorted(p.name for p in (tmp_path / "d" / name).iterdir()) == ["000000.png", "000001.png", "000002.png"]
    truth = [json.loads(line) for line in (tmp_path / "d" / "ground_truth.jsonl").read_text().splitlines()]
    assert [t["frame"] for t in truth] == ["000000", "000001", "000002"]
    assert len(truth[0]["state"]) == 26 and len(truth[0]["joints"]) == 26


@pytest.mark.parametrize("content,message", [
    ('{"cameras": ["cam0"', r"synth\.json: invalid JSON at line 1"),
    ("[]", r"synth\.json: expected a JSON object"),
    ('{"cameras": ["cam0", ".."]}', r"synth\.json: cameras: expected a list of camera folder names"),
    ('{"cameras": "cam0"}', r"synth\.json: cameras: expected a list of camera folder names"),
], ids=["invalid JSON", "not an object", "a parent folder", "not a list"])
def test_overwrite_refuses_a_broken_synth_json_and_deletes_nothing(tmp_path, content, message):
    hand = tc.HandModel.default()
    out = tmp_path / "d"
    synthesize(str(out), hand, "fist", num_cameras=1, num_frames=2, image_size=(30, 40), binary=True)
    (out / "synth.json").write_text(content)
    before = sorted(os.listdir(out)) + sorted(os.listdir(out / "cam0")) + sorted(os.listdir(tmp_path))
    with pytest.raises(DataError, match=message):
        synthesize(str(out), hand, "fist", num_cameras=1, num_frames=1, image_size=(30, 40), overwrite=True)
    assert sorted(os.listdir(out)) + sorted(os.listdir(out / "cam0")) + sorted(os.listdir(tmp_path)) == before


@pytest.mark.parametrize("change", [dict(num_cameras=0), dict(num_frames=0), dict(noise=-0.1),
                                    dict(noise=float("nan")), dict(gesture="juggle")],
                         ids=["no camera", "no frame", "negative noise", "NaN noise", "unknown gesture"])
def test_bad_arguments_are_torchconic_errors(tmp_path, change):
    args = {**dict(gesture="fist", num_cameras=1, num_frames=1, image_size=(30, 40)), **change}
    with pytest.raises(TorchconicError):
        synthesize(str(tmp_path / "d"), tc.HandModel.default(), **args)
    assert not (tmp_path / "d").exists()


def _turn_per_frame(hand, x):
    """Mean degrees of root rotation per frame of states ``x`` (F, D)."""
    rot = hand.bone_poses(x).rotations[:, 0]
    cos = ((rot[1:] * rot[:-1]).sum((-1, -2)) - 1) / 2
    return math.degrees(float(cos.clamp(-1, 1).acos().mean()))


def test_random_trajectory_speed_limits_and_seeding():
    hand = tc.HandModel.default()
    lower, upper = hand.joint_limits(torch.float64, "cpu")
    x = random_trajectory(hand, 30, 5.0, seed=4)
    assert x.shape == (30, 26) and x.dtype == torch.float64
    assert torch.equal(x, random_trajectory(hand, 30, 5.0, seed=4))
    assert not torch.equal(x, random_trajectory(hand, 30, 5.0, seed=5))
    assert ((x >= lower) & (x <= upper)).all()
    # the mean wrist turn is about the asked speed (its time scale is set at unit scale: not exact)
    assert 4.0 < _turn_per_frame(hand, x) < 6.0
    assert 8.0 < _turn_per_frame(hand, random_trajectory(hand, 30, 10.0, seed=4)) < 12.0
    assert random_trajectory(hand, 30, 5.0, seed=4, dtype=torch.float32).dtype == torch.float32


def test_free_fingers_interpenetrate_and_kept_apart_ones_do_not():
    hand = tc.HandModel.default()
    prior = Interpenetration(hand)
    root = hand.root_mask()
    lower, upper = hand.joint_limits(torch.float64, "cpu")
    free = random_trajectory(hand, 30, 5.0, seed=2)
    apart = random_trajectory(hand, 30, 5.0, seed=2, penetration_mm=1.0)
    assert prior.residuals(free).amax() > 10  # the free fingers pass through each other
    assert prior.residuals(apart).amax() <= 1.0 + 0.02  # the documented bound (kept_apart)
    assert torch.equal(apart[:, root], free[:, root])  # the root is not held back
    assert ((apart >= lower) & (apart <= upper)).all()
    # no finger entry moves faster than the free motion's fastest step in that entry
    assert ((apart[1:] - apart[:-1]).abs() <= (free[1:] - free[:-1]).abs().amax(0) + 1e-12).all()
    assert (apart - free)[:, ~root].abs().amax() > 0.1


def test_kept_apart_leaves_a_motion_without_contact_as_it_is():
    hand = tc.HandModel.default()
    prior = Interpenetration(hand)
    x = hand.rest_state(6, dtype=torch.float64)
    x[:, 6:] = torch.linspace(0, 0.015, 6, dtype=torch.float64)[:, None]  # a little bend, under 1 mm of contact
    x[:, :3] += torch.arange(6.0, dtype=torch.float64)[:, None]
    assert prior.residuals(x).amax() <= 1.0
    assert torch.allclose(kept_apart(hand, x, 1.0), x, rtol=0, atol=1e-12)
    single = hand.rest_state(1, dtype=torch.float64) + 0.01
    assert torch.allclose(kept_apart(hand, single, 1.0), single, rtol=0, atol=1e-12)


@pytest.mark.parametrize("change", [dict(num_frames=0), dict(wrist_deg=-1.0), dict(penetration_mm=-1.0),
                                    dict(penetration_mm=float("inf"))],
                         ids=["no frame", "negative speed", "negative penetration", "infinite penetration"])
def test_random_trajectory_bad_arguments(change):
    args = {**dict(num_frames=3, wrist_deg=5.0), **change}
    with pytest.raises(TorchconicError):
        random_trajectory(tc.HandModel.default(), **args)


def test_kept_apart_bad_arguments():
    hand = tc.HandModel.default()
    x = hand.rest_state(2, dtype=torch.float64)
    for bad in (dict(penetration_mm=-1.0), dict(penetration_mm=float("nan")), dict(max_halvings=-1)):
        with pytest.raises(TorchconicError, match="kept_apart"):
            kept_apart(hand, x, **bad)
