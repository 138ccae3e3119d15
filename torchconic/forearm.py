"""A forearm for a hand model: two bones, one long ellipsoid and two wrist DOFs appended to a hand.

Real silhouettes hold the forearm, the model's hand does not. :func:`with_forearm` gives the
same hand with a forearm attached at the root (the wrist), for rendering data that looks like a
real recording (``scripts/forearm.py``) or for tracking with the forearm in the model.

Everything of the hand comes first and keeps its meaning: its bones, ellipsoids, state entries
and joints in the same order, so for a hand with ``D`` state entries and ``J`` joints,
``with_forearm(hand).joints(x)[:, :J] == hand.joints(x[:, :D])`` whatever ``x[:, D:]`` is.
Appended after them:

* bone ``forearm_mount``: fixed, the root bone's length, turned by 180 degrees about the root
  bone's local ``z`` (rest rotation ``[0, 0, pi/2]``, half-angle): it starts at the root bone's
  far end and comes back along the root bone to the root joint, so that the forearm pivots there.
  It carries no ellipsoid; its joint (``J``) coincides with the root joint.
* bone ``forearm``: ``length_mm`` long, from the root joint away from the fingers (along the root
  bone's ``-y``; for the default hand 1.4 degrees from the axis from the middle knuckle through the
  wrist), with mobility ``[1, 0, 1]``: state entries ``D`` = ``forearm.rx`` (wrist flexion; positive
  tips the forearm towards the palm's side, i.e. the hand bends back relative to the forearm:
  dorsal extension) and ``D + 1`` = ``forearm.rz`` (wrist deviation; positive moves the forearm towards the
  thumb's side, i.e. ulnar deviation for a right hand), both 0 at rest and limited to +-35 and +-15
  half-angle degrees (+-70 degrees of flexion, +-30 of deviation; a state entry is half the angle,
  eq. 5). Its joint (``J + 1``) is the elbow.
* one ellipsoid on ``forearm``: from 10% of the forearm's length inside the palm (the
  ellipsoid's round end must meet the palm's, or the silhouette shows a neck at the wrist) to the
  elbow; radii across 1.2 times the root bone's widest ellipsoid's ``x`` and ``z`` radii (a
  forearm is a little wider than the base of the palm) unless ``radii_mm`` gives them.

Why two bones: a child bone starts at its parent's far end (eq. 9), and the root bone ends
inside the palm; a single bone turned by 180 degrees there would pivot inside the palm and, worse,
near a half turn the bone's direction changes to first order with one rotation-vector entry only
(the mobile entries replace entries of that one rotation vector), so two mobile entries would not
give flexion and deviation. The mount turns once, the forearm's own
rotation stays near the identity.
"""
from __future__ import annotations

import copy
import math
from typing import Optional, Sequence

import torch

from .errors import TorchconicError
from .hand import HandModel

__all__ = ["FOREARM_BONES", "FOREARM_LIMITS", "with_forearm"]

FOREARM_BONES = ("forearm_mount", "forearm")
# Half-angle radians (eq. 5): +-70 degrees of wrist flexion, +-30 degrees of deviation.
FOREARM_LIMITS = ((-math.radians(35.0), math.radians(35.0)), (-math.radians(15.0), math.radians(15.0)))
OVERLAP = 0.1  # of the forearm's length: how far its ellipsoid reaches into the palm
WIDER = 1.2  # the forearm's radii across, in units of the root bone's widest ellipsoid's
MAX_AXIS_DEG = 45.0  # the fingers must point within this of the root bone's +y for "away" to mean -y


def _finger_axis_deg(hand: HandModel) -> float:
    """Angle (degrees) between the root bone's +y and the direction from the root joint to the mean
    of the other rest joints (where the fingers point), in the rest pose."""
    x = hand.rest_state(1, dtype=torch.float64)
    joints = hand.joints(x)[0]
    towards = joints[1:].mean(0) - joints[0]
    axis = hand.bone_poses(x).rotations[0, 0, :, 1]
    cosine = float(towards @ axis / towards.norm().clamp_min(1e-12))
    return math.degrees(math.acos(max(-1.0, min(1.0, cosine))))


def with_forearm(hand: HandModel, length_mm: float = 250.0, radii_mm: Optional[Sequence[float]] = None) -> HandModel:
    """The same hand with a forearm appended (see the module docstring for what is added and where).

    Args:
        hand: a :class:`~torchconic.hand.HandModel` without bones named ``forearm_mount`` / ``forearm``;
            ``D = hand.num_dof`` state entries, ``J = hand.num_joints`` joints.
        length_mm: the forearm's length from the wrist (the root joint) to the elbow.
        radii_mm: the forearm ellipsoid's two radii across, ``(x, z)`` in the root bone's frame
            (across the palm, and through it); None: 1.2 times the root bone's widest ellipsoid's.

    Returns:
        a :class:`~torchconic.hand.HandModel` with ``D + 2`` state entries (``forearm.rx``,
        ``forearm.rz`` last), ``J + 2`` joints and one more ellipsoid (last); same handedness.

    Raises:
        TorchconicError: a bad length or radii, a hand that has a forearm already, or whose fingers
            do not point along its root bone's +y (then "away from the fingers" is not -y).

    Example:
        >>> arm = with_forearm(HandModel.default())
        >>> arm.num_dof, arm.num_joints, arm.dof_names[-2:]
        (28, 28, ['forearm.rx', 'forearm.rz'])
    """
    if not (isinstance(length_mm, (int, float)) and math.isfinite(length_mm) and length_mm > 0):
        raise TorchconicError(f"with_forearm: length_mm must be a positive number, got {length_mm!r}")
    if any(name in hand.bone_names for name in FOREARM_BONES):
        raise TorchconicError("with_forearm: the hand has a forearm already (a bone named forearm_mount or forearm)")
    off = _finger_axis_deg(hand)
    if off > MAX_AXIS_DEG:
        raise TorchconicError(f"with_forearm: the fingers point {off:.0f} degrees from the root bone's +y "
                              f"(need <= {MAX_AXIS_DEG:g}), so the forearm's direction is not defined")
    own = hand.ellipsoid_bone == 0
    if radii_mm is None:
        if bool(own.any()):
            radii = hand.ellipsoid_radii[own]
            across = [WIDER * float(radii[:, 0].max()), WIDER * float(radii[:, 2].max())]
        else:  # a root bone without ellipsoids: a quarter of its length, or at least 10 mm
            across = [max(10.0, 0.25 * float(hand.lengths[0]))] * 2
    else:
        across = [float(r) for r in radii_mm]
        if len(across) != 2 or not all(math.isfinite(r) and r > 0 for r in across):
            raise TorchconicError(f"with_forearm: radii_mm must be two positive numbers (x, z), got {radii_mm!r}")
    spec = copy.deepcopy(hand.to_dict())
    root = spec["bones"][0]["name"]
    spec["bones"] += [
        {"name": "forearm_mount", "parent": root, "length": float(hand.lengths[0]), "mobility": [0, 0, 0],
         "rest_rotation": [0.0, 0.0, math.pi / 2]},
        {"name": "forearm", "parent": "forearm_mount", "length": float(length_mm), "mobility": [1, 0, 1],
         "rest_rotation": [0.0, 0.0, 0.0], "limits": [list(pair) for pair in FOREARM_LIMITS]},
    ]
    # From OVERLAP * length inside the palm to the elbow: centre (1 - OVERLAP) L / 2 from the wrist,
    # i.e. -OVERLAP L / 2 from the bone's centre at L / 2.
    half = 0.5 * (1.0 + OVERLAP) * length_mm
    spec["ellipsoids"].append({"bone": "forearm", "radii": [across[0], half, across[1]],
                               "translation": [0.0, -0.5 * OVERLAP * length_mm, 0.0], "rotation": [0.0, 0.0, 0.0]})
    spec.pop("dof", None)  # recomputed from the bones' mobility
    description = spec.get("description")
    spec["description"] = ((description + " " if isinstance(description, str) else "")
                           + f"With a {length_mm:g} mm forearm (torchconic.forearm.with_forearm).")
    return HandModel(spec, source="hand with forearm")
