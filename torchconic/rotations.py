"""Rotations in the paper's half-angle convention (eqs 5-6) and their derivatives.

A bone's rotation is a vector ``x`` in R^3 whose direction is the rotation axis
and whose norm is **half** the rotation angle (eq. 5):

.. math::
    q = [\\cos|x|,\\; \\mathrm{sinc}(|x|)\\, x],\\qquad \\mathrm{sinc}(t) = \\sin t / t

At ``x = 0`` (the rest pose) ``sin|x| / |x|`` and the derivative terms of
eqs (37)-(39) are 0/0; they are evaluated from their Taylor series in
``|x|^2`` below a threshold, and both branches of every ``torch.where`` stay
finite so that no NaN leaks into gradients (the roma recipe).

Each map has its analytic derivative beside it, named for it
(``rotvec_to_quat`` / ``dx_rotvec_to_quat``), used by the analytic Jacobian.

We write eq. (6) ourselves instead of calling
``kornia.geometry.conversions.quaternion_to_rotation_matrix``: kornia
normalises its input first (extra work on the hot path, and a different
derivative off the unit sphere than the one eq. (36) differentiates). The tests
check that both agree on unit quaternions, and that ``rotvec_to_rotmat(x)``
equals kornia's ``axis_angle_to_rotation_matrix(2 * x)``.
"""
from __future__ import annotations

import torch

from .check import check_shape

__all__ = [
    "rotvec_to_quat",
    "dx_rotvec_to_quat",
    "quat_to_rotmat",
    "dq_quat_to_rotmat",
    "rotvec_to_rotmat",
    "dx_rotvec_to_rotmat",
    "rotvec_to_rotmat_with_rates",
]

# Below this |x|^2 the series are used. At |x| = 0.1 the truncated series below
# are exact to ~1e-15, while the closed forms lose at most eps/|x|^2 (1e-14 in
# float64, 6e-6 in float32) to cancellation in (cos t - sinc t) / t^2.
_SERIES_BELOW = 1e-2


# Taylor coefficients in s = t^2 of cos t, sin t / t and (cos t - sin t / t) / t^2 (degree 4),
# one column each, so that the three series cost one matrix product.
_SERIES = (
    (1.0, 1.0, -1.0 / 3),
    (-1.0 / 2, -1.0 / 6, 1.0 / 30),
    (1.0 / 24, 1.0 / 120, -1.0 / 840),
    (-1.0 / 720, -1.0 / 5040, 1.0 / 45360),
    (1.0 / 40320, 1.0 / 362880, -1.0 / 3991680),
)


def _half_angle_terms(theta_sq: torch.Tensor) -> torch.Tensor:
    """``[cos t, sin t / t, (cos t - sin t / t) / t^2]`` from ``t^2``: the last is eq. (38)'s coefficient.

    Below the threshold the Taylor series are used (one matrix product for all three);
    both branches of the ``where`` stay finite, so no NaN reaches a gradient.

    Args:
        theta_sq: (..., 1) squared norms.

    Returns:
        (..., 3).
    """
    small = theta_sq < _SERIES_BELOW
    one = torch.ones_like(theta_sq)
    t_sq = torch.where(small, one, theta_sq)
    theta = torch.sqrt(t_sq)
    cos, sinc = torch.cos(theta), torch.sin(theta) / theta
    closed = torch.cat([cos, sinc, (cos - sinc) / t_sq], -1)
    s = torch.where(small, theta_sq, torch.zeros_like(theta_sq))
    s2 = s * s
    powers = torch.cat([one, s, s2, s2 * s, s2 * s2], -1)
    series = powers @ torch.tensor(_SERIES, dtype=theta_sq.dtype, device=theta_sq.device)
    return torch.where(small, series, closed)


def _skew(v: torch.Tensor) -> torch.Tensor:
    """``[v]_x`` (..., 3, 3) of vectors (..., 3): ``[v]_x w = v x w``."""
    v0, v1, v2 = v.unbind(-1)
    z = torch.zeros_like(v0)
    return torch.stack([z, -v2, v1, v2, z, -v0, -v1, v0, z], -1).unflatten(-1, (3, 3))


def rotvec_to_quat(x: torch.Tensor) -> torch.Tensor:
    """Half-angle rotation vector to unit quaternion, eq. (5).

    Args:
        x: (..., 3) rotation vectors; the rotation angle is ``2 |x|``.

    Returns:
        (..., 4) unit quaternions ``[q0, q1, q2, q3]``, real part first.

    Example:
        >>> rotvec_to_quat(torch.zeros(3))
        tensor([1., 0., 0., 0.])
    """
    check_shape(x, ["*", "3"], "rotation vector")
    cos, sinc, _ = _half_angle_terms((x * x).sum(-1, keepdim=True)).unbind(-1)
    return torch.cat([cos[..., None], sinc[..., None] * x], dim=-1)


def dx_rotvec_to_quat(x: torch.Tensor) -> torch.Tensor:
    """Derivative of :func:`rotvec_to_quat`, eqs (37)-(39).

    Args:
        x: (..., 3) rotation vectors.

    Returns:
        (..., 4, 3) ``J[..., l, s] = d q_l / d x_s``.
    """
    check_shape(x, ["*", "3"], "rotation vector")
    _, sinc, dsinc = _half_angle_terms((x * x).sum(-1, keepdim=True)).unbind(-1)
    # eq. (37): d q0 / d x_s = -sin|x| x_s / |x|
    dq0 = -sinc[..., None] * x
    # eqs (38)-(39): d q_l / d x_s = (cos|x| - sinc|x|) x_l x_s / |x|^2 + sinc|x| delta_ls
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    dqv = dsinc[..., None, None] * x[..., :, None] * x[..., None, :] + sinc[..., None, None] * eye
    return torch.cat([dq0[..., None, :], dqv], dim=-2)


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternion to rotation matrix, eq. (6).

    Args:
        q: (..., 4) quaternions ``[q0, q1, q2, q3]`` (real part first), assumed unit.

    Returns:
        (..., 3, 3) rotation matrices acting on column vectors.
    """
    check_shape(q, ["*", "4"], "quaternion")
    q0, q1, q2, q3 = q.unbind(-1)
    rows = [
        q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3, 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2),
        2 * (q1 * q2 + q0 * q3), q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3, 2 * (q2 * q3 - q0 * q1),
        2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3,
    ]
    return torch.stack(rows, dim=-1).unflatten(-1, (3, 3))


def dq_quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Derivative of eq. (6) with respect to the quaternion, eq. (36).

    Eq. (6) is quadratic in ``q``, so its derivative is linear in ``q``.

    Args:
        q: (..., 4) quaternions.

    Returns:
        (..., 3, 3, 4) ``J[..., i, j, l] = d R_ij / d q_l``.
    """
    check_shape(q, ["*", "4"], "quaternion")
    q0, q1, q2, q3 = q.unbind(-1)
    # Row (i, j) of eq. (6) differentiated by q0..q3, times 1/2.
    half = [
        [q0, q1, -q2, -q3], [-q3, q2, q1, -q0], [q2, q3, q0, q1],
        [q3, q2, q1, q0], [q0, -q1, q2, -q3], [-q1, -q0, q3, q2],
        [-q2, q3, -q0, q1], [q1, q0, q3, q2], [q0, -q1, -q2, q3],
    ]
    flat = torch.stack([torch.stack(entry, dim=-1) for entry in half], dim=-2)
    return 2 * flat.unflatten(-2, (3, 3))


def rotvec_to_rotmat(x: torch.Tensor) -> torch.Tensor:
    """Half-angle rotation vector to rotation matrix, eqs (5)-(6).

    Args:
        x: (..., 3) rotation vectors (angle ``2 |x|`` about ``x / |x|``).

    Returns:
        (..., 3, 3) rotation matrices.
    """
    return quat_to_rotmat(rotvec_to_quat(x))


def dx_rotvec_to_rotmat(x: torch.Tensor) -> torch.Tensor:
    """Derivative of :func:`rotvec_to_rotmat` by the chain (36)-(39).

    Args:
        x: (..., 3) rotation vectors.

    Returns:
        (..., 3, 3, 3) ``J[..., i, j, s] = d R_ij / d x_s``.
    """
    q = rotvec_to_quat(x)
    return dq_quat_to_rotmat(q) @ dx_rotvec_to_quat(x)[..., None, :, :]


def rotvec_to_rotmat_with_rates(x: torch.Tensor):
    r"""Rotation matrices and their angular-velocity Jacobians in few ops (the fast Jacobian).

    With ``q = [c, s x]`` (eq. 5: ``c = cos|x|``, ``s = sinc|x|``) the matrix is eq. (6)
    in Rodrigues form, ``R = I + 2 c [v]_x + 2 [v]_x^2`` with ``v = s x``, and differentiating
    along ``x_a`` gives ``dR/dx_a R^T = [w_a]_x`` with ``w_a = 2 vec(dq q*)`` (eqs 37-39):

    .. math::  w = 2 \big((c\,\dot s + s^2)\, x x^T + c s I + s [v]_x\big) e_a,

    ``\dot s = (\cos|x| - \mathrm{sinc}|x|) / |x|^2`` (eq. 38's coefficient).

    Args:
        x: (..., 3) half-angle rotation vectors.

    Returns:
        R (..., 3, 3) equal to :func:`rotvec_to_rotmat`, and rates (..., 3, 3) whose column
        ``a`` is ``w_a``.
    """
    check_shape(x, ["*", "3"], "rotation vector")
    cos, sinc, dsinc = _half_angle_terms((x * x).sum(-1, keepdim=True))[..., None].unbind(-2)
    vx = _skew(sinc * x)
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    rot = eye + 2 * (cos[..., None] * vx + vx @ vx)
    xxt = x[..., :, None] * x[..., None, :]
    rates = 2 * ((cos * dsinc + sinc * sinc)[..., None] * xxt + (cos * sinc)[..., None] * eye + sinc[..., None] * vx)
    return rot, rates
