"""Exports of a run's poses for animation and learning tools: BVH, glTF 2.0, CSV, NPZ, 2D joints.

:func:`export_run` reads ``OUT/poses.jsonl`` (never changes it), optionally smooths it
(:mod:`~torchconic.app.smoothing`), and writes ``OUT/export/poses.<ext>`` (with smoothing
``OUT/export/poses_smoothed.<method>.<ext>``) or the given path. Every frame of ``poses.jsonl`` is
exported, untracked ones with their carried-over pose (CSV, NPZ and 2D joints say which).
Animation time is frame index / ``fps`` (default 25): the i-th line of ``poses.jsonl`` is at
``i / fps`` s, whatever its frame name.

**BVH** (``.bvh``, mm). One JOINT per bone, named as in the hand file (blanks become ``_``),
placed at the bone's base (its parent's tip); End Sites at the tips of the leaf bones (the
fingertips). Offsets are the hand's rest pose, so the BVH rest pose (all channels zero) *is* the
hand's rest pose (the flat hand), and each joint's frame at rest is aligned with the world. A
frame's channels are each bone's rotation relative to its parent and to its own rest: with
``R_b`` the bone's world rotation (eq. 8) and ``R0_b`` the same at rest, the joint's world
rotation is ``G_b = R_b R0_b^T`` and its channels encode ``G_parent^T G_b`` (the root's:
``G_root``). Channels: the root ``Xposition Yposition Zposition Zrotation Yrotation Xrotation``
(position = the state's root position; the root OFFSET is 0), the others ``Zrotation Yrotation
Xrotation``; degrees; the matrix is ``Rz(z) Ry(y) Rx(x)`` (Blender's Euler order ``XYZ``).
:func:`read_bvh_joints` reads a BVH back by forward kinematics.

**Blender**: File > Import > Motion Capture (.bvh): *Scale* 0.001 (mm to m); *Forward* / *Up*:
the BVH is in the calibration's world frame, so give as *Up* the world axis that points up in
your rig. The defaults (-Z forward, Y up) suit a Y-up world such as ``torchconic synth``'s; an
OpenCV-style world with y pointing down needs Up -Y (and a Forward perpendicular to it); a Z-up
world Forward Y, Up Z. *Rotation*: Euler or Quaternion both work. *Update Scene FPS* takes the
frame time (1 / fps). glTF: File > Import > glTF 2.0, no options (the file is in metres; glTF
takes +Y as up, so a world with another up axis shows the hand turned: rotate the armature).

**glTF 2.0** (``.gltf`` JSON with its buffer embedded as base64; metres, as glTF requires). One
node per bone, named as in the hand file, whose rest transform is the bone's own frame: the
translation is the bone's base in its parent's frame (``(0, length_parent, 0)``), the rotation
the bone's rest rotation (quaternion ``x, y, z, w``); ``<bone>_tip`` nodes at the leaf bones'
tips; a skin over all of them (inverse bind matrices of the rest pose, so that importers build
an armature). One animation: the root node's translation and the rotation of every bone with a
mobile entry (eq. 5's quaternion of the bone's local rotation; consecutive keys sign-aligned so
interpolation takes the short way), LINEAR, keyed at ``i / fps``. Key values are float32 (glTF
has no float64): a joint is within ``(2 k + 1) 2^-24`` times its chain's length (k: the bones on
it) plus ``2^-24`` times the root's distance from the origin, under 3e-4 mm for the default hand
(the test checks this bound; typical errors are ~2e-5 mm).

**CSV**: a header, then one row per frame: ``frame, tracked`` (1 / 0), ``<joint>.x, .y, .z`` for
every joint (``root`` and ``<bone>_tip``, :func:`joint_names`; mm) and the state's entries
(``hand.dof_names``). **NPZ**: ``frames`` (str), ``tracked`` (bool, F), ``states`` (F, D),
``joints`` (F, J, 3) mm, ``joint_names``, ``dof_names``.

**joints2d** (``.joints2d.json``): per camera of the run's data folder (``cameras.json``), per
frame, the joints projected with :meth:`Cameras.project_points` (pixels, OpenCV convention,
pixel centres at integers) in the undistorted images the tracker fitted; ``null`` for a joint
behind the camera. Where the cameras have ``dist`` coefficients, ``distorted`` holds the same
points in the original (distorted) images (``cv2.projectPoints``).
"""
from __future__ import annotations

import base64
import csv
import io
import json
import math
import os
from typing import Any, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
import torch

from ..cameras import Cameras
from ..errors import TorchconicError
from ..hand import HandModel
from ..rotations import rotvec_to_quat
from .poses import read_fit_poses
from .smoothing import SMOOTHERS, smooth_records
from .tracking import read_run, run_hand

__all__ = ["EXPORT_FORMATS", "ExportError", "export_run", "joint_names", "read_bvh_joints"]

EXPORT_FORMATS = ("bvh", "gltf", "csv", "npz", "joints2d")
_EXTENSIONS = {"bvh": "bvh", "gltf": "gltf", "csv": "csv", "npz": "npz", "joints2d": "joints2d.json"}
_EULER_CHANNELS = ("Zrotation", "Yrotation", "Xrotation")  # R = Rz Ry Rx


class ExportError(TorchconicError):
    """An export cannot be made: no or empty poses, an unknown format, a missing data folder (one line)."""


class _Poses(NamedTuple):
    frames: List[str]
    tracked: np.ndarray  # (F,) bool
    states: np.ndarray  # (F, D) float64
    joints: np.ndarray  # (F, J, 3) float64, mm


def joint_names(hand: HandModel) -> List[str]:
    """Names of ``HandModel.joints``' rows: ``root`` (the root position), then ``<bone>_tip``."""
    return ["root"] + [f"{name}_tip" for name in hand.bone_names]


# ------------------------------------------------------------------------------------ skeleton
def _tree(hand: HandModel) -> Tuple[List[int], List[List[int]], List[int]]:
    """Parents, children per bone, and the bones in depth-first order (BVH's channel order)."""
    parents = hand.parents.tolist()
    children: List[List[int]] = [[] for _ in parents]
    for b, p in enumerate(parents):
        if p >= 0:
            children[p].append(b)
    order, stack = [], [0]
    while stack:
        b = stack.pop()
        order.append(b)
        stack.extend(reversed(children[b]))
    return parents, children, order


def _base(parents: Sequence[int], b: int) -> int:
    """The joint (row of ``HandModel.joints``) where bone ``b`` starts: its parent's tip or the root."""
    return parents[b] + 1


def _kinematics(hand: HandModel, states: np.ndarray):
    """World rotations (F, NB, 3, 3), joints (F, J, 3), local half-angle rotation vectors (F, NB, 3)."""
    x = torch.as_tensor(states, dtype=torch.float64)
    with torch.no_grad():
        poses = hand.bone_poses(x)
        return poses.rotations.cpu().numpy(), hand.joints(x).cpu().numpy(), hand.full_rotations(x).cpu().numpy()


def _rotmat_to_euler_zyx(rot: np.ndarray) -> np.ndarray:
    """Angles (z, y, x) in radians with ``rot = Rz(z) Ry(y) Rx(x)``; (..., 3, 3) -> (..., 3)."""
    cos_y = np.hypot(rot[..., 2, 1], rot[..., 2, 2])
    y = np.arctan2(-rot[..., 2, 0], cos_y)
    gimbal = cos_y < 1e-12  # y = +-90 degrees: only z - x (or z + x) is defined; take x = 0
    x = np.where(gimbal, 0.0, np.arctan2(rot[..., 2, 1], rot[..., 2, 2]))
    z = np.where(gimbal, np.arctan2(-rot[..., 0, 1], rot[..., 1, 1]), np.arctan2(rot[..., 1, 0], rot[..., 0, 0]))
    return np.stack([z, y, x], -1)


def _axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(angle), np.zeros_like(angle)
    rows = {"X": [o, z, z, z, c, -s, z, s, c], "Y": [c, z, s, z, o, z, -s, z, c], "Z": [c, -s, z, s, c, z, z, z, o]}
    return np.stack(rows[axis], -1).reshape(angle.shape + (3, 3))


# ------------------------------------------------------------------------------------ BVH
def _write_bvh(path: str, hand: HandModel, poses: _Poses, fps: float) -> None:
    parents, children, order = _tree(hand)
    rest_rot, rest_joints, _ = _kinematics(hand, hand.rest_state(1, dtype=torch.float64).numpy())
    rot, _, _ = _kinematics(hand, poses.states)
    rest_rot, rest_joints = rest_rot[0], rest_joints[0]
    world = rot @ np.swapaxes(rest_rot, -1, -2)  # G_b = R_b R0_b^T, (F, NB, 3, 3)
    parent_world = np.stack([np.broadcast_to(np.eye(3), world[:, 0].shape) if p < 0 else world[:, p]
                             for p in parents], 1)
    angles = np.degrees(_rotmat_to_euler_zyx(np.swapaxes(parent_world, -1, -2) @ world))  # (F, NB, 3)

    def num(v) -> str:
        return " ".join(repr(float(c)) for c in v)

    lines = ["HIERARCHY"]

    def joint(b: int, depth: int) -> None:
        pad = "\t" * depth
        p = parents[b]
        offset = np.zeros(3) if p < 0 else rest_joints[_base(parents, b)] - rest_joints[_base(parents, p)]
        channels = ("Xposition", "Yposition", "Zposition") * (p < 0) + _EULER_CHANNELS
        name = "_".join(hand.bone_names[b].split())  # a BVH name is one token
        lines.extend([f"{pad}{'ROOT' if p < 0 else 'JOINT'} {name}", f"{pad}{{",
                      f"{pad}\tOFFSET {num(offset)}", f"{pad}\tCHANNELS {len(channels)} {' '.join(channels)}"])
        for c in children[b]:
            joint(c, depth + 1)
        if not children[b]:  # a fingertip
            tip = rest_joints[b + 1] - rest_joints[_base(parents, b)]
            lines.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {num(tip)}", f"{pad}\t}}"])
        lines.append(f"{pad}}}")

    joint(0, 0)
    lines.extend(["MOTION", f"Frames: {len(poses.frames)}", f"Frame Time: {1.0 / fps!r}"])
    for f in range(len(poses.frames)):
        values = [poses.states[f, :3]] + [angles[f, b] for b in order]
        lines.append(" ".join(num(v) for v in values))
    _write_text(path, "\n".join(lines) + "\n")


def read_bvh_joints(path: str) -> Tuple[List[str], np.ndarray]:
    """Joint positions of every frame of a BVH file by its forward kinematics (any channel order).

    A joint's position is its parent's plus the parent's world rotation times (OFFSET + its
    position channels); its world rotation is the parent's times the product of its rotation
    channels in the listed order (degrees). End Sites are named ``<parent>_end``.

    Returns:
        names (N,) of the joints and End Sites in file order, and positions (F, N, 3).

    Raises:
        ExportError: the file is missing or not a BVH this reader understands.
    """
    try:
        with open(path, encoding="utf-8") as f:
            tokens = f.read().split()
    except OSError as err:
        raise ExportError(f"{path}: cannot read: {err.strerror or err}") from None
    names, parents, offsets, channels, stack = [], [], [], [], []
    i = 0
    try:
        while tokens[i] != "MOTION":
            tok = tokens[i]
            if tok in ("ROOT", "JOINT") or (tok == "End" and tokens[i + 1] == "Site"):
                name = tokens[i + 1] if tok != "End" else f"{names[stack[-1]]}_end"
                names.append(name)
                parents.append(stack[-1] if stack else -1)
                channels.append([])
                i += 2
            elif tok == "{":
                stack.append(len(names) - 1)
                i += 1
            elif tok == "}":
                stack.pop()
                i += 1
            elif tok == "OFFSET":
                offsets.append([float(v) for v in tokens[i + 1:i + 4]])
                i += 4
            elif tok == "CHANNELS":
                n = int(tokens[i + 1])
                channels[-1] = tokens[i + 2:i + 2 + n]
                i += 2 + n
            else:
                i += 1
        num_frames = int(tokens[i + 2])
        motion = np.array(tokens[i + 6:], dtype=np.float64).reshape(num_frames, -1)
    except (IndexError, ValueError) as err:
        raise ExportError(f"{path}: not a readable BVH file ({err})") from None
    positions = np.zeros((num_frames, len(names), 3))
    world = np.zeros((num_frames, len(names), 3, 3))
    column = 0
    for j, (parent, offset, chans) in enumerate(zip(parents, offsets, channels)):
        local_t = np.broadcast_to(np.array(offset), (num_frames, 3)).copy()
        local_r = np.broadcast_to(np.eye(3), (num_frames, 3, 3)).copy()
        for chan in chans:
            value = motion[:, column]
            column += 1
            if chan.endswith("position"):
                local_t[:, "XYZ".index(chan[0])] += value
            else:
                local_r = local_r @ _axis_rotation(chan[0], np.radians(value))
        if parent < 0:
            positions[:, j], world[:, j] = local_t, local_r
        else:
            positions[:, j] = positions[:, parent] + (world[:, parent] @ local_t[..., None])[..., 0]
            world[:, j] = world[:, parent] @ local_r
    return names, positions


# ------------------------------------------------------------------------------------ glTF
def _quat_xyzw(rotvecs: np.ndarray) -> np.ndarray:
    """eq. (5)'s unit quaternions of half-angle rotation vectors (..., 3), as glTF's (x, y, z, w)."""
    q = rotvec_to_quat(torch.as_tensor(rotvecs, dtype=torch.float64)).numpy()
    return np.concatenate([q[..., 1:], q[..., :1]], -1)


def _write_gltf(path: str, hand: HandModel, poses: _Poses, fps: float) -> None:
    parents, children, _ = _tree(hand)
    num_bones = len(parents)
    rest_rot, rest_joints, rest_local = (a[0] for a in _kinematics(hand, hand.rest_state(1, dtype=torch.float64)
                                                                         .numpy()))
    _, _, local = _kinematics(hand, poses.states)
    mm = 1e-3  # glTF lengths are metres
    leaves = [b for b in range(num_bones) if not children[b]]
    nodes: List[Dict[str, Any]] = []
    rest_world = []  # (rotation, position) of every node at rest, for the inverse bind matrices
    for b in range(num_bones):
        p = parents[b]
        if p < 0:
            translation = rest_joints[0]
        else:  # the bone's base in its parent's frame (the parent's tip: (0, length, 0))
            translation = rest_rot[p].T @ (rest_joints[_base(parents, b)] - rest_joints[_base(parents, p)])
        kids = children[b] + ([num_bones + leaves.index(b)] if b in leaves else [])
        nodes.append({"name": hand.bone_names[b], "translation": (translation * mm).tolist(),
                      "rotation": _quat_xyzw(rest_local[b]).tolist(), "children": kids})
        rest_world.append((rest_rot[b], rest_joints[_base(parents, b)]))
    for b in leaves:
        tip = rest_rot[b].T @ (rest_joints[b + 1] - rest_joints[_base(parents, b)])
        nodes.append({"name": f"{hand.bone_names[b]}_tip", "translation": (tip * mm).tolist()})
        rest_world.append((rest_rot[b], rest_joints[b + 1]))
    bind = np.zeros((len(nodes), 4, 4))
    for n, (r, t) in enumerate(rest_world):
        bind[n, :3, :3], bind[n, :3, 3], bind[n, 3, 3] = r.T, -r.T @ (t * mm), 1.0
    times = np.arange(len(poses.frames)) / fps
    quats = _quat_xyzw(local)  # (F, NB, 4)
    # Sign-align consecutive keys so that every interpolation takes the short way.
    flips = np.cumprod(np.where((quats[1:] * quats[:-1]).sum(-1) < 0, -1.0, 1.0), axis=0)
    quats[1:] *= flips[..., None]
    animated = [b for b in range(num_bones) if bool(hand.mobility[b].any())]

    blob, views, accessors = bytearray(), [], []

    def accessor(values: np.ndarray, kind: str, bounds: bool = False) -> int:
        data = np.ascontiguousarray(values, dtype="<f4")
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": data.nbytes})
        blob.extend(data.tobytes())
        acc = {"bufferView": len(views) - 1, "componentType": 5126, "count": int(values.shape[0]), "type": kind}
        if bounds:  # required on an animation's input (the key times)
            flat = data.reshape(len(data), -1)
            acc["min"], acc["max"] = flat.min(0).tolist(), flat.max(0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    time_acc = accessor(times, "SCALAR", bounds=True)
    samplers = [{"input": time_acc, "output": accessor(poses.states[:, :3] * mm, "VEC3"), "interpolation": "LINEAR"}]
    channels = [{"sampler": 0, "target": {"node": 0, "path": "translation"}}]
    for b in animated:
        samplers.append({"input": time_acc, "output": accessor(quats[:, b], "VEC4"), "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": b, "path": "rotation"}})
    # Column-major 4x4, as glTF stores matrices.
    skin = {"joints": list(range(len(nodes))), "inverseBindMatrices": accessor(
        np.swapaxes(bind, -1, -2).reshape(len(nodes), 16), "MAT4")}
    for node in nodes:
        if not node.get("children", True):
            del node["children"]
    doc = {
        "asset": {"version": "2.0", "generator": "torchconic export"},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": nodes, "skins": [skin],
        "animations": [{"name": "poses", "samplers": samplers, "channels": channels}],
        "accessors": accessors, "bufferViews": views,
        "buffers": [{"byteLength": len(blob),
                     "uri": "data:application/octet-stream;base64," + base64.b64encode(bytes(blob)).decode()}],
        "extras": {"frames": poses.frames, "tracked": poses.tracked.tolist(), "fps": fps,
                   "units": "metres (torchconic's mm / 1000)"},
    }
    _write_text(path, json.dumps(doc, allow_nan=False))


# ------------------------------------------------------------------------------------ tables
def _write_csv(path: str, hand: HandModel, poses: _Poses) -> None:
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(["frame", "tracked"] + [f"{j}.{a}" for j in joint_names(hand) for a in "xyz"] + hand.dof_names)
    for f, frame in enumerate(poses.frames):
        numbers = np.concatenate([poses.joints[f].reshape(-1), poses.states[f]])
        writer.writerow([frame, int(poses.tracked[f])] + [repr(float(v)) for v in numbers])  # repr: exact floats
    _write_text(path, text.getvalue())


def _write_npz(path: str, hand: HandModel, poses: _Poses) -> None:
    tmp = path + ".tmp.npz"
    np.savez(tmp, frames=np.array(poses.frames, dtype=str), tracked=poses.tracked, states=poses.states,
             joints=poses.joints, joint_names=np.array(joint_names(hand)), dof_names=np.array(hand.dof_names))
    os.replace(tmp, path)


def _write_joints2d(path: str, out: str, hand: HandModel, poses: _Poses) -> None:
    data = read_run(out).get("data")
    if not isinstance(data, str):
        raise ExportError(f"{os.path.join(out, 'run.json')}: no data folder recorded; joints2d needs its cameras")
    cams_path = os.path.join(data, "cameras.json")
    if not os.path.isfile(cams_path):
        raise ExportError(f"{cams_path}: no such file (joints2d needs the run's cameras)")
    cameras = Cameras.load(cams_path).to(dtype=torch.float64)
    points = cameras.project_points(torch.as_tensor(poses.joints)).numpy()  # (F, J, C, 2)
    depth = np.einsum("cij,fkj->fkci", cameras.R.numpy(), poses.joints)[..., 2] + cameras.t.numpy()[:, 2]
    behind = depth <= 0  # (F, J, C)

    def listed(p: np.ndarray, c: int) -> List[List[Optional[List[float]]]]:
        return [[None if behind[f, j, c] else p[f, j].tolist() for j in range(p.shape[1])] for f in range(p.shape[0])]

    per_camera = {}
    for c, name in enumerate(cameras.names):
        entry = {"width": cameras.width, "height": cameras.height, "points": listed(points[:, :, c], c)}
        if cameras.dist is not None:
            import cv2  # the app's dependency; only needed for distortion

            rvec, _ = cv2.Rodrigues(cameras.R[c].numpy())
            raw, _ = cv2.projectPoints(poses.joints.reshape(-1, 1, 3), rvec, cameras.t[c].numpy(),
                                       cameras.K[c].numpy(), cameras.dist[c].numpy())
            entry["distorted"] = listed(raw.reshape(points.shape[0], points.shape[1], 2), c)
        per_camera[name] = entry
    doc = {"format": "torchconic-joints2d", "version": 1, "units": "pixels",
           "convention": "OpenCV: u right, v down, pixel (row i, column j) centred at (j, i); points: undistorted "
                         "images (pinhole), distorted: the original images; null: behind the camera",
           "joints": joint_names(hand), "frames": poses.frames, "tracked": poses.tracked.tolist(),
           "cameras": per_camera}
    _write_text(path, json.dumps(doc, allow_nan=False))


def _write_text(path: str, text: str) -> None:
    """Write ``path`` atomically (a reader never sees half a file)."""
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


# ------------------------------------------------------------------------------------ entry
def _read_poses(out: str, hand: HandModel, smooth: Optional[str], fps: float,
                smooth_params: Optional[Dict[str, Any]]) -> _Poses:
    records = read_fit_poses(out, ExportError, "export")
    poses_path = os.path.join(out, "poses.jsonl")
    if any(len(r["state"]) != hand.num_dof or len(r["joints"]) != hand.num_joints for r in records):
        raise ExportError(f"{poses_path}: states / joints do not match the hand ({hand.num_dof} DOF, "
                          f"{hand.num_joints} joints); export with the run's hand")
    if smooth is not None:
        params = dict(smooth_params or {})
        if smooth == "one-euro":
            params.setdefault("fps", fps)
        records = smooth_records(records, smooth, hand, **params)
    return _Poses([r["frame"] for r in records], np.array([r["tracked"] for r in records], dtype=bool),
                  np.array([r["state"] for r in records], dtype=np.float64),
                  np.array([r["joints"] for r in records], dtype=np.float64))


def export_run(out: str, format: str, path: Optional[str] = None, smooth: Optional[str] = None,
               hand: Optional[HandModel] = None, fps: float = 25.0,
               smooth_params: Optional[Dict[str, Any]] = None) -> List[str]:
    """Export the poses of the run folder ``out`` (module docstring); ``OUT/poses.jsonl`` is only read.

    Args:
        out: a run folder (``torchconic fit``'s OUT: ``poses.jsonl``, ``run.json``).
        format: one of :data:`EXPORT_FORMATS`.
        path: the file to write (parent folders created); None: ``OUT/export/poses.<ext>``, or
            ``OUT/export/poses_smoothed.<method>.<ext>`` when smoothing (ext: ``bvh``, ``gltf``,
            ``csv``, ``npz``, ``joints2d.json``).
        smooth: None, or one of :data:`~torchconic.app.smoothing.SMOOTHERS` applied first (its defaults).
        hand: None: the run's hand (``run.json``'s ``hand``, else the default hand).
        fps: frames per second of the animation (BVH frame time, glTF key times, one-euro's rate).
        smooth_params: parameters of the smoother (:data:`~torchconic.app.smoothing.SMOOTHER_DEFAULTS`).

    Returns:
        the paths written (one file).

    Raises:
        ExportError: unknown format or smoother, no or empty ``poses.jsonl``, poses of another hand, a
            bad fps, joints2d without the run's cameras; PoseFileError / CameraFileError / RunError:
            a malformed file, named.
    """
    if format not in EXPORT_FORMATS:
        raise ExportError(f"{out}: unknown export format {format!r}; expected one of {', '.join(EXPORT_FORMATS)}")
    if smooth is not None and smooth not in SMOOTHERS:
        raise ExportError(f"{out}: unknown smoothing method {smooth!r}; expected one of {', '.join(SMOOTHERS)}")
    if not (isinstance(fps, (int, float)) and 0 < fps < math.inf):
        raise ExportError(f"{out}: fps must be positive and finite, got {fps!r}")
    hand = run_hand(out) if hand is None else hand
    poses = _read_poses(out, hand, smooth, float(fps), smooth_params)
    if path is None:
        stem = "poses" if smooth is None else f"poses_smoothed.{smooth}"
        path = os.path.join(out, "export", f"{stem}.{_EXTENSIONS[format]}")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if format == "bvh":
        _write_bvh(path, hand, poses, float(fps))
    elif format == "gltf":
        _write_gltf(path, hand, poses, float(fps))
    elif format == "csv":
        _write_csv(path, hand, poses)
    elif format == "npz":
        _write_npz(path, hand, poses)
    else:
        _write_joints2d(path, out, hand, poses)
    return [path]
