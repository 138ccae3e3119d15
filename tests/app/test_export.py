import base64
import csv
import json
import os

import cv2
import numpy as np
import pytest
import torch

import torchconic as tc
from torchconic.app.export import (EXPORT_FORMATS, ExportError, _axis_rotation, _rotmat_to_euler_zyx, export_run,
                                   joint_names, read_bvh_joints)
from torchconic.app.poses import POSE_KEYS, read_records
from torchconic.app.smoothing import smooth_records
from torchconic.cameras import Cameras

F32_EPS = 2.0 ** -24  # float32's unit roundoff: a stored value x is off by at most |x| * F32_EPS


@pytest.fixture(scope="module")
def hand():
    return tc.HandModel.default()


@pytest.fixture(scope="module")
def odd_hand(tmp_path_factory):
    """The default hand with longer bones and a turned root at rest, saved as a hand file."""
    spec = tc.HandModel.default().to_dict()
    spec["bones"][0]["rest_rotation"] = [0.2, -0.3, 0.1]
    for bone in spec["bones"]:
        bone["length"] *= 1.1
    path = str(tmp_path_factory.mktemp("hand") / "odd_hand.json")
    with open(path, "w") as f:
        json.dump(spec, f)
    return path


def _random_states(hand, num, seed):
    """States within the joint limits, any wrist orientation, the root within 300 mm of the origin."""
    gen = torch.Generator().manual_seed(seed)
    lower, upper = hand.joint_limits(dtype=torch.float64)
    x = hand.rest_state(num, dtype=torch.float64)
    limited = torch.isfinite(lower)
    u = torch.rand(num, hand.num_dof, generator=gen, dtype=torch.float64)
    x[:, limited] = (lower + (upper - lower) * u)[:, limited]
    x[:, :3] = (torch.rand(num, 3, generator=gen, dtype=torch.float64) * 2 - 1) * 170
    x[:, 3:6] = (torch.rand(num, 3, generator=gen, dtype=torch.float64) * 2 - 1) * 0.9  # up to ~150 degrees
    return x


def _write_run(out, hand, states, tracked=None, data=None, hand_file=None):
    os.makedirs(out, exist_ok=True)
    joints = hand.joints(states)
    with open(os.path.join(out, "poses.jsonl"), "w") as f:
        for i in range(len(states)):
            f.write(json.dumps({"frame": f"{i:06d}", "state": states[i].tolist(), "joints": joints[i].tolist(),
                                "cost": 0.1, "iterations": 4, "converged": True,
                                "tracked": True if tracked is None else tracked[i]}) + "\n")
    with open(os.path.join(out, "run.json"), "w") as f:
        json.dump({"format": "torchconic-run", "version": 1, "data": data or out, "hand": hand_file}, f)
    return joints.numpy()


def _bvh_rows(hand, names):
    """The row of ``hand.joints`` each BVH joint (a bone's base) or End Site (a fingertip) stands for."""
    parents = hand.parents.tolist()
    return [hand.bone_names.index(n[:-4]) + 1 if n.endswith("_end") else parents[hand.bone_names.index(n)] + 1
            for n in names]


# ------------------------------------------------------------------------------------ BVH
@pytest.mark.parametrize("which", ["default", "odd"])
def test_bvh_forward_kinematics_gives_the_hand_joints(hand, odd_hand, tmp_path, which):
    model = hand if which == "default" else tc.HandModel.from_file(odd_hand)
    states = _random_states(model, 24, seed=1)
    joints = _write_run(str(tmp_path), model, states, hand_file=None if which == "default" else odd_hand)
    (path,) = export_run(str(tmp_path), "bvh")  # the run's hand, from run.json
    assert path == str(tmp_path / "export" / "poses.bvh")
    names, positions = read_bvh_joints(path)
    rows = _bvh_rows(model, names)
    assert sorted(set(rows)) == list(range(model.num_joints))  # every joint is a BVH joint or an End Site
    assert positions.shape == (24, len(names), 3)
    assert np.abs(positions - joints[:, rows]).max() < 1e-6  # mm, float64 text with repr precision


def test_bvh_header_rest_pose_and_frame_time(hand, tmp_path):
    states = torch.cat([hand.rest_state(1, dtype=torch.float64), _random_states(hand, 2, seed=2)])
    _write_run(str(tmp_path), hand, states)
    (path,) = export_run(str(tmp_path), "bvh", path=str(tmp_path / "a" / "b.bvh"), fps=50)
    text = open(path).read()
    assert text.count("End Site") == 5  # the fingertips
    assert text.count("JOINT ") == hand.num_bones - 1 and text.startswith("HIERARCHY\nROOT wrist\n")
    assert "CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation" in text
    assert "Frames: 3\nFrame Time: 0.02\n" in text
    # The rest state's frame: root position, every rotation channel zero, i.e. the BVH rest pose is the hand's.
    rest_frame = np.array(text.split("Frame Time: 0.02\n")[1].splitlines()[0].split(), dtype=float)
    np.testing.assert_allclose(rest_frame[:3], hand.rest_state(1, dtype=torch.float64)[0, :3].numpy())
    assert np.abs(rest_frame[3:]).max() < 1e-10 and rest_frame.size == 3 + 3 * hand.num_bones


def test_euler_zyx_round_trip_including_gimbal_lock():
    rng = np.random.default_rng(3)
    angles = rng.uniform(-np.pi, np.pi, (50, 3)) * np.array([1, 0.5, 1])
    angles[:4, 1] = [np.pi / 2, -np.pi / 2, np.pi / 2 - 1e-13, -np.pi / 2 + 1e-9]  # y at +-90 degrees
    rot = _axis_rotation("Z", angles[:, 0]) @ _axis_rotation("Y", angles[:, 1]) @ _axis_rotation("X", angles[:, 2])
    z, y, x = np.moveaxis(_rotmat_to_euler_zyx(rot), -1, 0)
    back = _axis_rotation("Z", z) @ _axis_rotation("Y", y) @ _axis_rotation("X", x)
    assert np.abs(back - rot).max() < 1e-12


# ------------------------------------------------------------------------------------ glTF
def _read_gltf(path):
    """The document, key times, node names, per key the world position (m) and rotation of every node,
    the same at rest (the nodes' own transforms), and the skin's inverse bind matrices (N, 4, 4)."""
    doc = json.load(open(path))
    assert doc["asset"]["version"] == "2.0"
    (buffer,) = doc["buffers"]
    prefix = "data:application/octet-stream;base64,"
    blob = base64.b64decode(buffer["uri"][len(prefix):])
    assert buffer["uri"].startswith(prefix) and len(blob) == buffer["byteLength"]
    sizes = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}

    def read(index):
        acc = doc["accessors"][index]
        view = doc["bufferViews"][acc["bufferView"]]
        assert acc["componentType"] == 5126 and view["byteLength"] == acc["count"] * sizes[acc["type"]] * 4
        data = np.frombuffer(blob, "<f4", acc["count"] * sizes[acc["type"]], view["byteOffset"])
        return data.astype(np.float64).reshape(acc["count"], sizes[acc["type"]])

    def quat_to_rotmat(q):  # (x, y, z, w), normalised as an importer would
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        x, y, z, w = np.moveaxis(q, -1, 0)
        rows = [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]
        return np.stack(rows, -1).reshape(q.shape[:-1] + (3, 3))

    nodes = doc["nodes"]
    (animation,) = doc["animations"]
    times = read(animation["samplers"][0]["input"])[:, 0]
    rest_t = np.array([n.get("translation", [0, 0, 0]) for n in nodes], dtype=float)[None]
    rest_q = np.array([n.get("rotation", [0, 0, 0, 1]) for n in nodes], dtype=float)[None]
    translation, rotation = rest_t.repeat(len(times), 0), rest_q.repeat(len(times), 0)
    for channel in animation["channels"]:
        sampler = animation["samplers"][channel["sampler"]]
        assert sampler["interpolation"] == "LINEAR" and np.array_equal(read(sampler["input"])[:, 0], times)
        target = translation if channel["target"]["path"] == "translation" else rotation
        target[:, channel["target"]["node"]] = read(sampler["output"])

    def compose(translation, rotation):
        num = len(translation)
        position, world = np.zeros((num, len(nodes), 3)), np.zeros((num, len(nodes), 3, 3))
        todo = [(i, None) for i in doc["scenes"][doc["scene"]]["nodes"]]
        while todo:
            i, parent = todo.pop()
            local = quat_to_rotmat(rotation[:, i])
            if parent is None:
                position[:, i], world[:, i] = translation[:, i], local
            else:
                position[:, i] = position[:, parent] + (world[:, parent] @ translation[:, i, :, None])[..., 0]
                world[:, i] = world[:, parent] @ local
            todo.extend((c, i) for c in nodes[i].get("children", []))
        return position, world

    position, world = compose(translation, rotation)
    rest = compose(rest_t, rest_q)
    (skin,) = doc["skins"]
    bind = read(skin["inverseBindMatrices"]).reshape(-1, 4, 4).swapaxes(-1, -2)  # stored column-major
    return doc, times, [n["name"] for n in nodes], position, world, rest, bind


def _float32_bound(hand, joints):
    """The error (mm) of each joint (F, J) from float32 keys: each stored quaternion is off by at most
    F32_EPS (so its rotation by 2 F32_EPS), each translation by F32_EPS of its length; a rotation
    error at depth k moves everything below it, so the bound is the sum over the joint's chain."""
    parents = hand.parents.tolist()
    lengths = hand.lengths.tolist()
    bound = np.zeros(joints.shape[:2])
    bound += F32_EPS * np.linalg.norm(joints[:, :1], axis=-1)  # the root translation
    for j in range(1, hand.num_joints):
        chain, b = [], j - 1
        while b >= 0:
            chain.append(b)
            b = parents[b]
        # every rotation on the chain (len(chain) of them) turns at most the whole chain below it
        bound[:, j] += (2 * F32_EPS * len(chain) + F32_EPS) * sum(lengths[c] for c in chain)
    return bound


def test_gltf_nodes_composed_give_the_hand_joints_within_float32(hand, odd_hand, tmp_path):
    model = tc.HandModel.from_file(odd_hand)
    states = _random_states(model, 20, seed=4)
    joints = _write_run(str(tmp_path), model, states)
    (path,) = export_run(str(tmp_path), "gltf", hand=model, fps=30)
    doc, times, names, position, world, (rest_position, rest_world), bind = _read_gltf(path)
    np.testing.assert_allclose(times, np.arange(20) / 30, rtol=2 * F32_EPS)
    parents = model.parents.tolist()
    rows = [model.bone_names.index(n[:-4]) + 1 if n.endswith("_tip") else parents[model.bone_names.index(n)] + 1
            for n in names]
    assert sorted(set(rows)) == list(range(model.num_joints))
    error = np.abs(position * 1000 - joints[:, rows]).max(-1)  # metres -> mm
    bound = _float32_bound(model, joints)[:, rows]
    assert (error <= bound).all(), (error / bound).max()
    assert bound.max() < 3e-4  # mm: float32 keys are good far beyond the tracker's accuracy
    # Node frames are the bones' frames: the bones' world rotations (eq. 8), to float32 accuracy.
    bones = [i for i, n in enumerate(names) if not n.endswith("_tip")]
    expected = model.bone_poses(states).rotations.numpy()
    assert np.abs(world[:, bones] - expected[:, [model.bone_names.index(names[i]) for i in bones]]).max() < 1e-6
    # The skin's inverse bind matrices undo the rest pose (the nodes' own transforms) of each joint.
    assert doc["skins"][0]["joints"] == list(range(len(names)))
    rest = np.zeros((len(names), 4, 4))
    rest[:, :3, :3], rest[:, :3, 3], rest[:, 3, 3] = rest_world[0], rest_position[0], 1.0
    assert np.abs(bind @ rest - np.eye(4)).max() < 1e-6
    np.testing.assert_allclose(rest_position[0] * 1000, model.joints(model.rest_state(1, dtype=torch.float64))[0, rows],
                               atol=1e-9)  # the nodes' own transforms: the hand's rest pose
    assert doc["extras"]["frames"] == [f"{i:06d}" for i in range(20)]


def test_gltf_rest_rotations_in_the_nodes_and_sign_aligned_keys(hand, tmp_path):
    states = _random_states(hand, 6, seed=5)
    states[:, 3:6] = torch.linspace(-1.5, 1.5, 6, dtype=torch.float64)[:, None] * torch.tensor([0.0, 1.0, 0.0])
    _write_run(str(tmp_path), hand, states)
    (path,) = export_run(str(tmp_path), "gltf")
    doc = json.load(open(path))
    blob = base64.b64decode(doc["buffers"][0]["uri"].split(",", 1)[1])
    wrist = next(c for c in doc["animations"][0]["channels"] if c["target"] == {"node": 0, "path": "rotation"})
    acc = doc["accessors"][doc["animations"][0]["samplers"][wrist["sampler"]]["output"]]
    view = doc["bufferViews"][acc["bufferView"]]
    keys = np.frombuffer(blob, "<f4", 4 * acc["count"], view["byteOffset"]).reshape(-1, 4)
    assert ((keys[1:] * keys[:-1]).sum(-1) > 0).all()  # a wrist turning through 170 degrees: no sign flips
    carpal = doc["nodes"][1]
    assert carpal["name"] == "carpal_thumb" and "rotation" in carpal
    animated = {c["target"]["node"] for c in doc["animations"][0]["channels"] if c["target"]["path"] == "rotation"}
    assert 1 not in animated and 0 in animated  # a fixed bone keeps its rest rotation


# ------------------------------------------------------------------------------------ tables
def test_csv_and_npz_hold_the_frames_joints_and_states(hand, tmp_path):
    states = _random_states(hand, 5, seed=6)
    tracked = [True, False, True, True, True]
    joints = _write_run(str(tmp_path), hand, states, tracked)
    (csv_path,) = export_run(str(tmp_path), "csv")
    with open(csv_path, newline="") as f:
        rows = list(csv.reader(f))
    header = rows[0]
    names = joint_names(hand)
    assert header[:5] == ["frame", "tracked", "root.x", "root.y", "root.z"] and len(names) == hand.num_joints
    assert header[2:2 + 3 * hand.num_joints] == [f"{j}.{a}" for j in names for a in "xyz"]
    assert header[2 + 3 * hand.num_joints:] == hand.dof_names
    assert [r[0] for r in rows[1:]] == [f"{i:06d}" for i in range(5)] and [r[1] for r in rows[1:]] == list("10111")
    values = np.array([r[2:] for r in rows[1:]], dtype=float)
    assert np.array_equal(values[:, :3 * hand.num_joints].reshape(5, -1, 3), joints)  # repr: exact
    assert np.array_equal(values[:, 3 * hand.num_joints:], states.numpy())
    (npz_path,) = export_run(str(tmp_path), "npz")
    assert npz_path.endswith(os.path.join("export", "poses.npz"))
    with np.load(npz_path) as npz:
        assert np.array_equal(npz["states"], states.numpy()) and np.array_equal(npz["joints"], joints)
        assert npz["tracked"].tolist() == tracked and npz["frames"].tolist() == [f"{i:06d}" for i in range(5)]
        assert npz["joint_names"].tolist() == names and npz["dof_names"].tolist() == hand.dof_names


def test_smoothed_export_never_changes_the_poses(hand, tmp_path):
    states = _random_states(hand, 12, seed=7)
    states[:, 3:] = states[0, 3:] + 0.02 * torch.randn(12, hand.num_dof - 3, dtype=torch.float64,
                                                       generator=torch.Generator().manual_seed(8))
    _write_run(str(tmp_path), hand, states)
    poses = tmp_path / "poses.jsonl"
    raw = poses.read_bytes()
    for fmt in EXPORT_FORMATS[:-1]:
        (path,) = export_run(str(tmp_path), fmt, smooth="savgol")
        assert os.path.basename(path) == f"poses_smoothed.savgol.{fmt}"
    assert poses.read_bytes() == raw and not (tmp_path / "export" / "poses.npz").exists()
    expected = smooth_records(read_records(str(poses), POSE_KEYS)[0], "savgol", hand)
    with np.load(tmp_path / "export" / "poses_smoothed.savgol.npz") as npz:
        assert np.array_equal(npz["states"], np.array([r["state"] for r in expected]))
        assert not np.allclose(npz["states"], states.numpy())
    names, positions = read_bvh_joints(str(tmp_path / "export" / "poses_smoothed.savgol.bvh"))
    smoothed_joints = np.array([r["joints"] for r in expected])
    assert np.abs(positions - smoothed_joints[:, _bvh_rows(hand, names)]).max() < 1e-6


# ------------------------------------------------------------------------------------ 2D joints
def _opencv_distort(cam, dist):
    """OpenCV's 5-coefficient model written out: the reference for the ``distorted`` points."""
    k1, k2, p1, p2, k3 = dist

    def apply(x, y):
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
        return x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return apply


def test_joints2d_projects_every_joint_into_every_camera(hand, tmp_path):
    data = tmp_path / "data"
    K = np.array([[500.0, 0, 40], [0, 510, 30], [0, 0, 1]])
    turn = cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))[0]
    dist = np.array([[0.0] * 5, [-0.1, 0.02, 1e-3, -2e-3, 0.01], [0.0] * 5])
    cams = Cameras(np.stack([K] * 3), np.stack([np.eye(3), turn, np.eye(3)]),
                   [[0, 0, 450.0], [10, -5, 520.0], [0, 0, -450.0]], (60, 80), ["front", "side", "back"], dist)
    cams.save(str(data / "cameras.json"))
    states = _random_states(hand, 4, seed=9)
    states[:, :3] = torch.tensor([5.0, 2.0, -3.0], dtype=torch.float64)
    joints = _write_run(str(tmp_path / "run"), hand, states, data=str(data))
    (path,) = export_run(str(tmp_path / "run"), "joints2d")
    assert path.endswith(os.path.join("export", "poses.joints2d.json"))
    doc = json.load(open(path))
    assert doc["joints"] == joint_names(hand) and list(doc["cameras"]) == ["front", "side", "back"]
    assert doc["frames"] == [f"{i:06d}" for i in range(4)] and doc["tracked"] == [True] * 4
    for c, name in enumerate(["front", "side"]):
        entry = doc["cameras"][name]
        assert (entry["width"], entry["height"]) == (80, 60)
        rvec = cv2.Rodrigues(cams.R[c].numpy())[0]
        pinhole, _ = cv2.projectPoints(joints.reshape(-1, 3), rvec, cams.t[c].numpy(), K, None)
        np.testing.assert_allclose(np.array(entry["points"]).reshape(-1, 2), pinhole.reshape(-1, 2), atol=1e-9)
        # Distorted: normalised pinhole coordinates through the model, then K.
        x, y = ((pinhole.reshape(-1, 2) - K[:2, 2]) / [K[0, 0], K[1, 1]]).T
        xd, yd = _opencv_distort(cams, dist[c])(x, y)
        expected = np.stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]], -1)
        np.testing.assert_allclose(np.array(entry["distorted"]).reshape(-1, 2), expected, atol=1e-9)
    back = doc["cameras"]["back"]
    assert all(p is None for frame in back["points"] + back["distorted"] for p in frame)  # behind the camera


# ------------------------------------------------------------------------------------ errors
def test_errors_are_one_line_and_name_the_file(hand, tmp_path):
    out = str(tmp_path / "run")
    os.makedirs(out)
    with pytest.raises(ExportError, match=r"run[/\\]poses\.jsonl: no such file") as err:
        export_run(out, "bvh")
    assert "\n" not in str(err.value)
    open(os.path.join(out, "poses.jsonl"), "w").close()
    with pytest.raises(ExportError, match=r"poses\.jsonl: no poses to export"):
        export_run(out, "csv")
    with pytest.raises(ExportError, match="unknown export format 'fbx'"):
        export_run(out, "fbx")
    with pytest.raises(ExportError, match="unknown smoothing method 'kalman'"):
        export_run(out, "bvh", smooth="kalman")
    with pytest.raises(ExportError, match="fps"):
        export_run(out, "bvh", fps=0)
    _write_run(out, hand, _random_states(hand, 2, seed=10), data=str(tmp_path / "nowhere"))
    with pytest.raises(ExportError, match=r"nowhere[/\\]cameras\.json: no such file"):
        export_run(out, "joints2d")
    small = tc.HandModel(dict(tc.HandModel.default().to_dict(), bones=tc.HandModel.default().to_dict()["bones"][:1],
                              ellipsoids=tc.HandModel.default().to_dict()["ellipsoids"][:1], dof=None))
    with pytest.raises(ExportError, match="do not match the hand"):
        export_run(out, "bvh", hand=small)
    assert not os.path.exists(os.path.join(out, "export", "poses.bvh"))
