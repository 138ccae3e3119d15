"""Forward kinematics of a bone tree, eqs (7)-(9), with optional tangents (31)-(35).

The skeleton is a tree of ``NB`` bones given by ``parents`` (``-1`` for the
root). Each bone lies along its local ``+y`` axis (``e2``) and starts at its
parent's tip, so with global rotations ``R^S`` (eq. 8: the product of local
rotations from the root down) its centre is (eq. 9)

.. math::
    t^S_b = x_{sp} + \\sum_{m \\in c_{b_p}} s_m R^S_m e_2 + \\tfrac12 s_b R^S_b e_2 .

Bones are processed one tree level at a time, so the cost is a handful of
batched ops per level (six for a hand) instead of a Python loop over bones.
:func:`chain_kinematics` is the fast path without tangents: every bone gathers
its whole root-to-bone chain at once (padded with identities), so the cost is
one product per tree level over all bones together and no per-level
bookkeeping; it is tested equal to :func:`forward_kinematics`.
"""
from __future__ import annotations

from typing import List, NamedTuple, Sequence

import torch

from .check import check_shape
from .errors import TorchconicError

__all__ = ["BonePoseTangents", "BonePoses", "bone_chains", "bone_levels", "chain_kinematics", "forward_kinematics",
           "forward_kinematics_tangents"]


class BonePoses(NamedTuple):
    """World poses of all bones.

    Attributes:
        rotations: (B, NB, 3, 3) global rotations ``R^S_b`` (eq. 8).
        centers: (B, NB, 3) bone centres ``t^S_b`` (eq. 9).
        tips: (B, NB, 3) bone far ends ``t^S_b + s_b/2 R^S_b e2``.
    """

    rotations: torch.Tensor
    centers: torch.Tensor
    tips: torch.Tensor


class BonePoseTangents(NamedTuple):
    """Bone poses and their derivatives in D directions.

    Attributes:
        poses: :class:`BonePoses` (B, NB, ...).
        tangents: :class:`BonePoses` of derivatives shaped (B, NB, D, 3, 3) / (B, NB, D, 3) / (B, NB, D, 3).
    """

    poses: BonePoses
    tangents: BonePoses


def bone_levels(parents: Sequence[int]) -> List[List[int]]:
    """Group bones by depth in the tree.

    Args:
        parents: length NB, ``parents[b] < b`` or ``-1`` for the single root.

    Returns:
        lists of bone indices, level 0 holding the root.

    Raises:
        ValueError: if there is not exactly one root or a parent comes after its child.
    """
    roots = [b for b, p in enumerate(parents) if p < 0]
    if len(roots) != 1:
        raise TorchconicError(f"a skeleton needs exactly one root bone, got {len(roots)}")
    depth: List[int] = []
    for b, p in enumerate(parents):
        if p >= b:
            raise TorchconicError(f"bone {b}: its parent {p} must be listed before it")
        depth.append(0 if p < 0 else depth[p] + 1)
    return [[b for b in range(len(parents)) if depth[b] == d] for d in range(max(depth) + 1)]


def bone_chains(parents: Sequence[int]) -> List[List[int]]:
    """Each bone's chain of ancestors, root first and the bone itself last.

    Args:
        parents: length NB, as for :func:`bone_levels`.

    Returns:
        NB lists, all padded to the tree's depth with ``NB`` (an identity slot, see
        :func:`chain_kinematics`).
    """
    depth = len(bone_levels(parents))
    chains = []
    for b in range(len(parents)):
        chain = [b]
        while parents[chain[0]] >= 0:
            chain.insert(0, parents[chain[0]])
        chains.append(chain + [len(parents)] * (depth - len(chain)))
    return chains


def chain_kinematics(
    root_position: torch.Tensor, local_rotations: torch.Tensor, chains: torch.Tensor, lengths: torch.Tensor
) -> BonePoses:
    """Global bone poses, eqs (8)-(9), from whole chains at once (the fast path).

    ``R^S_b`` is the product of the local rotations along the bone's chain (eq. 8),
    computed for all bones together with one batched product per tree level; the tips
    are ``x_sp`` plus the sum of ``s_m R^S_m e2`` over the chain (eq. 9).

    Args:
        root_position: (B, 3).
        local_rotations: (B, NB, 3, 3).
        chains: (NB, depth) long, from :func:`bone_chains`.
        lengths: (NB,).

    Returns:
        :class:`BonePoses`, equal to :func:`forward_kinematics`'s.
    """
    B, NB = local_rotations.shape[:2]
    eye = torch.eye(3, dtype=local_rotations.dtype, device=local_rotations.device).expand(B, 1, 3, 3)
    links = torch.cat([local_rotations, eye], 1)[:, chains]  # (B, NB, depth, 3, 3)
    rotations = links[:, :, 0]
    for k in range(1, chains.shape[1]):
        rotations = rotations @ links[:, :, k]
    steps = lengths[:, None] * rotations[..., :, 1]  # s_b R^S_b e2, (B, NB, 3)
    tips = root_position[:, None] + torch.cat([steps, torch.zeros_like(steps[:, :1])], 1)[:, chains].sum(2)
    return BonePoses(rotations, tips - 0.5 * steps, tips)


def forward_kinematics(root_position: torch.Tensor, local_rotations: torch.Tensor, parents: torch.Tensor,
                       lengths: torch.Tensor, levels: Sequence[torch.Tensor]) -> BonePoses:
    """Global bone poses from local rotations, eqs (8)-(9), level by level (the reference).

    Args:
        root_position: (B, 3) ``x_sp``, where the root bone starts.
        local_rotations: (B, NB, 3, 3) ``R^B_b``, each bone relative to its parent.
        parents: (NB,) long, ``-1`` for the root.
        lengths: (NB,) bone lengths ``s_b``.
        levels: bone indices per tree level, as long tensors (see :func:`bone_levels`).

    Returns:
        :class:`BonePoses`.
    """
    return _forward_kinematics(root_position, local_rotations, parents, lengths, levels, None)


def forward_kinematics_tangents(root_position: torch.Tensor, local_rotations: torch.Tensor, parents: torch.Tensor,
                                lengths: torch.Tensor, levels: Sequence[torch.Tensor], d_root: torch.Tensor,
                                d_local: torch.Tensor) -> BonePoseTangents:
    """:func:`forward_kinematics` and its derivatives in D directions.

    Args:
        root_position, local_rotations, parents, lengths, levels: as for :func:`forward_kinematics`.
        d_root: (B, D, 3) and d_local: (B, NB, D, 3, 3), D directional derivatives of the inputs
            (e.g. one per state parameter).

    Returns:
        :class:`BonePoseTangents`: the product rule on eq. (8) gives eqs (33)-(35), and eq. (31) the centres.
    """
    return _forward_kinematics(root_position, local_rotations, parents, lengths, levels, (d_root, d_local))


def _forward_kinematics(root_position, local_rotations, parents, lengths, levels, tangents):
    B = check_shape(root_position, ["B", "3"], "root_position")["B"]
    check_shape(local_rotations, [str(B), "NB", "3", "3"], "local_rotations")
    order = torch.cat(list(levels))
    rank = torch.empty_like(order)
    rank[order] = torch.arange(order.numel(), device=order.device)
    e2 = 1  # bones lie along local y: R e2 is column 1 of R
    rots, tips, drots, dtips = [], [], [], []
    for level in levels:
        rot_b = local_rotations[:, level]  # (B, n, 3, 3)
        half = lengths[level][:, None]  # (n, 1)
        if not rots:  # the root: starts at x_sp, no parent rotation
            rot = rot_b
            base = root_position[:, None, :].expand(-1, level.numel(), -1)
        else:
            parent_rank = rank[parents[level]]
            rot_p = torch.cat(rots, 1)[:, parent_rank]
            rot = rot_p @ rot_b
            base = torch.cat(tips, 1)[:, parent_rank]
        axis = rot[..., :, e2]
        rots.append(rot)
        tips.append(base + half * axis)
        if tangents is not None:
            d_root, d_local = tangents
            d_rot_b = d_local[:, level]  # (B, n, D, 3, 3)
            if len(drots) == 0:
                d_rot = d_rot_b
                d_base = d_root[:, None].expand(-1, level.numel(), -1, -1)
            else:
                # eq. (34) by the product rule: d(R_p R_b) = dR_p R_b + R_p dR_b
                d_rot = torch.cat(drots, 1)[:, parent_rank] @ rot_b[:, :, None] + rot_p[:, :, None] @ d_rot_b
                d_base = torch.cat(dtips, 1)[:, parent_rank]
            drots.append(d_rot)
            dtips.append(d_base + half[..., None] * d_rot[..., :, e2])
    rotations = torch.cat(rots, 1)[:, rank]
    tips_all = torch.cat(tips, 1)[:, rank]
    axes = rotations[..., :, e2]
    poses = BonePoses(rotations, tips_all - 0.5 * lengths[:, None] * axes, tips_all)
    if tangents is None:
        return poses
    d_rotations = torch.cat(drots, 1)[:, rank]
    d_tips = torch.cat(dtips, 1)[:, rank]
    d_centers = d_tips - 0.5 * lengths[:, None, None] * d_rotations[..., :, e2]  # eq. (31)
    return BonePoseTangents(poses, BonePoses(d_rotations, d_centers, d_tips))
