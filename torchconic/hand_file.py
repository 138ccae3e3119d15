"""The hand data file: a JSON description of a bone tree and its ellipsoids, parsed and written.

The format is the one of ``torchconic/data/default_hand.json`` (its ``conventions`` entry and
the README describe each field). :func:`parse_hand_spec` checks a parsed description field by
field and returns plain lists for :class:`~torchconic.hand.HandModel`; :func:`hand_to_spec`
is its inverse; :func:`read_hand_file` reads a file through the project's one JSON reader
(:mod:`torchconic.jsonfile`). Every problem raises :class:`HandFileError` with one line naming
the file and the field, e.g. ``hand.json: bones[3].length: expected a positive finite number, got -2``.

``"handedness": "right" | "left"`` (optional, default ``"right"``, so files without it load as
before) says which hand the file describes; :func:`mirror_hand_spec` turns one into the other by
the reflection ``M = diag(-1, 1, 1)`` through the hand's ``x = 0`` plane (for the default hand the
plane through the wrist and the middle finger, palm and fingers in it: the thumb goes from ``+x``
to ``-x``). Every bone frame ``F`` becomes ``M F M`` (a proper rotation again), so each bone still
lies along its local ``+y``, and a rotation ``R(v)`` becomes ``M R(v) M = R(-M v)``: a rotation
vector ``(x, y, z)`` becomes ``(x, -y, -z)``. Positions and ellipsoid translations ``(x, y, z)``
become ``(-x, y, z)``; radii stay. The state keeps its entries and names: an ``rx`` entry
(flexion) keeps its sign and meaning, ``ry`` / ``rz`` entries (abduction, wrist deviation) and
their limits change sign (``[lo, hi]`` -> ``[-hi, -lo]``), and the root's ``x`` position too
(:func:`mirror_state_signs`).
"""
from __future__ import annotations

import math
import os
from typing import Any, Dict, List

from .errors import InputFileError
from .jsonfile import is_number, numbers, read_json, shown

__all__ = ["FORMAT", "HANDEDNESS", "HandFileError", "dof_names", "hand_to_spec", "mirror_hand_spec",
           "mirror_state_signs", "parse_hand_spec", "read_hand_file"]

FORMAT = "torchconic-hand"
HANDEDNESS = ("right", "left")
_MIRRORED = "Mirror image (through x = 0) of: "  # prefix of a mirrored hand's description


class HandFileError(InputFileError):
    """A hand data file is missing or malformed; the message is one line naming the field."""


def _vector(value: Any, where: str, size: int, positive: bool = False) -> List[float]:
    """A list of ``size`` finite numbers (the project's one validator, :func:`~torchconic.jsonfile.numbers`)."""
    values = numbers(value, (size,), where, HandFileError).tolist()
    if positive and min(values) <= 0:
        raise HandFileError(f"{where}: every entry must be positive, got {shown(value)}")
    return values


def _positive(value: Any, where: str) -> float:
    if not is_number(value) or value <= 0:
        raise HandFileError(f"{where}: expected a positive finite number, got {shown(value)}")
    return float(value)


def dof_names(bones: List[str], mobility: List[List[int]]) -> List[str]:
    """Names of the reduced state's entries: the root position, then each bone's mobile axes."""
    return ["position_x", "position_y", "position_z"] + [
        f"{name}.r{axis}" for name, mob in zip(bones, mobility) for axis, m in zip("xyz", mob) if m
    ]


def _limits(value: Any, count: int, where: str) -> List[List[float]]:
    """``count`` [lower, upper] pairs (one per mobile entry); unlimited when absent."""
    if value is None:
        return [[-math.inf, math.inf]] * count
    if not isinstance(value, list) or len(value) != count:
        raise HandFileError(f"{where}: expected {count} [lower, upper] pairs (one per mobile entry), got {shown(value)}")
    # null on either side means unbounded on that side
    pairs = [_vector([(-1) ** (k + 1) * 1e308 if b is None else b for k, b in enumerate(v)] if isinstance(v, list) else v,
                     f"{where}[{i}]", 2) for i, v in enumerate(value)]
    pairs = [[-math.inf if lo <= -1e308 else lo, math.inf if hi >= 1e308 else hi] for lo, hi in pairs]
    for i, (lo, hi) in enumerate(pairs):
        if not lo < hi:
            raise HandFileError(f"{where}[{i}]: need lower < upper, got {shown([lo, hi])}")
    return pairs


def _get(entry: Dict[str, Any], key: str, where: str, default: Any = KeyError) -> Any:
    """``entry[key]``; ``where`` ends with ':' at the top level ("file:") and names an entry below it."""
    if key not in entry:
        if default is KeyError:
            raise HandFileError(f"{where}{' ' if where.endswith(':') else '.'}{key}: missing")
        return default
    return entry[key]


def parse_hand_spec(spec: Any, source: str) -> Dict[str, Any]:
    """Validate a hand description and return its fields as plain Python lists."""
    if not isinstance(spec, dict):
        raise HandFileError(f"{source}: expected a JSON object at the top level")
    if spec.get("format", FORMAT) != FORMAT:
        raise HandFileError(f"{source}: format: expected '{FORMAT}', got {spec.get('format')!r}")
    bones = _get(spec, "bones", f"{source}:")
    if not isinstance(bones, list) or not bones:
        raise HandFileError(f"{source}: bones: expected a non-empty list")
    names: List[str] = []
    parents, lengths, mobility, rest, limits = [], [], [], [], []
    for b, bone in enumerate(bones):
        where = f"{source}: bones[{b}]"
        if not isinstance(bone, dict):
            raise HandFileError(f"{where}: expected an object")
        name = _get(bone, "name", where)
        if not isinstance(name, str) or not name or name in names:
            raise HandFileError(f"{where}.name: expected a new non-empty string, got {shown(name)}")
        parent = _get(bone, "parent", where)
        if parent is None:
            if b != 0:
                raise HandFileError(f"{where}.parent: only the first bone may be the root (null)")
            parents.append(-1)
        elif parent in names:
            parents.append(names.index(parent))
        else:
            raise HandFileError(f"{where}.parent: {shown(parent)} is not a bone listed before it")
        if b == 0 and parent is not None:
            raise HandFileError(f"{where}.parent: the first bone must be the root (null)")
        lengths.append(_positive(_get(bone, "length", where), f"{where}.length"))
        mob = _get(bone, "mobility", where)
        if not (isinstance(mob, list) and len(mob) == 3 and all(type(m) is int and m in (0, 1) for m in mob)):
            raise HandFileError(f"{where}.mobility: expected three entries, each 0 or 1, got {shown(mob)}")
        mobility.append([int(m) for m in mob])
        rest.append(_vector(_get(bone, "rest_rotation", where, [0.0, 0.0, 0.0]), f"{where}.rest_rotation", 3))
        limits.extend(_limits(_get(bone, "limits", where, None), sum(mobility[-1]), f"{where}.limits"))
        names.append(name)
    ellipsoids = _get(spec, "ellipsoids", f"{source}:")
    if not isinstance(ellipsoids, list) or not ellipsoids:
        raise HandFileError(f"{source}: ellipsoids: expected a non-empty list")
    e_bone, e_radii, e_trans, e_rot = [], [], [], []
    for e, ell in enumerate(ellipsoids):
        where = f"{source}: ellipsoids[{e}]"
        if not isinstance(ell, dict):
            raise HandFileError(f"{where}: expected an object")
        bone = _get(ell, "bone", where)
        if bone not in names:
            raise HandFileError(f"{where}.bone: {shown(bone)} is not a bone of this hand")
        e_bone.append(names.index(bone))
        e_radii.append(_vector(_get(ell, "radii", where), f"{where}.radii", 3, positive=True))
        e_trans.append(_vector(_get(ell, "translation", where, [0.0, 0.0, 0.0]), f"{where}.translation", 3))
        e_rot.append(_vector(_get(ell, "rotation", where, [0.0, 0.0, 0.0]), f"{where}.rotation", 3))
    handedness = spec.get("handedness", "right")
    if handedness not in HANDEDNESS:
        raise HandFileError(f"{source}: handedness: expected 'right' or 'left', got {shown(handedness)}")
    position = _vector(_get(spec, "rest_position", f"{source}:", [0.0, 0.0, 0.0]), f"{source}: rest_position", 3)
    dof = spec.get("dof")
    if dof is not None:
        expected = dof_names(names, mobility)
        if dof != expected:
            raise HandFileError(f"{source}: dof: does not match the bones' mobility; expected {shown(expected)}...")
    return dict(
        names=names, parents=parents, lengths=lengths, mobility=mobility, rest=rest, position=position, limits=limits,
        handedness=handedness,
        e_bone=e_bone, e_radii=e_radii, e_trans=e_trans, e_rot=e_rot, extra={
            k: v for k, v in spec.items() if k not in ("bones", "ellipsoids", "rest_position", "dof", "handedness")
        },
    )


def read_hand_file(path: "str | os.PathLike") -> Dict[str, Any]:
    """The JSON object of a hand file (checked by :func:`parse_hand_spec` when a hand is built from it).

    Raises:
        HandFileError: the file is missing, unreadable or not JSON.
    """
    return read_json(path, HandFileError)


def hand_to_spec(hand) -> Dict[str, Any]:
    """The JSON-ready description of a :class:`~torchconic.hand.HandModel`, the inverse of :func:`parse_hand_spec`."""
    names = hand.bone_names
    limits = iter(hand.rotation_limits.tolist())
    bones = []
    for n, p, s, m, r in zip(names, hand.parents.tolist(), hand.lengths.tolist(), hand.mobility.int().tolist(),
                             hand.rest_rotations.tolist()):
        bone = {"name": n, "parent": None if p < 0 else names[p], "length": s, "mobility": m, "rest_rotation": r}
        own = [[v if math.isfinite(v) else None for v in next(limits)] for _ in range(sum(m))]
        if any(v is not None for pair in own for v in pair):
            bone["limits"] = own
        bones.append(bone)
    ellipsoids = [
        {"bone": names[b], "radii": r, "translation": t, "rotation": q}
        for b, r, t, q in zip(
            hand.ellipsoid_bone.tolist(), hand.ellipsoid_radii.tolist(),
            hand.ellipsoid_translation.tolist(), hand.ellipsoid_rotation.tolist(),
        )
    ]
    # "handedness" only for a left hand: a right hand's description (and run.json's digest of it) stays as before.
    side = {"handedness": "left"} if hand.handedness == "left" else {}
    return {**hand._extra, "format": FORMAT, **side, "rest_position": hand.rest_position.tolist(),
            "dof": hand.dof_names, "bones": bones, "ellipsoids": ellipsoids}


def _negated(value: float) -> float:
    return 0.0 - value  # not -value: a zero stays 0.0, not -0.0, in the written file


def _mirror_rotation(v: List[float]) -> List[float]:
    """``M R(v) M = R(-M v)`` for ``M = diag(-1, 1, 1)``: ``(x, y, z) -> (x, -y, -z)``."""
    return [v[0], _negated(v[1]), _negated(v[2])]


def _mirror_point(v: List[float]) -> List[float]:
    return [_negated(v[0]), v[1], v[2]]


def _mirror_limits(limits: List[Any], mobility: List[int]) -> List[Any]:
    """Each mobile entry's [lower, upper]: kept for x (flexion), ``[-upper, -lower]`` for y and z."""
    axes = [a for a in range(3) if mobility[a]]
    flip = lambda b: None if b is None else _negated(b)  # noqa: E731 (null: unbounded on that side)
    return [pair if axis == 0 else [flip(pair[1]), flip(pair[0])] for axis, pair in zip(axes, limits)]


def mirror_hand_spec(spec: Dict[str, Any], source: str = "hand") -> Dict[str, Any]:
    """The mirror image of a hand description through its ``x = 0`` plane (see the module docstring):
    a right hand becomes a left one and back; mirroring twice gives the description back.

    Raises:
        HandFileError: ``spec`` is not a valid description (checked by :func:`parse_hand_spec`).
    """
    p = parse_hand_spec(spec, source)
    # Only the fields given are rewritten (a missing one is zero, its own mirror image), so that mirroring
    # twice gives the description back as it was.
    bones = []
    for bone in spec["bones"]:
        mirrored = dict(bone)
        if "rest_rotation" in bone:
            mirrored["rest_rotation"] = _mirror_rotation(list(bone["rest_rotation"]))
        if bone.get("limits") is not None:
            mirrored["limits"] = _mirror_limits(bone["limits"], bone["mobility"])
        bones.append(mirrored)
    ellipsoids = []
    for ellipsoid in spec["ellipsoids"]:
        mirrored = dict(ellipsoid)
        if "translation" in ellipsoid:
            mirrored["translation"] = _mirror_point(list(ellipsoid["translation"]))
        if "rotation" in ellipsoid:
            mirrored["rotation"] = _mirror_rotation(list(ellipsoid["rotation"]))
        ellipsoids.append(mirrored)
    out = {**spec, "handedness": "left" if p["handedness"] == "right" else "right", "bones": bones,
           "ellipsoids": ellipsoids}
    if "rest_position" in spec:
        out["rest_position"] = _mirror_point(list(spec["rest_position"]))
    description = spec.get("description")
    if isinstance(description, str):
        out["description"] = (description[len(_MIRRORED):] if description.startswith(_MIRRORED)
                              else _MIRRORED + description)
    return out


def mirror_state_signs(mobility: List[List[int]]) -> List[float]:
    """The factor of each state entry that maps a pose to its mirror image (state layout of
    :func:`dof_names`): ``-1`` for the root's x position and every ``ry`` / ``rz`` entry, ``+1`` else."""
    return [-1.0, 1.0, 1.0] + [1.0 if axis == 0 else -1.0 for mob in mobility for axis in range(3) if mob[axis]]
