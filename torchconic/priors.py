"""Priors that remove impossible answers: an interpenetration penalty between the hand's parts.

Binary silhouettes of a closed fist are explained by many poses, some with fingers passing
through each other or through the palm (docs/model.md section 7). :class:`Interpenetration`
adds residuals that are zero for a hand whose parts do not overlap and grow with the depth of
an overlap, with their exact Jacobian, so that Gauss-Newton / LM (eq. 3) minimise

    cost(x) = sum_pixels r_pixel(x)^2 + sum_pairs p_pair(x)^2

:class:`PenalizedModel` adds any such prior to a model's normal equations (``J^T J``,
``J^T r`` and the cost), so every solver of :mod:`torchconic.solvers` uses it unchanged.

**The proxy.** Each ellipsoid is stood in for by spheres fixed in its bone: one at its centre
with its middle semi-axis as radius, and for an elongated one (longest semi-axis ``a`` more
than 1.5 times the middle ``rho``) two more at ``+-a/2`` along its long axis with radius
``rho * sqrt(3) / 2`` (the ellipsoid's cross-section there). A pair of spheres of different
*parts* (each finger is a part, the immobile bones together are the palm, see
:func:`part_of_bones`), on bones that are not parent and child (a joint's two sides touch by
construction), penetrates by ``rho_a + rho_b - |c_a - c_b|``. Pairs that already overlap at the
rest pose are allowed that overlap (the model's knuckles touch their neighbours), so the
residual is

    p = weight * max(0, rho_a + rho_b - |c_a - c_b| - allowed)

in mm times ``weight``. Its derivative, where positive, is ``-weight * u^T (dc_a/dx - dc_b/dx)``
with ``u`` the unit vector from ``c_b`` to ``c_a`` and ``dc/dx`` the sphere centre's derivative
through the kinematic chain (eq. 30 with the sphere's offset in place of the ellipsoid's); the
hinge is not differentiable where p = 0, and there the zero branch is taken (as for the joint
limits, a Gauss-Newton step then sees the penalty once it is active).
"""
from __future__ import annotations

import math
from typing import Any, Dict, List, Tuple

import torch
from torch import Tensor

from .check import check_shape
from .errors import TorchconicError
from .rotations import rotvec_to_rotmat

__all__ = ["Interpenetration", "PenalizedModel", "TemporalPrior", "part_of_bones"]

_ELONGATED = 1.5  # longest / middle semi-axis beyond which an ellipsoid gets three spheres


def part_of_bones(hand) -> List[int]:
    """The part of every bone: the index of its finger's first bone, or -1 for the palm.

    A finger is a maximal chain of mobile bones below the root (as in
    :func:`~torchconic.multistart.finger_groups`): a mobile non-root bone belongs to its topmost
    mobile ancestor below an immobile bone or the root. The root and immobile bones are the palm.
    """
    parents = hand.parents.tolist()
    mobile = hand.mobility.any(-1).tolist()
    parts = []
    for bone in range(len(parents)):
        if bone == 0 or not mobile[bone]:
            parts.append(-1)
            continue
        while parents[bone] > 0 and mobile[parents[bone]]:
            bone = parents[bone]
        parts.append(bone)
    return parts


class Interpenetration:
    """The interpenetration penalty of a hand (see the module docstring).

    Args:
        hand: the :class:`~torchconic.hand.HandModel`.
        weight: residual per mm of penetration (the pixel residuals are in [0, 1] each: a weight
            of 1 makes a 1 mm overlap cost as much as one wrong pixel).

    Attributes:
        sphere_bone: (S,) long, the bone of each proxy sphere.
        sphere_offset: (S, 3) its centre in its bone's frame (mm).
        sphere_radius: (S,) its radius (mm).
        pairs: (P, 2) long, the sphere pairs checked.
        allowed: (P,) the overlap each pair is allowed (its overlap at the rest pose, or 0).
    """

    def __init__(self, hand, weight: float = 1.0):
        if not (isinstance(weight, (int, float)) and math.isfinite(weight) and weight >= 0):
            raise TorchconicError(f"Interpenetration: weight must be a finite number >= 0, got {weight!r}")
        self.hand, self.weight = hand, float(weight)
        f64 = torch.float64
        radii = hand.ellipsoid_radii.to(f64).cpu()  # (E, 3) semi-axes in the ellipsoid's own frame
        # (E, 3, 3) its axes in the bone frame, from the hand file's half-angle rotation vectors (eq. 5)
        rotation = rotvec_to_rotmat(hand.ellipsoid_rotation.to(f64).cpu())
        translation = hand.ellipsoid_translation.to(f64).cpu()
        bones, offsets, spheres = [], [], []
        for e in range(radii.shape[0]):
            order = radii[e].argsort()
            a, rho = float(radii[e, order[2]]), float(radii[e, order[1]])
            axis = rotation[e][:, order[2]]
            steps = [(0.0, rho)]
            if a > _ELONGATED * rho:
                steps += [(s * a / 2, rho * math.sqrt(3) / 2) for s in (-1.0, 1.0)]
            for along, r in steps:
                bones.append(int(hand.ellipsoid_bone[e]))
                offsets.append(translation[e] + along * axis)
                spheres.append(r)
        self.sphere_bone = torch.tensor(bones, dtype=torch.long)
        self.sphere_offset = torch.stack(offsets)
        self.sphere_radius = torch.tensor(spheres, dtype=f64)
        parts = torch.tensor(part_of_bones(hand))[self.sphere_bone]
        parents = hand.parents.cpu()
        a, b = torch.triu_indices(len(bones), len(bones), 1)
        ba, bb = self.sphere_bone[a], self.sphere_bone[b]
        adjacent = (parents[ba] == bb) | (parents[bb] == ba) | (ba == bb)
        keep = (parts[a] != parts[b]) & ~adjacent
        self.pairs = torch.stack([a[keep], b[keep]], -1)
        rest = hand.rest_state(1, dtype=f64).to(hand.parents.device)
        # 1e-6 mm of slack: the rest pose's own overlaps, recomputed, must not round into a penalty.
        overlap = self._overlap(self._centres(rest).cpu())[0]
        self.allowed = torch.where(overlap > 0, overlap + 1e-6, torch.zeros_like(overlap))

    # ------------------------------------------------------------------ geometry
    def _local(self, like: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        dev, dt = like.device, like.dtype
        return (self.sphere_bone.to(dev), self.sphere_offset.to(dev, dt), self.sphere_radius.to(dev, dt),
                self.pairs.to(dev))

    def _centres(self, x: Tensor) -> Tensor:
        """(B, S, 3) world sphere centres of states ``x`` (B, D)."""
        bone, offset, *_ = self._local(x)
        poses = self.hand.bone_poses(x)
        return poses.centers[:, bone] + (poses.rotations[:, bone] @ offset[..., None])[..., 0]

    def _overlap(self, centres: Tensor) -> Tensor:
        """(B, P) ``rho_a + rho_b - |c_a - c_b|`` of every pair (before the allowance)."""
        _, _, radius, pairs = self._local(centres)
        gap = (centres[:, pairs[:, 0]] - centres[:, pairs[:, 1]]).norm(dim=-1)
        return radius[pairs].sum(-1) - gap

    def residuals(self, x: Tensor) -> Tensor:
        """(B, P) penalty residuals ``p >= 0`` of states ``x`` (B, D), in weighted mm."""
        check_shape(x, ["B", str(self.hand.num_dof)], "state")
        allowed = self.allowed.to(x)
        return self.weight * (self._overlap(self._centres(x)) - allowed).clamp_min(0)

    def residuals_and_jacobian(self, x: Tensor) -> Tuple[Tensor, Tensor]:
        """``p`` (B, P) and its exact Jacobian ``dp/dx`` (B, P, D) (see the module docstring)."""
        check_shape(x, ["B", str(self.hand.num_dof)], "state")
        bone, offset, radius, pairs = self._local(x)
        allowed = self.allowed.to(x)
        poses, d_poses = self.hand.bone_pose_tangents(x)
        centres = poses.centers[:, bone] + (poses.rotations[:, bone] @ offset[..., None])[..., 0]  # (B, S, 3)
        # eq. (30) for a point fixed in its bone: d_c = d_(bone centre) + d_R @ offset.
        d_centres = d_poses.centers[:, bone] + (d_poses.rotations[:, bone] @ offset[:, None, :, None])[..., 0]
        diff = centres[:, pairs[:, 0]] - centres[:, pairs[:, 1]]  # (B, P, 3)
        gap = diff.norm(dim=-1)
        p = self.weight * (radius[pairs].sum(-1) - gap - allowed).clamp_min(0)
        active = p > 0
        unit = diff / gap.clamp_min(torch.finfo(x.dtype).tiny)[..., None]
        d_diff = d_centres[:, pairs[:, 0]] - d_centres[:, pairs[:, 1]]  # (B, P, D, 3)
        jac = -self.weight * (d_diff @ unit[..., None])[..., 0]  # (B, P, D)
        return p, torch.where(active[..., None], jac, torch.zeros_like(jac))

    # ------------------------------------------------------------------ least-squares terms
    def cost(self, x: Tensor) -> Tensor:
        """(B,) ``sum p^2``."""
        return self.residuals(x).square().sum(-1)

    def normal_equations(self, x: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """The penalty's ``J^T J`` (B, D, D), ``J^T r`` (B, D) and cost (B,), in the solvers' convention
        (residual ``r = 0 - p``, ``J = dp/dx``: see :mod:`torchconic.solvers`)."""
        p, jac = self.residuals_and_jacobian(x)
        return jac.transpose(-1, -2) @ jac, -(jac.transpose(-1, -2) @ p[..., None])[..., 0], p.square().sum(-1)


class PenalizedModel:
    """A least-squares model plus priors: costs and normal equations summed (see the module docstring).

    Args:
        model: a :class:`~torchconic.solvers.LeastSquaresModel` (e.g. a
            :class:`~torchconic.renderer.SilhouetteRenderer`); its ``hand`` is passed on.
        priors: objects with ``cost(x)`` (B,) and ``normal_equations(x)`` -> ``JtJ, Jtr, cost``
            over the same state (e.g. :class:`Interpenetration`).

    Example:
        >>> model = PenalizedModel(renderer, Interpenetration(renderer.hand, weight=1.0))
        >>> result = tc.fit(model, target, init, method="lm")
    """

    def __init__(self, model: Any, *priors: Any):
        for prior in priors:
            if not (hasattr(prior, "cost") and hasattr(prior, "normal_equations")):
                raise TorchconicError(f"PenalizedModel: a prior needs cost() and normal_equations(), got "
                                      f"{type(prior).__name__}")
        self.model, self.priors = model, priors
        if hasattr(model, "hand"):
            self.hand = model.hand

    def cost(self, x: Tensor, target) -> Tensor:
        """(B,) the model's cost plus every prior's."""
        cost = self.model.cost(x, target)
        for prior in self.priors:
            cost = cost + prior.cost(x).to(cost)
        return cost

    def normal_equations(self, x: Tensor, target) -> Tuple[Tensor, Tensor, Tensor]:
        """The model's ``JtJ`` (B, n, n), ``Jtr`` (B, n) and cost (B,) plus every prior's."""
        JtJ, Jtr, cost = self.model.normal_equations(x, target)
        for prior in self.priors:
            A, g, c = prior.normal_equations(x)
            JtJ, Jtr, cost = JtJ + A.to(JtJ), Jtr + g.to(Jtr), cost + c.to(cost)
        return JtJ, Jtr, cost



class TemporalPrior:
    """A pull towards a predicted state (a motion model's), ``p = w * (x - prediction)``, per entry.

    Silhouettes leave some motions unseen (a finger folded behind the palm in every view), and
    there the data term is flat: without a prior such an entry drifts wherever rounding and the
    profile's bias take it. This residual keeps it on its predicted course and barely moves an
    entry the data pins down (its data curvature is far larger than ``w^2``).

    Args:
        prediction: (B, D) the predicted states.
        weights: (D,) residual per unit of each entry (per half-angle radian for rotations, per
            mm for positions).
    """

    def __init__(self, prediction: Tensor, weights: Tensor):
        check_shape(prediction, ["B", "D"], "prediction")
        check_shape(weights, [str(prediction.shape[1])], "weights")
        self.prediction, self.weights = prediction.detach(), weights.to(prediction)
        # J = diag(w) is constant: its J^T J and -w, made once per dtype (this runs every solver iteration).
        self._constant: Dict[Tuple[torch.dtype, torch.device], Tuple[Tensor, Tensor]] = {}

    def residuals(self, x: Tensor) -> Tensor:
        """(B, D) ``w * (x - prediction)``."""
        return self.weights * (x - self.prediction.to(x))

    def cost(self, x: Tensor) -> Tensor:
        """(B,) ``sum p^2``."""
        return self.residuals(x).square().sum(-1)

    def normal_equations(self, x: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """``J^T J = diag(w^2)`` (B, D, D), ``J^T r = -w p`` (B, D) and the cost (B,) (``J = diag(w)``,
        residual ``r = -p``, as in :meth:`Interpenetration.normal_equations`). ``J^T J`` is one
        (D, D) matrix broadcast over the batch (a read-only view)."""
        p = self.residuals(x)
        key = (x.dtype, x.device)
        if key not in self._constant:
            w = self.weights.to(x)
            self._constant[key] = (torch.diag(w * w), -w)
        curvature, minus_w = self._constant[key]
        return curvature.expand(x.shape[0], -1, -1), minus_w * p, p.square().sum(-1)
