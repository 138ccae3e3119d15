import copy
import json
import math
from importlib import resources

import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from torch.func import jacfwd, vmap

from torchconic.check import ShapeError
from torchconic.ellipsoids import ellipsoid_dual_quadric
from torchconic.hand import HandFileError, HandModel

F64 = torch.float64


def tol(dtype):
    return {"atol": 1e-4, "rtol": 1e-5} if dtype == torch.float32 else {"atol": 1e-10, "rtol": 1e-10}


@pytest.fixture(scope="module")
def hand():
    return HandModel.default()


@pytest.fixture(scope="module")
def spec():
    """The default hand file, parsed."""
    return json.loads(resources.files("torchconic").joinpath("data/default_hand.json").read_text())


def random_state(hand, batch=2, seed=0, scale=0.4, dtype=F64, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    x = hand.rest_state(batch, dtype=F64)
    x = x + torch.cat([torch.randn(batch, 3, generator=g, dtype=F64) * 20,
                       torch.randn(batch, hand.num_dof - 3, generator=g, dtype=F64) * scale], dim=1)
    return x.to(device=device, dtype=dtype)


def write(tmp_path, data, name="hand.json"):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


# --------------------------------------------------------------- the default
def test_default_sizes(hand, spec):
    assert hand.num_bones == 25
    assert hand.num_dof == 26
    assert hand.num_ellipsoids == len(spec["ellipsoids"])
    assert hand.num_joints == 26
    assert len(hand.dof_names) == 26
    assert hand.dof_names[:6] == ["position_x", "position_y", "position_z", "wrist.rx", "wrist.ry", "wrist.rz"]
    assert len(set(hand.dof_names)) == 26
    assert hand.bone_names == [b["name"] for b in spec["bones"]]


def test_dof_names_match_file(hand, spec):
    assert hand.dof_names == spec["dof"]


def test_bone_groups_and_mobility_as_paper(hand):
    names = hand.bone_names
    groups = {p: [n for n in names if n.startswith(p)] for p in ("carpal_", "metacarpal_", "proximal_",
                                                                     "intermediate_", "distal_")}
    assert len(groups["carpal_"]) == 4
    assert len(groups["metacarpal_"]) == 5
    assert len(groups["proximal_"]) + len(groups["intermediate_"]) + len(groups["distal_"]) == 15
    assert all(len(groups[p]) == 5 for p in ("proximal_", "intermediate_", "distal_"))
    assert hand.parents[0] == -1 and (hand.parents[1:] >= 0).all()
    expected = {"carpal_": [0, 0, 0], "metacarpal_": [0, 0, 0], "proximal_": [1, 0, 1],
                "intermediate_": [1, 0, 0], "distal_": [1, 0, 0]}
    mob = hand.mobility.int().tolist()
    assert mob[0] == [1, 1, 1]
    for prefix, want in expected.items():
        for n in groups[prefix]:
            assert mob[names.index(n)] == want, n


def test_extra_repr(hand):
    assert "bones=25" in repr(hand) and "dof=26" in repr(hand)


# ------------------------------------------------------------------ rest state
@pytest.mark.parametrize("batch", [1, 3])
def test_rest_state(hand, batch, device, dtype):
    x = hand.rest_state(batch, dtype=dtype, device=device)
    assert x.shape == (batch, 26) and x.dtype == dtype and x.device.type == device.type
    torch.testing.assert_close(x[:, :3], hand.rest_position.to(device=device, dtype=dtype).expand(batch, 3))
    full = hand.full_rotations(x)
    torch.testing.assert_close(full, hand.rest_rotations.to(device=device, dtype=dtype).expand(batch, 25, 3))


def test_rest_state_is_writable_per_row(hand):
    x = hand.rest_state(2)
    x[0, 0] = 5.0  # a fresh tensor, not an expanded view
    assert x[1, 0] == hand.rest_position[0]


def test_rest_state_default_dtype(hand):
    assert hand.rest_state().dtype == torch.get_default_dtype()


def _reference_rest_joints(spec):
    """Rest joints straight from the file, with kornia's rotations (angle 2|x|, eq. 5) and eqs (8)-(9)."""
    names = [b["name"] for b in spec["bones"]]
    e2 = torch.tensor([0.0, 1.0, 0.0], dtype=F64)
    glob, tips = [], []
    for bone in spec["bones"]:
        local = axis_angle_to_rotation_matrix(2 * torch.tensor(bone["rest_rotation"], dtype=F64))
        if bone["parent"] is None:
            R, start = local, torch.tensor(spec["rest_position"], dtype=F64)
        else:
            p = names.index(bone["parent"])
            R, start = glob[p] @ local, tips[p]
        glob.append(R)
        tips.append(start + bone["length"] * (R @ e2))
    return torch.stack([torch.tensor(spec["rest_position"], dtype=F64)] + tips)


def test_rest_joints_equal_file_geometry(hand, spec):
    J = hand.joints(hand.rest_state(1, dtype=F64))[0]
    torch.testing.assert_close(J[0], torch.tensor(spec["rest_position"], dtype=F64), atol=0, rtol=0)
    for b, bone in enumerate(spec["bones"]):
        start = J[0] if bone["parent"] is None else J[1 + hand.bone_names.index(bone["parent"])]
        torch.testing.assert_close((J[1 + b] - start).norm(), torch.tensor(bone["length"], dtype=F64))
    torch.testing.assert_close(J, _reference_rest_joints(spec), atol=1e-10, rtol=0)


# -------------------------------------------------------------- full rotations
def test_full_rotations_keeps_fixed_and_places_mobile(hand, device, dtype):
    hand = copy.deepcopy(hand).to(device)
    x = hand.rest_state(2, dtype=dtype, device=device)
    values = torch.arange(1, 24, dtype=dtype, device=device) / 100  # distinct, non-zero
    x[:, 3:] = values
    x[1, 3:] = -values
    full = hand.full_rotations(x)
    assert full.shape == (2, 25, 3) and full.dtype == dtype
    rest = hand.rest_rotations.to(dtype)
    k = 0
    for b in range(25):
        for i in range(3):
            if hand.mobility[b, i]:
                assert full[0, b, i] == values[k] and full[1, b, i] == -values[k], (b, i)
                assert hand.dof_names[3 + k] == f"{hand.bone_names[b]}.r{'xyz'[i]}"
                k += 1
            else:
                assert full[0, b, i] == rest[b, i] and full[1, b, i] == rest[b, i], (b, i)
    assert k == 23


# --------------------------------------------------------------------- joints
def test_joints_shape_and_root(hand, device, dtype):
    hand = copy.deepcopy(hand).to(device)
    x = random_state(hand, batch=3, seed=1, dtype=dtype, device=device)
    J = hand.joints(x)
    assert J.shape == (3, 26, 3) and J.dtype == dtype and J.device.type == device.type
    assert torch.equal(J[:, 0], x[:, :3])


def test_root_position_translates_everything(hand):
    x = random_state(hand, batch=2, seed=2)
    shift = torch.tensor([[10.0, -20.0, 35.0], [-3.0, 0.5, 7.0]], dtype=F64)
    y = x.clone()
    y[:, :3] += shift
    torch.testing.assert_close(hand.joints(y), hand.joints(x) + shift[:, None], atol=1e-10, rtol=0)
    (c0, s0), (c1, s1) = hand.ellipsoids(x), hand.ellipsoids(y)
    torch.testing.assert_close(c1, c0 + shift[:, None], atol=1e-10, rtol=0)
    torch.testing.assert_close(s1, s0, atol=0, rtol=0)


@pytest.mark.parametrize("finger", ["thumb", "index", "middle", "ring", "little"])
def test_proximal_flexion_moves_only_that_finger(hand, finger):
    x = random_state(hand, batch=1, seed=3, scale=0.2)
    y = x.clone()
    y[0, hand.dof_names.index(f"proximal_{finger}.rx")] += 0.3
    moved = (hand.joints(y) - hand.joints(x)).norm(dim=-1)[0]  # (26,)
    finger_joints = {1 + hand.bone_names.index(f"{p}_{finger}") for p in ("proximal", "intermediate", "distal")}
    for j in range(26):
        if j in finger_joints:
            assert moved[j] > 1.0, (j, moved[j])
        else:
            assert moved[j] == 0, (j, moved[j])


def test_wrist_rotation_moves_all_but_root(hand):
    x = hand.rest_state(1, dtype=F64)
    y = x.clone()
    y[0, 5] = 0.2  # wrist.rz
    moved = (hand.joints(y) - hand.joints(x)).norm(dim=-1)[0]
    assert moved[0] == 0 and (moved[1:] > 1.0).all()
    # a rotation about the root position keeps every distance to it
    J0, J1 = hand.joints(x)[0], hand.joints(y)[0]
    torch.testing.assert_close((J1 - J1[0]).norm(dim=-1), (J0 - J0[0]).norm(dim=-1))


# ----------------------------------------------------------------- ellipsoids
def test_ellipsoids_shapes(hand, device, dtype):
    hand = copy.deepcopy(hand).to(device)
    x = random_state(hand, batch=2, seed=4, dtype=dtype, device=device)
    c, S = hand.ellipsoids(x)
    E = hand.num_ellipsoids
    assert c.shape == (2, E, 3) and S.shape == (2, E, 3, 3)
    assert c.dtype == dtype and S.dtype == dtype
    eig = torch.linalg.eigvalsh(S.double())
    r2 = (hand.ellipsoid_radii.to(device) ** 2).sort(dim=-1).values
    torch.testing.assert_close(eig, r2.expand_as(eig), atol=1e-2 if dtype == torch.float32 else 1e-9, rtol=1e-5)


def test_dual_quadrics_equal_composition(hand, device, dtype):
    hand = copy.deepcopy(hand).to(device)
    x = random_state(hand, batch=2, seed=5, dtype=dtype, device=device)
    Q = hand.dual_quadrics(x)
    assert Q.shape == (2, hand.num_ellipsoids, 4, 4) and Q.dtype == dtype
    centers, shapes = hand.ellipsoids(x)
    torch.testing.assert_close(Q, ellipsoid_dual_quadric(centers, shape=shapes), atol=0, rtol=0)
    assert (Q[..., 3, 3] == -1).all()


def test_float32_agrees_with_float64(hand):
    for seed in range(3):
        x = random_state(hand, batch=4, seed=seed)
        J64 = hand.joints(x)
        J32 = hand.joints(x.float())
        assert J32.dtype == torch.float32
        torch.testing.assert_close(J32.double(), J64, atol=1e-4, rtol=0)
        c64, _ = hand.ellipsoids(x)
        c32, _ = hand.ellipsoids(x.float())
        torch.testing.assert_close(c32.double(), c64, atol=1e-4, rtol=0)


# ------------------------------------------------------------------ tangents
def _single(fn):
    """fn on a batch of one, as a function of a single state, for jacfwd."""
    return lambda x1: tuple(fn(x1[None]))


@pytest.mark.parametrize("pose", ["rest", "random"])
def test_bone_poses_tangents_equal_jacfwd(hand, pose):
    x = hand.rest_state(2, dtype=F64) if pose == "rest" else random_state(hand, batch=2, seed=6)
    poses, d = hand.bone_pose_tangents(x)
    plain = hand.bone_poses(x)
    for a, b in zip(poses, plain):  # level-wise (with tangents) and whole-chain kinematics
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    assert d.rotations.shape == (2, 25, 26, 3, 3)
    assert d.centers.shape == (2, 25, 26, 3) and d.tips.shape == (2, 25, 26, 3)
    J_rot, J_cen, J_tip = vmap(jacfwd(_single(hand.bone_poses)))(x)  # (B, 1, NB, ..., D)
    torch.testing.assert_close(d.rotations, J_rot[:, 0].permute(0, 1, 4, 2, 3), atol=1e-12, rtol=0)
    torch.testing.assert_close(d.centers, J_cen[:, 0].permute(0, 1, 3, 2), atol=1e-10, rtol=0)
    torch.testing.assert_close(d.tips, J_tip[:, 0].permute(0, 1, 3, 2), atol=1e-10, rtol=0)


@pytest.mark.parametrize("pose", ["rest", "random"])
def test_ellipsoids_tangents_equal_jacfwd(hand, pose):
    x = hand.rest_state(2, dtype=F64) if pose == "rest" else random_state(hand, batch=2, seed=7)
    c, S, dc, dS = hand.ellipsoid_tangents(x)
    c0, S0 = hand.ellipsoids(x)
    torch.testing.assert_close(c, c0, atol=1e-12, rtol=0)  # whole-chain vs level-wise kinematics
    torch.testing.assert_close(S, S0, atol=1e-10, rtol=0)
    E = hand.num_ellipsoids
    assert dc.shape == (2, E, 26, 3) and dS.shape == (2, E, 26, 3, 3)
    Jc, JS = vmap(jacfwd(_single(hand.ellipsoids)))(x)
    torch.testing.assert_close(dc, Jc[:, 0].permute(0, 1, 3, 2), atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(dS, JS[:, 0].permute(0, 1, 4, 2, 3), atol=1e-9, rtol=1e-10)


def test_position_tangents_are_unit(hand):
    x = random_state(hand, batch=1, seed=8)
    _, d = hand.bone_pose_tangents(x)
    eye = torch.eye(3, dtype=F64)
    torch.testing.assert_close(d.centers[0, :, :3], eye.expand(25, 3, 3), atol=0, rtol=0)
    assert (d.rotations[0, :, :3] == 0).all()


def test_tangents_float32(hand):
    x = random_state(hand, batch=1, seed=9)
    _, _, dc64, dS64 = hand.ellipsoid_tangents(x)
    _, _, dc32, dS32 = hand.ellipsoid_tangents(x.float())
    assert dc32.dtype == torch.float32
    torch.testing.assert_close(dc32.double(), dc64, atol=1e-3, rtol=1e-4)
    torch.testing.assert_close(dS32.double(), dS64, atol=1e-2, rtol=1e-4)


# --------------------------------------------------------- functorch / autograd
def test_jacfwd_of_joints(hand):
    x = random_state(hand, batch=1, seed=10)
    J = jacfwd(hand.joints)(x)
    assert J.shape == (1, 26, 3, 1, 26) and torch.isfinite(J).all()
    # the root joint is x[:, :3]
    torch.testing.assert_close(J[0, 0, :, 0], torch.eye(3, 26, dtype=F64), atol=0, rtol=0)


def test_vmap_over_extra_batch(hand):
    x = random_state(hand, batch=6, seed=11).reshape(3, 2, 26)
    J = vmap(hand.joints)(x)
    torch.testing.assert_close(J, hand.joints(x.reshape(6, 26)).reshape(3, 2, 26, 3), atol=1e-12, rtol=0)
    Q = vmap(hand.dual_quadrics)(x)
    torch.testing.assert_close(Q, hand.dual_quadrics(x.reshape(6, 26)).reshape(Q.shape), atol=1e-9, rtol=0)


@pytest.mark.parametrize("pose", ["rest", "random"])
def test_autograd_gradients_finite(hand, pose, dtype):
    x = hand.rest_state(2, dtype=dtype) if pose == "rest" else random_state(hand, batch=2, seed=12, dtype=dtype)
    x.requires_grad_(True)
    loss = hand.joints(x).square().sum() + hand.dual_quadrics(x).sum()
    (g,) = torch.autograd.grad(loss, x)
    assert g.shape == x.shape and torch.isfinite(g).all()
    assert (g[:, 3:] != 0).any()


def test_autograd_equals_tangents_at_rest(hand):
    x = hand.rest_state(1, dtype=F64).requires_grad_(True)
    w = torch.randn(1, hand.num_ellipsoids, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    (g,) = torch.autograd.grad((hand.ellipsoids(x)[0] * w).sum(), x)
    _, _, dc, _ = hand.ellipsoid_tangents(x.detach())
    torch.testing.assert_close(g, torch.einsum("bedk,bek->bd", dc, w), atol=1e-10, rtol=0)


# --------------------------------------------------------------- state shapes
@pytest.mark.parametrize("shape", [(26,), (2, 25), (2, 27), (2, 26, 1), (1, 2, 26)])
def test_wrong_state_shape_raises(hand, shape):
    x = torch.zeros(shape, dtype=F64)
    for fn in (hand.full_rotations, hand.joints, hand.bone_poses, hand.ellipsoids, hand.dual_quadrics):
        with pytest.raises(ShapeError, match="state"):
            fn(x)


def test_non_tensor_state_raises(hand):
    with pytest.raises(ShapeError, match="state"):
        hand.joints([[0.0] * 26])


# --------------------------------------------------------------------- files
def test_save_from_file_round_trip(hand, tmp_path):
    path = tmp_path / "saved.json"
    hand.save(path)
    back = HandModel.from_file(path)
    assert back.dof_names == hand.dof_names
    assert back.bone_names == hand.bone_names
    a, b = hand.state_dict(), back.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k
    x = random_state(hand, batch=2, seed=13)
    assert torch.equal(back.joints(x), hand.joints(x))
    # saving the reloaded hand gives the same file
    path2 = tmp_path / "saved2.json"
    back.save(path2)
    assert json.loads(path.read_text()) == json.loads(path2.read_text())


def test_default_file_loads_via_from_file(hand):
    path = resources.files("torchconic").joinpath("data/default_hand.json")
    other = HandModel.from_file(str(path))
    for k, v in hand.state_dict().items():
        assert torch.equal(v, other.state_dict()[k]), k


def test_user_hand_with_longer_bone(hand, spec, tmp_path):
    data = copy.deepcopy(spec)
    b = [bone["name"] for bone in data["bones"]].index("proximal_index")
    data["bones"][b]["length"] += 10.0
    user = HandModel.from_file(write(tmp_path, data, "my_hand.json"))
    assert user.lengths[b] == hand.lengths[b] + 10.0
    x = random_state(hand, batch=1, seed=14, scale=0.2)
    J0, J1 = hand.joints(x)[0], user.joints(x)[0]
    moved = {1 + hand.bone_names.index(n) for n in ("proximal_index", "intermediate_index", "distal_index")}
    # the finger beyond the proximal bone is shifted by 10 mm along the proximal bone
    direction = hand.bone_poses(x).rotations[0, b, :, 1]
    for j in range(26):
        expected = J0[j] + 10.0 * direction if j in moved else J0[j]
        torch.testing.assert_close(J1[j], expected, atol=1e-10, rtol=0)
    torch.testing.assert_close((J1[1 + b] - J1[1 + user.parents[b]]).norm(), user.lengths[b])


def _set(path_keys, value):
    def edit(data):
        node = data
        for k in path_keys[:-1]:
            node = node[k]
        node[path_keys[-1]] = value
        return data
    return edit


def _delete(path_keys):
    def edit(data):
        node = data
        for k in path_keys[:-1]:
            node = node[k]
        del node[path_keys[-1]]
        return data
    return edit


def _second_root(data):
    data["bones"][5]["parent"] = None
    return data


def _duplicate_name(data):
    data["bones"][6]["name"] = data["bones"][2]["name"]
    return data


def _parent_after_child(data):
    # metacarpal_index (6) now hangs from proximal_index, which is listed after it
    data["bones"][6]["parent"] = "proximal_index"
    return data


def _first_length_as(literal):
    """The file's text with the first bone's length written as ``literal`` (not valid as a number)."""
    def edit(data):
        data = copy.deepcopy(data)
        data["bones"][0]["length"] = "@length@"
        return json.dumps(data).replace('"@length@"', literal, 1)
    return edit


_nan_literal = _first_length_as("NaN")
_infinity_literal = _first_length_as("1e400")
_huge_integer = _first_length_as("1" + "0" * 400)  # valid JSON: an integer too large for a float


BAD_EDITS = {
    "missing_bones": (_delete(["bones"]), "bones"),
    "bones_not_list": (_set(["bones"], {"a": 1}), "bones"),
    "bones_empty": (_set(["bones"], []), "bones"),
    "bone_not_object": (_set(["bones", 2], 5), "bones[2]"),
    "bone_missing_length": (_delete(["bones", 3, "length"]), "bones[3].length"),
    "bone_missing_name": (_delete(["bones", 3, "name"]), "bones[3].name"),
    "bone_missing_parent": (_delete(["bones", 3, "parent"]), "bones[3].parent"),
    "bone_missing_mobility": (_delete(["bones", 3, "mobility"]), "bones[3].mobility"),
    "negative_length": (_set(["bones", 4, "length"], -2.0), "bones[4].length"),
    "zero_length": (_set(["bones", 4, "length"], 0), "bones[4].length"),
    "length_as_string": (_set(["bones", 4, "length"], "30"), "bones[4].length"),
    "nan_as_string": (_set(["bones", 4, "length"], "NaN"), "bones[4].length"),
    "nan_literal": (_nan_literal, "bones[0].length"),
    "infinity_literal": (_infinity_literal, "bones[0].length"),
    "huge_integer_length": (_huge_integer, "bones[0].length"),
    "length_bool": (_set(["bones", 4, "length"], True), "bones[4].length"),
    "bad_mobility_value": (_set(["bones", 10, "mobility"], [1, 2, 0]), "bones[10].mobility"),
    "bad_mobility_size": (_set(["bones", 10, "mobility"], [1, 0]), "bones[10].mobility"),
    "unknown_parent": (_set(["bones", 7, "parent"], "elbow"), "bones[7].parent"),
    "parent_after_child": (_parent_after_child, "bones[6].parent"),
    "duplicate_name": (_duplicate_name, "bones[6].name"),
    "second_root": (_second_root, "bones[5].parent"),
    "first_bone_not_root": (_set(["bones", 0, "parent"], "wrist"), "bones[0].parent"),
    "rest_rotation_size": (_set(["bones", 3, "rest_rotation"], [0.0, 0.1]), "bones[3].rest_rotation"),
    "missing_ellipsoids": (_delete(["ellipsoids"]), "ellipsoids"),
    "ellipsoid_unknown_bone": (_set(["ellipsoids", 4, "bone"], "toe"), "ellipsoids[4].bone"),
    "ellipsoid_missing_radii": (_delete(["ellipsoids", 4, "radii"]), "ellipsoids[4].radii"),
    "radii_two_numbers": (_set(["ellipsoids", 4, "radii"], [3.0, 4.0]), "ellipsoids[4].radii"),
    "radii_zero_entry": (_set(["ellipsoids", 4, "radii"], [3.0, 0.0, 4.0]), "ellipsoids[4].radii"),
    "radii_negative_entry": (_set(["ellipsoids", 4, "radii"], [3.0, -1.0, 4.0]), "ellipsoids[4].radii"),
    "radii_nan_string": (_set(["ellipsoids", 4, "radii"], [3.0, "NaN", 4.0]), "ellipsoids[4].radii"),
    "translation_size": (_set(["ellipsoids", 4, "translation"], [0, 0, 0, 0]), "ellipsoids[4].translation"),
    "ellipsoid_not_object": (_set(["ellipsoids", 1], [1, 2, 3]), "ellipsoids[1]"),
    "rest_position_bad": (_set(["rest_position"], [0, "a", 0]), "rest_position"),
    "wrong_format": (_set(["format"], "something-else"), "format"),
}


def _check_message(err, path, field):
    msg = str(err.value)
    assert "\n" not in msg, msg
    assert str(path) in msg, msg
    assert field in msg, msg


@pytest.mark.parametrize("case", list(BAD_EDITS))
def test_malformed_file_raises_one_line(spec, tmp_path, case):
    edit, field = BAD_EDITS[case]
    data = edit(copy.deepcopy(spec))
    path = write(tmp_path, data)
    with pytest.raises(HandFileError) as err:
        HandModel.from_file(path)
    _check_message(err, path, field)


def test_hand_file_error_is_value_error():
    assert issubclass(HandFileError, ValueError)


def test_missing_file(tmp_path):
    path = tmp_path / "nowhere" / "hand.json"
    with pytest.raises(HandFileError) as err:
        HandModel.from_file(path)
    _check_message(err, path, "no such file")


def test_directory_instead_of_file(tmp_path):
    with pytest.raises(HandFileError) as err:
        HandModel.from_file(tmp_path)
    _check_message(err, tmp_path, "cannot read")


def test_not_utf8(tmp_path):
    path = tmp_path / "hand.json"
    path.write_bytes(b'{"bones": "\xff\xfe"}')
    with pytest.raises(HandFileError) as err:
        HandModel.from_file(path)
    _check_message(err, path, "cannot read")


@pytest.mark.parametrize("text,problem", [
    *[(t, "JSON") for t in ['{"bones": [', "not json at all", '{"bones": [1,]}', ""]],  # invalid JSON
    *[(t, "object") for t in ["[1, 2, 3]", '"a string"', "42", "null"]],  # top level not an object
])
def test_invalid_json_or_top_level_not_object(tmp_path, text, problem):
    path = write(tmp_path, text)
    with pytest.raises(HandFileError) as err:
        HandModel.from_file(path)
    _check_message(err, path, problem)


def test_messages_with_newlines_in_values_stay_one_line(spec, tmp_path):
    data = copy.deepcopy(spec)
    data["bones"][7]["parent"] = "two\nlines"
    path = write(tmp_path, data)
    with pytest.raises(HandFileError) as err:
        HandModel.from_file(path)
    _check_message(err, path, "bones[7].parent")


def test_small_custom_hand_from_dict():
    data = {
        "rest_position": [1.0, 2.0, 3.0],
        "bones": [
            {"name": "base", "parent": None, "length": 10.0, "mobility": [0, 0, 1]},
            {"name": "arm", "parent": "base", "length": 20.0, "mobility": [1, 1, 0], "rest_rotation": [0, 0, 0.1]},
        ],
        "ellipsoids": [{"bone": "base", "radii": [2, 5, 2]}, {"bone": "arm", "radii": [2, 10, 2]}],
    }
    body = HandModel(data, source="tiny")
    assert body.num_bones == 2 and body.num_dof == 6 and body.num_ellipsoids == 2 and body.num_joints == 3
    assert body.dof_names == ["position_x", "position_y", "position_z", "base.rz", "arm.rx", "arm.ry"]
    x = body.rest_state(1, dtype=F64)
    torch.testing.assert_close(x, torch.tensor([[1.0, 2.0, 3.0, 0.0, 0.0, 0.0]], dtype=F64))
    full = body.full_rotations(x)
    torch.testing.assert_close(full, torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.1]]], dtype=F64))
    J = body.joints(x)[0]
    torch.testing.assert_close(J[1], torch.tensor([1.0, 12.0, 3.0], dtype=F64))
    # the arm is turned by 2 * 0.1 rad about z: its direction is R e2 = [-sin 0.2, cos 0.2, 0]
    arm = torch.tensor([-math.sin(0.2), math.cos(0.2), 0.0], dtype=F64)
    torch.testing.assert_close(J[2], J[1] + 20 * arm, atol=1e-12, rtol=0)
    with pytest.raises(ShapeError, match="state"):
        body.joints(torch.zeros(1, 26, dtype=F64))


def test_constructor_names_source(spec):
    data = copy.deepcopy(spec)
    data["bones"][3]["length"] = -1
    with pytest.raises(HandFileError, match=r"^my spec: bones\[3\]\.length"):
        HandModel(data, source="my spec")


def test_ellipsoid_twists_reproduce_the_paper_tangents():
    from torchconic.ellipsoids import rigid_motion_tangents

    hand = HandModel.default()
    x = hand.rest_state(2, dtype=torch.float64)
    x[:, 3:] += 0.3 * torch.randn(2, 23, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    centers, shapes, d_centers, d_shapes = hand.ellipsoid_tangents(x)
    c2, s2, twists = hand.ellipsoid_twists(x)
    g_c, g_s = rigid_motion_tangents(c2, s2)
    assert torch.allclose(centers, c2, atol=1e-12) and torch.allclose(shapes, s2, atol=1e-10)
    assert torch.allclose(torch.einsum("betd,betk->bedk", twists, g_c), d_centers, atol=1e-10)
    assert torch.allclose(torch.einsum("betd,betij->bedij", twists, g_s), d_shapes, atol=1e-9)
    assert hand.root_mask().sum() == 6 and hand.root_mask()[:6].all()


def test_ellipsoid_twists_float32_and_cached_constants_follow_the_buffers():
    hand = HandModel.default()
    x = hand.rest_state(3, dtype=torch.float64)
    x[:, 3:] += 0.4 * torch.randn(3, 23, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    c64, s64, t64 = hand.ellipsoid_twists(x)
    c32, s32, t32 = hand.ellipsoid_twists(x.float())
    assert c32.dtype == s32.dtype == t32.dtype == torch.float32
    assert torch.allclose(c32.double(), c64, atol=1e-3) and torch.allclose(t32.double(), t64, atol=1e-3)
    with torch.no_grad():
        hand.lengths.mul_(2)  # an in-place change of a buffer is seen by the next call
    assert torch.allclose(hand.ellipsoid_twists(x.float())[0].double(), hand.ellipsoids(x)[0], atol=1e-3)


def test_joint_limits_from_the_file():
    hand = HandModel.default()
    lower, upper = hand.joint_limits(dtype=torch.float64)
    assert lower.shape == upper.shape == (26,)
    assert torch.isinf(lower[:6]).all() and torch.isinf(upper[:6]).all()  # root free
    assert (lower[6:] < 0).all() and (upper[6:] > 0).all() and (lower < upper).all()  # rest pose inside
    flex = hand.dof_names.index("intermediate_index.rx")
    assert upper[flex] == pytest.approx(math.radians(110) / 2, abs=1e-4)


def test_joint_limits_round_trip_and_errors(tmp_path):
    spec = json.loads(resources.files("torchconic").joinpath("data/default_hand.json").read_text())
    spec["bones"][10]["limits"] = [[None, 0.5], [-0.1, None]]
    path = tmp_path / "hand.json"
    path.write_text(json.dumps(spec))
    hand = HandModel.from_file(path)
    lower, upper = hand.joint_limits(dtype=torch.float64)
    k = hand.dof_names.index(spec["bones"][10]["name"] + ".rx")
    assert lower[k] == -math.inf and upper[k] == 0.5 and lower[k + 1] == -0.1 and upper[k + 1] == math.inf
    hand.save(tmp_path / "again.json")
    assert torch.equal(HandModel.from_file(tmp_path / "again.json").rotation_limits, hand.rotation_limits)
    for bad, message in ([[0.5, 0.1], [0, 1]], "lower < upper"), ([[0, 1]], "2 \\[lower, upper\\] pairs"):
        spec["bones"][10]["limits"] = bad
        path.write_text(json.dumps(spec))
        with pytest.raises(HandFileError, match=message):
            HandModel.from_file(path)


def test_fit_with_joint_limits_never_leaves_them():
    import torchconic as tc
    from torchconic.cameras import demo_cameras

    hand = HandModel.default()
    cams = demo_cameras(2, (60, 80)).to(dtype=torch.float64)
    renderer = tc.SilhouetteRenderer(hand, cams)
    lower, upper = hand.joint_limits(dtype=torch.float64)
    truth = hand.rest_state(3, dtype=torch.float64)
    flex = [i for i, n in enumerate(hand.dof_names) if n.startswith("intermediate")]
    truth[:, flex] = 1.3  # beyond the 110 degree limit (0.96): the fit must stop on the bound
    with torch.no_grad():
        target = renderer(truth)
    init = hand.rest_state(3, dtype=torch.float64)
    init[:, flex] = 0.8
    result = tc.fit(renderer, target, init, lower=lower, upper=upper, max_iters=15)
    assert (result.state >= lower).all() and (result.state <= upper).all()
    unbounded = tc.fit(renderer, target, init, max_iters=15)
    assert (unbounded.state[:, flex] > upper[flex]).any()  # without the limits the fit does leave them
    assert (result.cost < result.history[0]).all()


def test_uses_kernel_asks_of_the_state_the_others_and_the_hand():
    from torchconic import cpu_kernel
    if not cpu_kernel.available():
        pytest.skip("the C kernel is not built here")
    hand = HandModel.default()
    x = hand.rest_state(2)
    camera = torch.eye(3)
    assert hand.uses_kernel(x) and hand.uses_kernel(x, camera)
    assert not hand.uses_kernel(x.requires_grad_(), camera)  # a derivative of the state wanted
    assert not hand.uses_kernel(x.detach(), camera.requires_grad_())  # one of a camera's tensors
    assert hand.uses_kernel(x.detach(), camera.detach())
    with torch.no_grad():  # under no_grad nothing records, whatever requires grad
        assert hand.uses_kernel(x.requires_grad_(), camera.requires_grad_())
    hand.lengths.requires_grad_()  # a derivative of the hand's own tensors wanted
    assert not hand.uses_kernel(x.detach())
    assert not hand.uses_kernel(x.detach().double())  # nor in float64
