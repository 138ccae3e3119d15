"""Synthetic data: recovery trials and written sequences."""
import json
import math
import os

import pytest
import torch

import torchconic as tc
from torchconic.app.dataset import DataError
from torchconic.app.synth import recovery_trials, synthesize
from torchconic.cameras import demo_cameras
from torchconic.errors import TorchconicError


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
