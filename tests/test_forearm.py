"""torchconic.forearm: a forearm appended to a hand (two bones, one ellipsoid, two DOFs last)."""
import math

import pytest
import torch

from torchconic import HandModel, SilhouetteRenderer, TorchconicError
from torchconic.cameras import demo_cameras
from torchconic.forearm import FOREARM_LIMITS, with_forearm


@pytest.fixture(scope="module")
def hand():
    return HandModel.default()


@pytest.fixture(scope="module")
def arm(hand):
    return with_forearm(hand)


def _random_states(model, count, seed):
    """(count, D) states within the joint limits (unlimited entries: +-0.5), root position +-30 mm."""
    g = torch.Generator().manual_seed(seed)
    lower, upper = model.joint_limits(torch.float64)
    lower, upper = lower.clamp(-0.5, 0.5), upper.clamp(-0.5, 0.5)
    x = lower + (upper - lower) * torch.rand(count, model.num_dof, generator=g, dtype=torch.float64)
    x[:, :3] = model.rest_state(1, dtype=torch.float64)[:, :3] + 30 * (2 * torch.rand(count, 3, generator=g,
                                                                                     dtype=torch.float64) - 1)
    return x


def test_layout(hand, arm):
    assert arm.num_dof == hand.num_dof + 2
    assert arm.num_joints == hand.num_joints + 2
    assert arm.num_ellipsoids == hand.num_ellipsoids + 1
    assert arm.bone_names == hand.bone_names + ["forearm_mount", "forearm"]
    assert arm.dof_names == hand.dof_names + ["forearm.rx", "forearm.rz"]
    lower, upper = arm.joint_limits(torch.float64)
    expected = torch.tensor(FOREARM_LIMITS, dtype=torch.float64)
    torch.testing.assert_close(torch.stack([lower[-2:], upper[-2:]], 1), expected)
    # +-70 degrees of flexion and +-30 of deviation: a state entry is half the angle (eq. 5)
    assert math.degrees(2 * FOREARM_LIMITS[0][1]) == pytest.approx(70) and math.degrees(2 * FOREARM_LIMITS[1][1]) \
        == pytest.approx(30)
    assert arm.handedness == hand.handedness


def test_hand_is_a_prefix(hand, arm):
    """The plain hand's joints and ellipsoids come first, whatever the forearm's entries."""
    x = _random_states(arm, 8, seed=0)
    J, E, D = hand.num_joints, hand.num_ellipsoids, hand.num_dof
    torch.testing.assert_close(arm.joints(x)[:, :J], hand.joints(x[:, :D]), rtol=0, atol=1e-9)
    centers, shapes = arm.ellipsoids(x)
    plain_centers, plain_shapes = hand.ellipsoids(x[:, :D])
    torch.testing.assert_close(centers[:, :E], plain_centers, rtol=0, atol=1e-9)
    torch.testing.assert_close(shapes[:, :E], plain_shapes, rtol=0, atol=1e-9)


def test_forearm_geometry(hand, arm):
    """At rest the mount ends at the root and the elbow lies length_mm behind it, away from the fingers;
    forearm.rx > 0 tips the forearm to the palm's side (+z), forearm.rz > 0 to the thumb's (+x)."""
    x = arm.rest_state(1, dtype=torch.float64)
    joints = arm.joints(x)[0]
    root, mount, elbow = joints[0], joints[-2], joints[-1]
    torch.testing.assert_close(mount, root, rtol=0, atol=1e-9)
    fingers = hand.joints(x[:, :hand.num_dof])[0, 1:].mean(0) - root
    away = (elbow - root) / 250.0
    assert (elbow - root).norm().item() == pytest.approx(250.0)
    assert float(away @ fingers / fingers.norm()) < -0.99  # within 8 degrees of straight away
    for entry, axis in ((-2, 2), (-1, 0)):
        turned = x.clone()
        turned[0, entry] = 0.3
        moved = arm.joints(turned)[0, -1] - root
        # a rotation by 2 * 0.3 rad about the pivot: the elbow moves sin(0.6) * 250 mm along the axis
        assert moved[axis].item() == pytest.approx(250 * math.sin(0.6), abs=1e-6)
        torch.testing.assert_close(arm.joints(turned)[0, :-1], joints[:-1])  # the hand does not move


def test_round_trip(arm, tmp_path):
    path = tmp_path / "arm.json"
    arm.save(path)
    again = HandModel.from_file(path)
    assert again.to_dict() == arm.to_dict()
    x = _random_states(arm, 3, seed=1)
    torch.testing.assert_close(again.joints(x), arm.joints(x), rtol=0, atol=0)


def test_render_includes_forearm(hand, arm):
    cameras = demo_cameras(3, (120, 160))
    x = arm.rest_state(1)
    with torch.no_grad():
        with_arm = SilhouetteRenderer(arm, cameras)(x)[0] > 0
        plain = SilhouetteRenderer(hand, cameras)(x[:, :hand.num_dof])[0] > 0
    assert not (plain & ~with_arm).any()  # adding an ellipsoid only adds pixels
    # the forearm's middle (125 mm behind the wrist) is drawn in every view, and is not the hand's
    middle = cameras.project_points(arm.joints(x.double())[0, -1] * 0.5 + arm.joints(x.double())[0, 0] * 0.5)
    for c, (u, v) in enumerate(middle.round().long().tolist()):
        if 0 <= v < 120:
            assert with_arm[c, v, u] and not plain[c, v, u]
    assert (with_arm & ~plain).sum() > 0.2 * plain.sum()


def test_radii_and_length(hand):
    arm = with_forearm(hand, length_mm=200.0, radii_mm=(30.0, 20.0))
    radii = arm.ellipsoid_radii[-1].tolist()
    assert radii == pytest.approx([30.0, 0.5 * 1.1 * 200.0, 20.0])
    assert arm.lengths[-1].item() == 200.0


@pytest.mark.parametrize("kwargs", [dict(length_mm=0.0), dict(length_mm=float("nan")), dict(radii_mm=(1.0,)),
                                    dict(radii_mm=(1.0, -2.0))])
def test_bad_input(hand, kwargs):
    with pytest.raises(TorchconicError, match="with_forearm"):
        with_forearm(hand, **kwargs)


def test_no_second_forearm(arm):
    with pytest.raises(TorchconicError, match="forearm already"):
        with_forearm(arm)


def test_left_hand():
    left = HandModel.default(side="left")
    arm = with_forearm(left)
    x = arm.rest_state(1, dtype=torch.float64)
    assert arm.handedness == "left"
    torch.testing.assert_close(arm.joints(x)[0, -1], left.joints(x[:, :-2])[0, 0] - torch.tensor(
        [0.0, 250.0, 0.0], dtype=torch.float64), rtol=0, atol=1e-9)
