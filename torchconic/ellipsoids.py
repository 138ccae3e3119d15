"""Ellipsoids as dual quadrics, eqs (10)-(12), (16).

An ellipsoid with centre ``c``, radii ``r`` and rotation ``R`` is kept in two
equivalent forms:

* ``(center, shape)`` with ``shape = R diag(r^2) R^T``: what the renderer
  uses, because it keeps millimetre-scale centres apart from the much smaller
  shape and so loses no digits in float32;
* the dual quadric (eq. 16, computed directly as docs/model.md section 5 explains)

.. math::
    Q^* = T \\,\\mathrm{diag}(r_1^2, r_2^2, r_3^2, -1)\\, T^T
        = \\begin{bmatrix} S - c c^T & -c \\\\ -c^T & -1 \\end{bmatrix},
    \\qquad T = \\begin{bmatrix} R & c \\\\ 0 & 1 \\end{bmatrix},

whose points ``X`` on the surface satisfy ``X^T (Q^*)^{-1} X = 0``.
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch

from .check import check_shape
from .errors import TorchconicError

__all__ = ["dual_quadric_to_ellipsoid", "ellipsoid_dual_quadric", "ellipsoid_shape", "rigid_motion_tangents"]


def ellipsoid_shape(radii: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """Shape matrix ``R diag(r^2) R^T`` of an ellipsoid.

    Args:
        radii: (..., 3) radii along the ellipsoid's own axes.
        rotation: (..., 3, 3) rotation whose columns are those axes in the world.

    Returns:
        (..., 3, 3) symmetric positive definite shape matrix.
    """
    check_shape(radii, ["*", "3"], "radii")
    check_shape(rotation, ["*", "3", "3"], "rotation")
    return (rotation * (radii * radii)[..., None, :]) @ rotation.transpose(-1, -2)


def ellipsoid_dual_quadric(center: torch.Tensor, radii: Optional[torch.Tensor] = None,
                           rotation: Optional[torch.Tensor] = None, *,
                           shape: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Dual quadric ``Q* = T diag(r^2, -1) T^T`` of an ellipsoid, eqs (10)-(12), (16).

    The ellipsoid is given either by ``radii`` and ``rotation`` or by its ``shape`` matrix
    ``R diag(r^2) R^T`` (keyword only), never both.

    Args:
        center: (..., 3) ellipsoid centres (mm).
        radii: (..., 3) radii along the ellipsoid's axes.
        rotation: (..., 3, 3) ellipsoid orientations (columns: the axes in the world).
        shape: (..., 3, 3) shape matrices, instead of ``radii`` and ``rotation``.

    Returns:
        (..., 4, 4) dual quadrics with ``Q*[3, 3] = -1``.

    Example:
        >>> Q = ellipsoid_dual_quadric(torch.zeros(3), torch.ones(3), torch.eye(3))
        >>> torch.allclose(Q, torch.diag(torch.tensor([1., 1., 1., -1.])))
        True
        >>> torch.equal(ellipsoid_dual_quadric(torch.zeros(3), shape=torch.eye(3)), Q)
        True
    """
    by_axes = radii is not None and rotation is not None
    if by_axes == (shape is not None) or (not by_axes and (radii is not None or rotation is not None)):
        raise TorchconicError("ellipsoid_dual_quadric: give radii and rotation, or shape (keyword), not both")
    if shape is None:
        shape = ellipsoid_shape(radii, rotation)
    check_shape(center, ["*", "3"], "center")
    check_shape(shape, ["*", "3", "3"], "shape")
    # [[S - c c^T, -c], [-c^T, -1]] = T diag(r^2, -1) T^T written out (no 4x4 product).
    top = torch.cat([shape - center[..., :, None] * center[..., None, :], -center[..., :, None]], dim=-1)
    bottom = torch.cat([-center, -torch.ones_like(center[..., :1])], dim=-1)[..., None, :]
    return torch.cat([top, bottom], dim=-2)


def dual_quadric_to_ellipsoid(dual_quadric: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Centre and shape matrix of the ellipsoid a dual quadric describes.

    A dual quadric is defined up to scale; it is first symmetrised,
    ``(Q + Q^T) / 2`` (so derivatives w.r.t. ``Q`` are those of that
    symmetric part, whichever triangle a caller perturbs), and scaled so that
    its ``[3, 3]`` entry is ``-1``. Quadrics whose ``[3, 3]`` entry is zero (not
    an ellipsoid) give a zero scale and are excluded by the projection's
    validity test, which checks that the projected shape is an ellipse.

    Args:
        dual_quadric: (..., 4, 4) symmetric dual quadrics.

    Returns:
        center (..., 3) and shape (..., 3, 3).
    """
    check_shape(dual_quadric, ["*", "4", "4"], "dual_quadric")
    sym = 0.5 * (dual_quadric + dual_quadric.transpose(-1, -2))
    scale = -sym[..., 3, 3]
    safe = torch.where(scale == 0, torch.ones_like(scale), scale)
    q = sym / safe[..., None, None]
    center = -q[..., :3, 3]
    shape = q[..., :3, :3] + center[..., :, None] * center[..., None, :]
    return center, torch.where((scale == 0)[..., None, None], torch.zeros_like(shape), shape)


def rigid_motion_tangents(center: torch.Tensor, shape: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Derivatives of ellipsoids under the 6 world-frame rigid motions (twists).

    A twist ``(omega, v)`` moves a point as ``dX = omega x X + v``, so an ellipsoid's
    centre moves by ``omega x c + v`` and its shape by ``[omega]_x S - S [omega]_x``.
    Any motion of a rigid bone is a combination of these six, which is what makes
    the fast Jacobian cheap: the projection is differentiated in 6 directions, not 26.

    Args:
        center: (..., 3); shape: (..., 3, 3).

    Returns:
        d_center (..., 6, 3) and d_shape (..., 6, 3, 3) for the directions
        ``omega = e_0, e_1, e_2`` then ``v = e_0, e_1, e_2``.
    """
    eye = torch.eye(3, dtype=center.dtype, device=center.device)
    gen = torch.tensor([[[0, 0, 0], [0, 0, -1], [0, 1, 0]],
                        [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
                        [[0, -1, 0], [1, 0, 0], [0, 0, 0]]], dtype=center.dtype, device=center.device)  # [e_t]_x
    d_center = torch.cat([(gen @ center[..., None, :, None])[..., 0], eye.expand(*center.shape[:-1], 3, 3)], -2)
    gs = gen @ shape[..., None, :, :]  # (..., 3, 3, 3)
    d_shape = torch.cat([gs + gs.transpose(-1, -2), torch.zeros_like(gs)], -3)
    return d_center, d_shape
