"""The articulated hand: state -> skeleton -> ellipsoids (paper sections 3.1-3.3).

A :class:`HandModel` is a thin ``nn.Module`` around a hand data file (JSON,
``torchconic/data/default_hand.json`` for the default hand; the format is
described in that file's ``conventions`` entry and in the README). It holds
the bone tree, lengths, rest rotations, mobility masks and ellipsoids as
buffers, and maps a batch of reduced states ``x (B, 26)`` (eq. 4 restricted to
the mobile entries) to joints, bone poses and ellipsoids.

State layout: ``x[:, 0:3]`` is the root position ``x_sp`` in mm; then, bone by
bone in file order, the mobile entries (``mobility[i] = 1``) of that bone's
half-angle rotation vector (eq. 5), in x, y, z order. For the default hand:
wrist (3), then per finger thumb..little: proximal (flexion rx, abduction rz),
intermediate (rx), distal (rx). ``hand.dof_names`` lists them.

The default hand is anatomical (``scripts/anatomical_hand.py`` writes its file; ``docs/model.md``
section 3): the root is the wrist joint centre; for the fingers ``proximal`` is the MCP joint,
``intermediate`` the PIP and ``distal`` the DIP; the thumb's ``proximal`` joint is its
carpometacarpal (CMC) joint, ``intermediate`` its MCP and ``distal`` its interphalangeal joint.

Left hands: ``HandModel.default(side="left")`` is the default (right) hand mirrored through
its ``x = 0`` plane (:func:`~torchconic.hand_file.mirror_hand_spec`: the reflection and how the
state's entries change), shipped as ``data/left_hand.json``; :attr:`HandModel.handedness` says
which hand a model is, :meth:`HandModel.mirrored` gives the other one, and
:meth:`HandModel.mirror_state` the state that poses it as the mirror image of this hand's pose.
"""
from __future__ import annotations

import json
import math
import os
from importlib import resources
from typing import Any, Dict, List, NamedTuple, Optional, Tuple

import torch
from torch import nn

from . import cpu_kernel
from .backend import kernel_applies
from .check import check_shape
from .errors import TorchconicError
from .hand_file import (HANDEDNESS, HandFileError, dof_names, hand_to_spec, mirror_hand_spec, mirror_state_signs,
                        parse_hand_spec, read_hand_file)
from .jsonfile import parse_json
from .precision import outside_autocast
from .ellipsoids import ellipsoid_dual_quadric, ellipsoid_shape
from .rotations import dx_rotvec_to_rotmat, rotvec_to_rotmat, rotvec_to_rotmat_with_rates
from .skeleton import BonePoses, BonePoseTangents, bone_chains, bone_levels, chain_kinematics, forward_kinematics_tangents

__all__ = ["EllipsoidTangents", "EllipsoidTwists", "HandFileError", "HandModel"]

class EllipsoidTangents(NamedTuple):
    """The hand's ellipsoids and their derivatives w.r.t. the D state parameters.

    Attributes:
        centers: (B, E, 3); shapes: (B, E, 3, 3);
        d_centers: (B, E, D, 3); d_shapes: (B, E, D, 3, 3).
    """

    centers: torch.Tensor
    shapes: torch.Tensor
    d_centers: torch.Tensor
    d_shapes: torch.Tensor


class EllipsoidTwists(NamedTuple):
    """The hand's ellipsoids and the world twist of every state parameter acting on each.

    Attributes:
        centers: (B, E, 3); shapes: (B, E, 3, 3);
        twists: (B, E, 6, D): ``(omega, v)`` per parameter, zero where it does not move the ellipsoid.
    """

    centers: torch.Tensor
    shapes: torch.Tensor
    twists: torch.Tensor


class HandModel(nn.Module):
    """An articulated body of ellipsoids on a bone tree (the paper's hand by default).

    Args:
        spec: a parsed hand description (the JSON object of a hand file).
        source: how to name the description in error messages.

    Example:
        >>> hand = HandModel.default()
        >>> x = hand.rest_state(batch_size=2)
        >>> hand.joints(x).shape
        torch.Size([2, 26, 3])
    """

    def __init__(self, spec: Dict[str, Any], source: str = "hand"):
        super().__init__()
        p = parse_hand_spec(spec, source)
        self.bone_names: List[str] = p["names"]
        self._extra = p["extra"]
        self._handedness: str = p["handedness"]
        f64 = torch.float64
        self.register_buffer("parents", torch.tensor(p["parents"], dtype=torch.long))
        self.register_buffer("lengths", torch.tensor(p["lengths"], dtype=f64))
        self.register_buffer("mobility", torch.tensor(p["mobility"], dtype=torch.bool))
        self.register_buffer("rest_rotations", torch.tensor(p["rest"], dtype=f64))
        self.register_buffer("rest_position", torch.tensor(p["position"], dtype=f64))
        self.register_buffer("rotation_limits", torch.tensor(p["limits"], dtype=f64).reshape(-1, 2))
        self.register_buffer("ellipsoid_bone", torch.tensor(p["e_bone"], dtype=torch.long))
        self.register_buffer("ellipsoid_radii", torch.tensor(p["e_radii"], dtype=f64))
        self.register_buffer("ellipsoid_translation", torch.tensor(p["e_trans"], dtype=f64))
        self.register_buffer("ellipsoid_rotation", torch.tensor(p["e_rot"], dtype=f64))
        # Shape of each ellipsoid in its bone's frame, R^E diag(r^2) R^E^T (eqs 10-11).
        self.register_buffer(
            "ellipsoid_local_shape", ellipsoid_shape(self.ellipsoid_radii, rotvec_to_rotmat(self.ellipsoid_rotation))
        )
        # Reduced -> full state as a one-hot matrix (no in-place indexing: works under vmap/jacfwd).
        mobile = self.mobility.reshape(-1).nonzero().squeeze(-1)
        select = torch.zeros(mobile.numel(), self.mobility.numel(), dtype=f64)
        select[torch.arange(mobile.numel()), mobile] = 1.0
        self.register_buffer("_select", select)
        # _dof_onehot[b, s, i] = 1 when state parameter s is entry i of bone b's rotation vector.
        onehot = torch.zeros(self.mobility.shape[0], 3 + mobile.numel(), 3, dtype=f64)
        onehot[mobile // 3, 3 + torch.arange(mobile.numel()), mobile % 3] = 1.0
        self.register_buffer("_dof_onehot", onehot)
        # _moves[b, s]: parameter s moves bone b (a position, or a rotation of b or an ancestor).
        moves = torch.zeros(self.mobility.shape[0], 3 + mobile.numel(), dtype=torch.bool)
        moves[:, :3] = True
        for s, j in enumerate((mobile // 3).tolist()):
            for b in range(len(p["parents"])):
                a = b
                while a >= 0 and a != j:
                    a = p["parents"][a]
                moves[b, 3 + s] = a == j
        self.register_buffer("_moves", moves, persistent=False)
        self.register_buffer("_ellipsoid_moves", moves[self.ellipsoid_bone], persistent=False)  # (E, D)
        # Tree levels as buffers so that .to(device) moves them with the rest.
        self._num_levels = 0
        for level in bone_levels(p["parents"]):
            self.register_buffer(f"_level{self._num_levels}", torch.tensor(level), persistent=False)
            self._num_levels += 1
        self.register_buffer("_chains", torch.tensor(bone_chains(p["parents"])), persistent=False)
        self.register_buffer("_mobile", mobile, persistent=False)  # flat (bone, axis) index of each rotation DOF
        self.register_buffer("_dof_parent", self.parents[mobile // 3], persistent=False)
        self._casts: Dict[Any, torch.Tensor] = {}
        self.dof_names: List[str] = dof_names(p["names"], p["mobility"])
        self.register_buffer("_mirror_signs", torch.tensor(mirror_state_signs(p["mobility"]), dtype=f64),
                             persistent=False)

    def _cast(self, name: str, like: torch.Tensor) -> torch.Tensor:
        """Buffer ``name`` in ``like``'s dtype and device, converted once (the fast paths' constants).

        The copy is keyed by the buffer's storage and version, so moving the module or
        writing into the buffer gives a fresh one; a buffer that requires grad is not cached.
        """
        buf = getattr(self, name)
        if buf.requires_grad:
            return buf.to(dtype=like.dtype, device=like.device)
        key = (name, like.dtype, like.device, buf.data_ptr(), buf._version)
        cached = self._casts.get(key)
        if cached is None:
            self._casts = {k: v for k, v in self._casts.items() if k[0] != name or k[1:3] != key[1:3]}
            cached = self._casts[key] = buf.to(dtype=like.dtype, device=like.device)
        return cached

    def _levels(self) -> List[torch.Tensor]:
        return [getattr(self, f"_level{i}") for i in range(self._num_levels)]

    # ------------------------------------------------------------------ loading
    @classmethod
    def default(cls, side: str = "right") -> "HandModel":
        """The paper's hand: 25 bones, 26 DOF, 46 ellipsoids (``data/default_hand.json``).

        Args:
            side: ``"right"`` (the paper's hand) or ``"left"``: its mirror image (``data/left_hand.json``,
                equal to ``HandModel.default().mirrored()``).
        """
        name = os.path.basename(cls.default_file(side))
        text = resources.files("torchconic").joinpath(f"data/{name}").read_text()
        return cls(parse_json(text, name, HandFileError), source=name)

    @staticmethod
    def default_file(side: str = "right") -> str:
        """The path of the built-in hand's data file for ``side`` (``"right"`` or ``"left"``)."""
        if side not in HANDEDNESS:
            raise TorchconicError(f"side: expected 'right' or 'left', got {side!r}")
        name = "default_hand.json" if side == "right" else "left_hand.json"
        return str(resources.files("torchconic").joinpath(f"data/{name}"))

    @classmethod
    def from_file(cls, path: "str | os.PathLike") -> "HandModel":
        """Load a hand data file (same format as ``data/default_hand.json``).

        Raises:
            HandFileError: a one-line message naming the file and the bad field.
        """
        return cls(read_hand_file(path), source=os.fspath(path))

    def to_dict(self) -> Dict[str, Any]:
        """The hand as a JSON-ready description, the inverse of the constructor."""
        return hand_to_spec(self)

    def save(self, path: "str | os.PathLike") -> None:
        """Write the hand as a data file that :meth:`from_file` reads back exactly."""
        with open(path, "w", encoding="utf-8") as f:
            json.dump(self.to_dict(), f, indent=1)

    def mirrored(self) -> "HandModel":
        """The mirror image of this hand through its ``x = 0`` plane: a right hand becomes a left
        one and back (:func:`~torchconic.hand_file.mirror_hand_spec`). Same bones, ellipsoids and
        state layout; ``mirrored().joints(mirror_state(x))`` is ``joints(x)`` with its x coordinates negated."""
        return HandModel(mirror_hand_spec(self.to_dict()), source=f"mirrored {self._handedness} hand")

    def mirror_state(self, x: torch.Tensor) -> torch.Tensor:
        """The state of :meth:`mirrored` that poses it as the mirror image of this hand at ``x``.

        The root's x position and every ``ry`` / ``rz`` entry change sign (conjugating a rotation by
        ``M = diag(-1, 1, 1)`` maps its half-angle rotation vector ``v`` to ``-M v``); flexion entries
        (``rx``) keep theirs. The map is its own inverse and the same for both hands.

        Args:
            x: (B, num_dof) states.

        Returns:
            (B, num_dof).
        """
        self._check_state(x)
        return x * self._cast("_mirror_signs", x)

    # --------------------------------------------------------------- properties
    @property
    def handedness(self) -> str:
        """``"right"`` or ``"left"``: the hand file's ``handedness`` (default ``"right"``)."""
        return self._handedness

    @property
    def num_bones(self) -> int:
        return len(self.bone_names)

    @property
    def num_dof(self) -> int:
        return 3 + self._select.shape[0]

    @property
    def num_ellipsoids(self) -> int:
        return self.ellipsoid_bone.numel()

    @property
    def num_joints(self) -> int:
        """The root plus one far end per bone."""
        return self.num_bones + 1

    # -------------------------------------------------------------------- state
    def rest_state(self, batch_size: int = 1, dtype: Optional[torch.dtype] = None, device=None) -> torch.Tensor:
        """The rest pose as a reduced state.

        Returns:
            (batch_size, num_dof): rest position and the rest values of the mobile rotation entries.
        """
        dtype = dtype or torch.get_default_dtype()
        rot = self._select @ self.rest_rotations.reshape(-1)
        x = torch.cat([self.rest_position, rot]).to(device=device or self.lengths.device, dtype=dtype)
        return x.expand(batch_size, -1).clone()

    def _check_state(self, x: torch.Tensor) -> None:
        check_shape(x, ["B", str(self.num_dof)], "state")

    def joint_limits(self, dtype: Optional[torch.dtype] = None, device=None) -> Tuple[torch.Tensor, torch.Tensor]:
        """Per-parameter bounds from the hand file's ``limits`` (the paper's future work).

        Returns:
            lower, upper (num_dof,): -inf/inf for the root position and for unlimited entries;
            pass them to :func:`~torchconic.solvers.fit` as ``lower``/``upper``.
        """
        dtype = dtype or torch.get_default_dtype()
        inf = torch.full((3, 2), math.inf, dtype=torch.float64) * torch.tensor([-1.0, 1.0], dtype=torch.float64)
        both = torch.cat([inf, self.rotation_limits.cpu()]).to(device=device or self.lengths.device, dtype=dtype)
        return both[:, 0], both[:, 1]

    def root_mask(self) -> torch.Tensor:
        """(num_dof,) bool: the root's parameters (position and the root bone's rotation)."""
        mask = torch.zeros(self.num_dof, dtype=torch.bool, device=self.lengths.device)
        mask[:3] = True
        mask[3:] = self._dof_onehot[0, 3:].sum(-1) > 0
        return mask

    def full_rotations(self, x: torch.Tensor) -> torch.Tensor:
        """Full state's rotation vectors: the rest values with the mobile entries replaced.

        Args:
            x: (B, num_dof) reduced states.

        Returns:
            (B, num_bones, 3) half-angle rotation vectors of every bone.
        """
        self._check_state(x)
        select = self._cast("_select", x)
        fixed = self._cast("rest_rotations", x).reshape(-1) * (1 - select.sum(0))
        return (fixed + x[:, 3:] @ select).unflatten(-1, (self.num_bones, 3))

    @outside_autocast
    def bone_poses(self, x: torch.Tensor) -> BonePoses:
        """Global bone rotations, centres and tips, eqs (7)-(9).

        Args:
            x: (B, num_dof) reduced states.

        Returns:
            :class:`~torchconic.skeleton.BonePoses` ((B, NB, 3, 3), (B, NB, 3), (B, NB, 3)).
        """
        local = rotvec_to_rotmat(self.full_rotations(x))
        return chain_kinematics(x[:, :3], local, self._chains, self._cast("lengths", x))

    @outside_autocast
    def bone_pose_tangents(self, x: torch.Tensor) -> BonePoseTangents:
        """:meth:`bone_poses` and their derivatives w.r.t. every state parameter, eqs (31)-(39).

        Args:
            x: (B, num_dof) reduced states.

        Returns:
            :class:`~torchconic.skeleton.BonePoseTangents`, tangents shaped
            ((B, NB, D, 3, 3), (B, NB, D, 3), (B, NB, D, 3)) with D = num_dof.
        """
        rotvecs = self.full_rotations(x)
        local = rotvec_to_rotmat(rotvecs)
        B, D = x.shape[0], self.num_dof
        d_root = torch.eye(3, D, dtype=x.dtype, device=x.device).T.expand(B, -1, -1)  # eq. (32)
        # d R^B_b / d x_s is non-zero only for the parameters of bone b (eqs 36-39).
        d_rot_all = dx_rotvec_to_rotmat(rotvecs)  # (B, NB, 3, 3, 3)
        d_local = torch.einsum("bnija,nda->bndij", d_rot_all, self._cast("_dof_onehot", x))
        return forward_kinematics_tangents(x[:, :3], local, self.parents, self._cast("lengths", x), self._levels(),
                                           d_root, d_local)

    @outside_autocast
    def uses_kernel(self, x: torch.Tensor, *others: torch.Tensor) -> bool:
        """Whether :meth:`ellipsoid_twists` of ``x`` (B, num_dof) runs in the C kernel
        (:func:`torchconic.backend.kernel_applies` of ``x``, the hand's own tensors and ``others``,
        e.g. the cameras' tensors of a render that goes on in the kernel)."""
        # The module's own dicts: .buffers() costs tens of us per call (this runs every solver iteration).
        return kernel_applies(x, *others, *self._parameters.values(), *self._buffers.values())

    def ellipsoid_twists(self, x: torch.Tensor) -> "EllipsoidTwists":
        """Ellipsoids and the world-frame twist of every state parameter acting on each.

        The fast alternative to :meth:`ellipsoid_tangents` (tested against it): a
        rotation parameter of bone j spins j and its descendants about j's base point
        ``p_j`` with angular velocity ``omega = vee(R^S_{j_p} dR^B_j R^S_j^T)`` (eq. 34),
        i.e. the twist ``(omega, p_j x omega)``; a position parameter is a pure
        translation (eq. 32). With :func:`~torchconic.ellipsoids.rigid_motion_tangents`
        this gives every derivative of eqs (30)-(39) from 6 directions per ellipsoid.

        Args:
            x: (B, num_dof) reduced states.

        Where no derivative of ``x`` or of the hand's own tensors is wanted, on the CPU, the
        C kernel computes the same values (:func:`torchconic.backend.kernel_applies` decides;
        ``tests/test_cpu_kernel.py`` compares the two).

        Returns:
            :class:`EllipsoidTwists`: centers (B, E, 3), shapes (B, E, 3, 3), and twists (B, E, 6, D):
            column s holds ``(omega, v)`` of parameter s if it moves the ellipsoid's bone, else zeros.
        """
        if self.uses_kernel(x):  # the same values, as loops in C
            return EllipsoidTwists(*cpu_kernel.hand_twists(self, x))
        B = x.shape[0]
        local, rates = rotvec_to_rotmat_with_rates(self.full_rotations(x))  # eqs (5)-(6), (36)-(39)
        lengths = self._cast("lengths", x)
        poses = chain_kinematics(x[:, :3], local, self._chains, lengths)
        # dR^B R^B^T = [w]_x for each rotation parameter (w: column `axis` of its bone's rates);
        # in the world, omega = R^S_{j_p} w (eq. 34), spinning about the bone's base point.
        w = rates.transpose(-1, -2).reshape(B, -1, 3)[:, self._mobile]  # (B, Dr, 3)
        eye = torch.eye(3, dtype=x.dtype, device=x.device)
        parent_rot = torch.cat([poses.rotations, eye.expand(B, 1, 3, 3)], 1)[:, self._dof_parent]
        omega = (parent_rot @ w[..., None])[..., 0]
        pivot = torch.cat([poses.tips, x[:, None, :3]], 1)[:, self._dof_parent]  # parent -1: the root position
        rot_twists = torch.cat([omega, torch.linalg.cross(pivot, omega)], -1)  # (B, Dr, 6)
        pos_twists = torch.cat([torch.zeros(3, 3, dtype=x.dtype, device=x.device), eye], -1).expand(B, 3, 6)
        twists = torch.cat([pos_twists, rot_twists], 1).transpose(1, 2)  # (B, 6, D)
        centers, shapes = self._place_ellipsoids(poses, x)
        return EllipsoidTwists(centers, shapes, twists[:, None] * self._cast("_ellipsoid_moves", x)[None, :, None, :])

    @outside_autocast
    def joints(self, x: torch.Tensor) -> torch.Tensor:
        """3D joint positions in mm.

        Args:
            x: (B, num_dof) reduced states.

        Returns:
            (B, num_bones + 1, 3): index 0 is the root position, index ``b + 1`` the far end of bone ``b``
            (bones in file order, ``hand.bone_names``).
        """
        poses = self.bone_poses(x)
        return torch.cat([x[:, None, :3], poses.tips], dim=1)

    @outside_autocast
    def ellipsoids(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """World centres and shape matrices of all ellipsoids, eq. (11).

        Args:
            x: (B, num_dof) reduced states.

        Returns:
            centers (B, E, 3) and shapes (B, E, 3, 3) (``R diag(r^2) R^T``).
        """
        return self._place_ellipsoids(self.bone_poses(x), x)

    @outside_autocast
    def ellipsoid_tangents(self, x: torch.Tensor) -> EllipsoidTangents:
        """:meth:`ellipsoids` and their derivatives w.r.t. the state, eq. (30) (the paper's chain).

        Args:
            x: (B, num_dof) reduced states.

        Returns:
            :class:`EllipsoidTangents`: centers (B, E, 3), shapes (B, E, 3, 3),
            d_centers (B, E, D, 3) and d_shapes (B, E, D, 3, 3).
        """
        poses, d_poses = self.bone_pose_tangents(x)
        centers, shapes = self._place_ellipsoids(poses, x)
        b = self.ellipsoid_bone
        rot = poses.rotations[:, b]  # (B, E, 3, 3)
        d_rot = d_poses.rotations[:, b]  # (B, E, D, 3, 3)
        t_e = self._cast("ellipsoid_translation", x)
        d_centers = d_poses.centers[:, b] + (d_rot @ t_e[:, None, :, None])[..., 0]  # eq. (30)
        half = d_rot @ (self._cast("ellipsoid_local_shape", x) @ rot.transpose(-1, -2))[:, :, None]
        return EllipsoidTangents(centers, shapes, d_centers, half + half.transpose(-1, -2))

    def _place_ellipsoids(self, poses: BonePoses, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Each ellipsoid's world centre and shape from its bone's pose (eq. 11)."""
        b = self.ellipsoid_bone
        rot = poses.rotations[:, b]  # (B, E, 3, 3)
        centers = poses.centers[:, b] + (rot @ self._cast("ellipsoid_translation", x)[..., None])[..., 0]
        return centers, rot @ self._cast("ellipsoid_local_shape", x) @ rot.transpose(-1, -2)

    @outside_autocast
    def dual_quadrics(self, x: torch.Tensor) -> torch.Tensor:
        """Dual quadrics ``Q*' = T Q* T^T`` of all ellipsoids, eqs (10)-(12), (16).

        Args:
            x: (B, num_dof) reduced states.

        Returns:
            (B, num_ellipsoids, 4, 4) with ``Q*[3, 3] = -1``.
        """
        centers, shapes = self.ellipsoids(x)
        return ellipsoid_dual_quadric(centers, shape=shapes)

    def extra_repr(self) -> str:
        return f"{self._handedness}, bones={self.num_bones}, dof={self.num_dof}, ellipsoids={self.num_ellipsoids}"
