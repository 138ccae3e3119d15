import copy

import pytest
import torch

import torchconic as tc
from torchconic.app.gestures import GESTURES, gesture_names, gesture_states


@pytest.fixture(scope="module")
def hand():
    return tc.HandModel.default()


def _tip(hand, x, bone):
    return hand.joints(x)[:, 1 + hand.bone_names.index(bone)]


@pytest.mark.parametrize("name", gesture_names())
def test_every_gesture_starts_at_rest_and_is_smooth(hand, name):
    x = gesture_states(hand, name, 30)
    assert x.shape == (30, hand.num_dof) and x.dtype == torch.float64
    assert torch.isfinite(x).all()
    assert torch.equal(x[0], hand.rest_state(1, dtype=torch.float64)[0])
    steps = (x[1:] - x[:-1]).abs().amax(-1)
    assert steps.max() < 0.06, "no entry jumps by more than ~7 degrees between frames of 30"
    assert steps.max() > 0, "the gesture moves"


def test_the_paper_gestures_are_there():
    assert {"fist", "spread", "wave", "pinch"} <= set(gesture_names())


def test_fist_curls_every_finger_towards_the_palm(hand):
    x = gesture_states(hand, "fist", 5)
    wrist = hand.joints(x)[:, 0]
    for finger in ("index", "middle", "ring", "little"):
        reach = (_tip(hand, x, f"distal_{finger}") - wrist).norm(dim=-1)
        assert (reach[1:] < reach[:-1]).all() and reach[-1] < 0.6 * reach[0], finger


def test_pinch_brings_thumb_and_index_tips_together(hand):
    x = gesture_states(hand, "pinch", 3)
    gap = (_tip(hand, x, "distal_thumb") - _tip(hand, x, "distal_index")).norm(dim=-1)
    assert gap[0] > 50 and abs(gap[-1].item() - 14.0) < 1.0


def test_wave_and_rotate_swing_the_wrist_and_come_back(hand):
    rz, ry = hand.dof_names.index("wrist.rz"), hand.dof_names.index("wrist.ry")
    wave, rotate = gesture_states(hand, "wave", 9), gesture_states(hand, "rotate", 9)
    assert wave[2, rz].item() == pytest.approx(0.25) and wave[6, rz].item() == pytest.approx(-0.25)
    assert rotate[4, ry].item() == pytest.approx(0.4)
    for x in (wave, rotate):
        assert torch.allclose(x[-1], x[0], atol=1e-12)


def test_single_frame_is_the_rest_pose(hand):
    assert torch.equal(gesture_states(hand, "fist", 1), hand.rest_state(1, dtype=torch.float64))


def test_bad_input(hand):
    with pytest.raises(tc.TorchconicError, match="unknown gesture 'clap'"):
        gesture_states(hand, "clap", 5)
    with pytest.raises(tc.TorchconicError, match="at least one frame"):
        gesture_states(hand, "fist", 0)
    spec = copy.deepcopy(hand.to_dict())
    for bone in spec["bones"]:
        bone["name"] = "b_" + bone["name"]
        bone["parent"] = None if bone["parent"] is None else "b_" + bone["parent"]
    for ellipsoid in spec["ellipsoids"]:
        ellipsoid["bone"] = "b_" + ellipsoid["bone"]
    del spec["dof"]
    with pytest.raises(tc.TorchconicError, match="none of its state entries"):
        gesture_states(tc.HandModel(spec), "fist", 5)


def test_gesture_tables_name_real_state_entries(hand):
    for name, keys in GESTURES.items():
        for _, pose in keys:
            assert set(pose) <= set(hand.dof_names), name


@pytest.mark.parametrize("name", gesture_names())
def test_gestures_stay_within_the_joint_limits(hand, name):
    lower, upper = hand.joint_limits(torch.float64)
    x = gesture_states(hand, name, 40)
    assert ((x >= lower) & (x <= upper)).all()


@pytest.mark.parametrize("name", gesture_names())
def test_a_left_hand_makes_the_mirror_image_of_the_gesture(name):
    right, left = tc.HandModel.default(), tc.HandModel.default(side="left")
    x_right = gesture_states(right, name, 5)
    x_left = gesture_states(left, name, 5)
    mirror = torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(left.joints(x_left), right.joints(x_right) * mirror, rtol=0, atol=1e-9)
