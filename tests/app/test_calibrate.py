"""calibrate_folder: a data folder in, a hand file out; frame choice and one-line errors."""
import json
import os
import shutil

import numpy as np
import pytest
import torch

import torchconic as tc
from torchconic.app.calibrate import (CalibrationError, _frame_request, calibrate_folder, calibrate_sequence,
                                      choose_frames, fit_shape, select_frames)
from torchconic.app.tracking import FrameFit
from torchconic.cameras import demo_cameras
from torchconic.app.dataset import write_image
from torchconic.app.synth import synthesize
from torchconic.calibration import CalibrationOptions


@pytest.fixture(scope="module")
def bigger_hand():
    """The default hand 6% larger (a new user's hand, as far as a short test can tell)."""
    spec = tc.HandModel.default().to_dict()
    for bone in spec["bones"]:
        bone["length"] *= 1.06
    for ell in spec["ellipsoids"]:
        ell["radii"] = [r * 1.06 for r in ell["radii"]]
        ell["translation"] = [t * 1.06 for t in ell["translation"]]
    return tc.HandModel(spec)


@pytest.fixture(scope="module")
def folder(tmp_path_factory, bigger_hand):
    root = str(tmp_path_factory.mktemp("calibrate") / "data")
    synthesize(root, bigger_hand, "fist", 3, 5, (90, 120), binary=True, seed=1)
    # The first frame's start (as a user's init.json): the tracker's global search is not under test here.
    with open(os.path.join(root, "ground_truth.jsonl")) as f:
        first = json.loads(f.readline())["state"]
    with open(os.path.join(root, "init.json"), "w") as f:
        json.dump({"state": first}, f)
    return root


@pytest.fixture(scope="module")
def calibrated(folder, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("hand") / "sub" / "hand.json")
    calls = []
    summary = calibrate_folder(folder, out, frames=4, progress=lambda done, total: calls.append((done, total)),
                               options=CalibrationOptions(iterations=10))
    return out, summary, calls


def test_calibrate_folder_writes_a_hand_file(calibrated, bigger_hand):
    out, summary, calls = calibrated
    hand = tc.HandModel.from_file(out)  # an ordinary hand file, in a folder it created
    default = tc.HandModel.default()
    assert hand.bone_names == default.bone_names and hand.ellipsoid_bone.tolist() == default.ellipsoid_bone.tolist()
    assert len(summary["frames"]) == 4 and summary["hand"] == out
    assert "\n" not in summary["message"] and "4 frames" in summary["message"]
    # 120x90 pixels (about 3.5 mm at the hand): the 6% (about 11 mm over the hand's length) shows.
    assert 1.02 < summary["scale"] < 1.10
    assert summary["iou_after"] > summary["iou_before"]
    assert calls[-1][0] == calls[-1][1] and [c[0] for c in calls] == sorted(c[0] for c in calls)


def test_frame_requests():
    names = ["000000", "000001", "000002", "000003"]
    assert _frame_request(None, names, "DATA") == 10
    assert _frame_request("12", names, "DATA") == 12 and _frame_request(5, names, "DATA") == 5
    assert _frame_request("000001, 000003,000000", names, "DATA") == ["000001", "000003", "000000"]
    assert _frame_request(["000002", "000001", "000002", "000003"], names, "DATA") == ["000002", "000001", "000003"]
    assert _frame_request(["7"], names, "DATA") == 7  # the words of `--frames 7`
    assert _frame_request(["000001,000002", "000003"], names, "DATA") == ["000001", "000002", "000003"]
    with pytest.raises(CalibrationError, match="at least 3 different frames"):
        _frame_request("000001,000001,000002", names, "DATA")
    with pytest.raises(CalibrationError, match="expected a count or a list"):
        _frame_request(2.5, names, "DATA")


def test_choose_frames_spreads_over_the_poses():
    states = torch.zeros(6, 5, dtype=torch.float64)
    states[:, 3] = torch.tensor([0.0, 0.1, 0.2, 0.5, 0.9, 1.0])
    states[:, 0] = torch.arange(6) * 100.0  # the root position does not count
    assert choose_frames(states, 3, first=0) == [0, 3, 5]
    assert choose_frames(states, 10) == list(range(6))


def _one_line(err):
    message = str(err.value)
    assert "\n" not in message and isinstance(err.value, tc.TorchconicError)
    return message


def test_bad_input(folder, tmp_path):
    with pytest.raises(CalibrationError, match="is a folder") as err:
        calibrate_folder(folder, str(tmp_path))
    _one_line(err)
    spec = tc.HandModel.default().to_dict()
    spec["bones"][-1]["name"] = "tip_little"
    for ell in spec["ellipsoids"]:
        ell["bone"] = "tip_little" if ell["bone"] == "distal_little" else ell["bone"]
    spec.pop("dof")
    other = tmp_path / "other.json"
    tc.HandModel(spec).save(other)
    with pytest.raises(CalibrationError, match="other.json: its bones differ") as err:
        calibrate_folder(folder, str(tmp_path / "hand.json"), base_hand_file=str(other))
    _one_line(err)
    with pytest.raises(CalibrationError, match="at least 3"):
        calibrate_folder(folder, str(tmp_path / "hand.json"), frames=2)
    with pytest.raises(CalibrationError, match="no frame named 'nope'"):
        calibrate_folder(folder, str(tmp_path / "hand.json"), frames=["000001", "000002", "nope"])


def _emptied(folder, target, frames):
    """A copy of ``folder`` whose ``frames`` (indices) show nothing in any camera."""
    shutil.copytree(folder, target)
    cameras = tc.Cameras.load(os.path.join(target, "cameras.json"))
    for name in cameras.names:
        for f in frames:
            write_image(os.path.join(target, name, f"{f:06d}.png"), np.zeros((90, 120), np.uint8))
    return str(target)


def test_empty_and_too_few_frames(folder, tmp_path):
    empty = _emptied(folder, tmp_path / "empty", range(5))
    with pytest.raises(CalibrationError, match="every frame has an empty silhouette") as err:
        calibrate_folder(empty, str(tmp_path / "hand.json"))
    _one_line(err)
    few = _emptied(folder, tmp_path / "few", [0, 1, 2])
    with pytest.raises(CalibrationError, match="only 2 frames have a silhouette in every camera") as err:
        calibrate_folder(few, str(tmp_path / "hand.json"))
    _one_line(err)
    with pytest.raises(CalibrationError, match="every chosen frame has an empty silhouette"):
        calibrate_folder(few, str(tmp_path / "hand.json"), frames=["000000", "000001", "000002"])
    assert not os.path.exists(tmp_path / "hand.json")


def _fit(state, iou, tracked=True):
    return FrameFit(torch.as_tensor(state, dtype=torch.float64)[None], 0.0, 1, True, tracked, iou=iou)


def test_select_frames_keeps_well_fitted_frames_apart():
    # Frames tracked with an IoU under MIN_IOU in some camera are left out while enough others pass;
    # the start is the best-fitting frame, then farthest-point sampling on the joint angles.
    angles = [0.0, 0.1, 0.2, 0.5, 0.9, 1.0]
    fits = [_fit([0, 0, 0, a, 0], (0.9, 0.8)) for a in angles]
    fits[5] = _fit([0, 0, 0, 1.0, 0], (0.9, 0.5))  # lost in camera 2
    fits[2] = _fit([0, 0, 0, 0.2, 0], (0.95, 0.95))  # the best
    assert select_frames(fits, 3) == [2, 3, 4]  # from 0.2: 0.9 (1.0 is lost), then 0.5
    assert 5 in select_frames(fits, 6)  # too few pass: the others fill up to the count
    fits[1] = _fit([0, 0, 0, 0.1, 0], (1.0, 1.0), tracked=False)
    assert 1 not in select_frames(fits, 6)
    with pytest.raises(CalibrationError, match="only 2 frames"):
        select_frames([fits[0], fits[1], fits[2]], 3)


def test_calibrate_sequence_in_memory_matches_the_folder(folder, calibrated, bigger_hand):
    # The same steps on silhouettes in memory (what scripts/reproduce_paper.py --calibrate runs).
    _, summary, _ = calibrated
    from torchconic.app.dataset import Dataset
    ds = Dataset.open(folder)
    targets = torch.stack([torch.as_tensor(ds.silhouettes(k)[0], dtype=torch.float64) for k in range(len(ds))])
    out = calibrate_sequence(tc.HandModel.default(), ds.cameras, targets, frames=4, binary=True,
                             init=ds.init_state(tc.HandModel.default(), torch.float32),
                             options=CalibrationOptions(iterations=2))
    assert [ds.frames[k] for k in out["frames"]] == summary["frames"]
    assert out["result"].iterations == 2 and out["result"].states.shape == (4, tc.HandModel.default().num_dof)
    assert out["result"].scale != 1.0 and out["result"].cost < out["result"].initial_cost
    assert len(out["fits"]) == len(ds) and out["tracking_seconds"] > 0
    with pytest.raises(CalibrationError, match="its bones differ|bones differ"):
        spec = tc.HandModel.default().to_dict()
        spec["bones"][-1]["name"] = "tip_little"
        for ell in spec["ellipsoids"]:
            ell["bone"] = "tip_little" if ell["bone"] == "distal_little" else ell["bone"]
        spec.pop("dof")
        calibrate_sequence(tc.HandModel(spec), ds.cameras, targets, frames=4)


def test_fit_shape_profile():
    # Binary masks: the unbiased flat-top profile; alpha images: the model's own field (a different cost).
    hand = tc.HandModel.default()
    cams = demo_cameras(2, (30, 40))
    x = hand.rest_state(3, dtype=torch.float64)
    with torch.no_grad():
        alpha = tc.SilhouetteRenderer(hand, cams)(x)
    options = CalibrationOptions(iterations=0)
    binary, soft = fit_shape(hand, cams, (alpha > 0).double(), x, True, options), fit_shape(
        hand, cams, (alpha > 0).double(), x, False, options)
    assert binary.initial_cost != pytest.approx(soft.initial_cost)
    assert soft.initial_cost == pytest.approx(float(((alpha > 0).double() - alpha).pow(2).sum()), rel=1e-6)


def test_overlay_panels(folder, tmp_path):
    # scripts/calibration.py --overlays: the frame's silhouettes with a fit drawn over them, every camera.
    import importlib.util
    path = os.path.join(os.path.dirname(__file__), "..", "..", "scripts", "calibration.py")
    spec = importlib.util.spec_from_file_location("calibration_script", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    from torchconic.app.dataset import Dataset
    ds = Dataset.open(folder)
    with open(os.path.join(folder, "ground_truth.jsonl")) as f:
        state = json.loads(f.readline())["state"]
    panel = script.overlay_panel(ds, 0, tc.HandModel.default(), state, "default hand")
    H, W = ds.cameras.height, ds.cameras.width
    assert panel.shape == (2 * H, 2 * W, 3) and panel.dtype == np.uint8  # 3 cameras and a blank tile
    assert panel[:H, :W].std() > 0 and not panel[H:, W:].any()
    green = (panel[..., 1] > 150) & (panel[..., 0] < 100) & (panel[..., 2] < 100)  # the outline
    assert green[:H, :W].sum() > 20


def test_select_frames_names_its_source_when_nothing_was_tracked():
    """No tracked frame at all (calibrate_sequence on empty silhouettes, calibrate_folder): one line naming
    the source; some but too few: how many."""
    x = tc.HandModel.default().rest_state(1)
    untracked = [FrameFit(x, 0.0, 0, False, False, empty=(0,), starts=0)] * 6
    with pytest.raises(CalibrationError, match="^my data: every frame has an empty silhouette"):
        select_frames(untracked, 4, "my data")
    some = untracked[:4] + [FrameFit(x, 1.0, 3, True, True, iou=(0.9, 0.9))] * 2
    with pytest.raises(CalibrationError, match="^the sequence: only 2 frames"):
        select_frames(some, 4)
