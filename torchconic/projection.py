"""Ellipsoids to normalised image conics, eqs (15)-(17), and their derivatives (25)-(26).

The paper projects the dual quadric, ``C* = P Q* P^T`` (eq. 15), and inverts it
(eq. 17). A conic is defined only up to scale, so we *normalise* it: its field
``m^T C m`` is -1 at the ellipse centre ``m0`` and 0 on the contour. A
normalised conic is then fully described by ``m0`` and a 2x2 positive definite
matrix ``Sigma`` (the ellipse is ``(m - m0)^T Sigma^{-1} (m - m0) = 1``):

.. math::
    C^* \\propto \\begin{bmatrix} \\Sigma - m_0 m_0^T & -m_0 \\\\ -m_0^T & -1 \\end{bmatrix},
    \\qquad
    C = \\begin{bmatrix} A & -A m_0 \\\\ -m_0^T A & m_0^T A m_0 - 1 \\end{bmatrix},\\;
    A = \\Sigma^{-1},

so no 3x3 or 4x4 inverse is needed. To avoid the cancellation of raw pixel
coordinates (``m0 m0^T`` is ~1e5 px^2 while ``Sigma`` is ~1e2), the dual conic
is formed in pixel coordinates centred on the projected ellipsoid centre ``mu``:
with ``K' = K - [0 | mu; 0]``, ``G = K' R S R^T K'^T`` (``S`` the ellipsoid's
shape matrix) and ``z`` the centre's depth,

.. math::
    \\kappa = z^2 - G_{33},\\quad \\delta = -G_{1:2,3} / \\kappa,\\quad
    m_0 = \\mu + \\delta,\\quad \\Sigma = G_{1:2,1:2} / \\kappa + \\delta\\delta^T .

``-kappa`` is the ``[3, 3]`` entry of ``C*``: it is the principal plane's
support on the ellipsoid, negative exactly when that plane misses the
ellipsoid. An ellipsoid is **valid** (projects to an ellipse) iff its centre is
in front of the camera (``z > 0``) and ``kappa > 0``: one that contains the
camera centre or straddles the principal plane fails the test and is excluded
from rendering (its parameters are replaced by finite placeholders so no NaN
reaches a gradient).

:func:`dual_quadric_to_conic` is the plain reference, eqs (15)-(17) literally,
kept for the tests.
"""
from __future__ import annotations

from typing import NamedTuple, Tuple

import torch

from .check import check_shape

__all__ = ["ConicTangents", "Conics", "conic_matrix", "dual_quadric_to_conic", "project_ellipsoid_tangents",
           "project_ellipsoid_twists", "project_ellipsoids"]

# Relative margin on kappa / z^2 below which an ellipsoid counts as touching the principal plane.
_MIN_KAPPA = 1e-6


class Conics(NamedTuple):
    """Normalised image conics of E ellipsoids in C cameras, for a batch of B.

    Attributes:
        center: (B, C, E, 2) ellipse centres ``m0`` in pixels (u, v).
        covariance: (B, C, E, 2, 2) ``Sigma``: the ellipse is ``d^T Sigma^-1 d = 1``, ``d = m - m0``.
        precision: (B, C, E, 2, 2) ``A = Sigma^-1``; the field is ``d^T A d - 1`` (eq. 18, normalised).
        valid: (B, C, E) bool, False for ellipsoids that do not project to an ellipse.
        depth: (B, C, E) depth of the ellipsoid centres.
    """

    center: torch.Tensor
    covariance: torch.Tensor
    precision: torch.Tensor
    valid: torch.Tensor
    depth: torch.Tensor


class ConicTangents(NamedTuple):
    """Conics and their derivatives in T directions per ellipsoid (state parameters, or twists).

    Attributes:
        conics: :class:`Conics` (B, C, E, ...).
        d_center: (B, C, E, T, 2) derivatives of the centres ``m0`` (0 for invalid conics).
        d_precision: (B, C, E, T, 2, 2) derivatives of ``A`` (0 for invalid conics).
    """

    conics: Conics
    d_center: torch.Tensor
    d_precision: torch.Tensor


class _Projection(NamedTuple):
    """The intermediate terms of :func:`project_ellipsoids` that its derivative reuses."""

    conics: Conics
    Rc: torch.Tensor  # (1, C, 1, 3, 3)
    Kc: torch.Tensor  # (1, C, 1, 3, 3)
    s_cam: torch.Tensor  # (B, C, E, 3, 3)
    mu: torch.Tensor  # (B, C, E, 2)
    k2: torch.Tensor  # (B, C, E, 2, 3): K' = K - [0 | mu]
    z_safe: torch.Tensor  # (B, C, E)
    kappa: torch.Tensor  # (B, C, E)
    delta: torch.Tensor  # (B, C, E, 2)


def _inverse_2x2(m: torch.Tensor, ok: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Closed-form inverse of symmetric 2x2 matrices; ``ok`` and-ed with ``det > 0``."""
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 1, 1]
    det = a * c - b * b
    ok = ok & (det > 0) & (a > 0)
    det = torch.where(ok, det, torch.ones_like(det))
    inv = torch.stack([c, -b, -b, a], dim=-1).unflatten(-1, (2, 2)) / det[..., None, None]
    eye = torch.eye(2, dtype=m.dtype, device=m.device)
    return torch.where(ok[..., None, None], inv, eye), ok


def _check_ellipsoids_and_cameras(centers, shapes, K, R, t) -> None:
    bound = check_shape(centers, ["B", "E", "3"], "centers")
    check_shape(shapes, [str(bound["B"]), str(bound["E"]), "3", "3"], "shapes")
    num = check_shape(K, ["C", "3", "3"], "K")["C"]
    check_shape(R, [str(num), "3", "3"], "R")
    check_shape(t, [str(num), "3"], "t")


def _project(centers: torch.Tensor, shapes: torch.Tensor, K: torch.Tensor, R: torch.Tensor,
             t: torch.Tensor) -> _Projection:
    _check_ellipsoids_and_cameras(centers, shapes, K, R, t)
    Rc = R[None, :, None]  # (1, C, 1, 3, 3)
    x_cam = (Rc @ centers[:, None, :, :, None])[..., 0] + t[None, :, None]  # (B, C, E, 3)
    s_cam = Rc @ shapes[:, None] @ Rc.transpose(-1, -2)  # (B, C, E, 3, 3)
    z = x_cam[..., 2]
    in_front = z > 0
    z_safe = torch.where(in_front, z, torch.ones_like(z))
    Kc = K[None, :, None]  # (1, C, 1, 3, 3)
    mu = (Kc[..., :2, :] @ x_cam[..., None])[..., 0] / z_safe[..., None]  # (B, C, E, 2)
    # K' = K with mu subtracted from its last column: pixels centred on mu.
    k2 = torch.cat([Kc[..., :2, :2].expand(*mu.shape[:-1], 2, 2), (Kc[..., :2, 2] - mu)[..., None]], dim=-1)
    k2s = k2 @ s_cam  # (B, C, E, 2, 3)
    H = k2s @ k2.transpose(-1, -2)  # (B, C, E, 2, 2)
    g = k2s[..., 2]  # G[:2, 2] = K'_{2x3} S e3, (B, C, E, 2)
    gamma = s_cam[..., 2, 2]
    kappa = z_safe * z_safe - gamma
    valid = in_front & (kappa > _MIN_KAPPA * z_safe * z_safe)
    kappa = torch.where(valid, kappa, z_safe * z_safe)
    delta = -g / kappa[..., None]
    cov = H / kappa[..., None, None] + delta[..., :, None] * delta[..., None, :]
    precision, valid = _inverse_2x2(cov, valid)
    conics = Conics(mu + delta, cov, precision, valid, z)
    return _Projection(conics, Rc, Kc, s_cam, mu, k2, z_safe, kappa, delta)


def project_ellipsoids(centers: torch.Tensor, shapes: torch.Tensor, K: torch.Tensor, R: torch.Tensor,
                       t: torch.Tensor) -> Conics:
    """Project ellipsoids into pinhole cameras as normalised conics, eqs (15)-(17).

    Args:
        centers: (B, E, 3) ellipsoid centres, world frame.
        shapes: (B, E, 3, 3) shape matrices ``R_e diag(r^2) R_e^T``.
        K: (C, 3, 3) intrinsics (last row ``[0, 0, 1]``).
        R: (C, 3, 3) world-to-camera rotations (OpenCV: ``x_cam = R X + t``).
        t: (C, 3) translations.

    Returns:
        :class:`Conics` (B, C, E, ...).
    """
    return _project(centers, shapes, K, R, t).conics


def project_ellipsoid_tangents(centers: torch.Tensor, shapes: torch.Tensor, K: torch.Tensor, R: torch.Tensor,
                               t: torch.Tensor, d_centers: torch.Tensor, d_shapes: torch.Tensor) -> ConicTangents:
    """:func:`project_ellipsoids` and its derivatives in D given directions, eqs (25)-(26).

    Args:
        centers, shapes, K, R, t: as for :func:`project_ellipsoids`.
        d_centers: (B, E, D, 3) derivatives of the centres; d_shapes: (B, E, D, 3, 3) of the shapes.

    Returns:
        :class:`ConicTangents` with (B, C, E, D, ...) tangents, carried through the normalisation.
    """
    p = _project(centers, shapes, K, R, t)
    conics, Rc, Kc, s_cam, mu, k2, z_safe, kappa, delta = p
    cov, precision, valid = conics.covariance, conics.precision, conics.valid
    # Differentiate the same chain, one direction per D (eqs 25-26 carried through the normalisation).
    d_x = (Rc[:, :, :, None] @ d_centers[:, None, ..., None])[..., 0]  # (B, C, E, D, 3)
    d_s = Rc[:, :, :, None] @ d_shapes[:, None] @ Rc[:, :, :, None].transpose(-1, -2)
    dz = d_x[..., 2]
    vec = lambda v: v[..., None, :]  # noqa: E731 - (..., k) -> (..., 1, k): broadcast over D
    mat = lambda m: m[..., None, :, :]  # noqa: E731 - (..., k, l) -> (..., 1, k, l)
    d_mu = ((Kc[..., None, :2, :] @ d_x[..., None])[..., 0] - vec(mu) * dz[..., None]) / z_safe[..., None, None]
    dk2_s = -d_mu[..., :, None] * s_cam[..., None, None, 2, :]  # dK' S: only K's last column moves
    k2_ds = mat(k2) @ d_s
    half = dk2_s @ mat(k2).transpose(-1, -2)
    d_H = half + half.transpose(-1, -2) + k2_ds @ mat(k2).transpose(-1, -2)
    d_g = dk2_s[..., 2] + k2_ds[..., 2]
    d_kappa = 2 * z_safe[..., None] * dz - d_s[..., 2, 2]
    rel = d_kappa / kappa[..., None]  # (B, C, E, D)
    d_delta = -(d_g / kappa[..., None, None] + vec(delta) * rel[..., None])
    d_cov = (d_H / kappa[..., None, None, None] - mat(cov - delta[..., :, None] * delta[..., None, :]) * rel[..., None, None])
    outer = d_delta[..., :, None] * vec(delta)[..., None, :]
    d_cov = d_cov + outer + outer.transpose(-1, -2)
    A = mat(precision)
    d_precision = -A @ d_cov @ A  # d(Sigma^-1) = -A dSigma A
    keep = valid[..., None, None].to(centers.dtype)
    return ConicTangents(conics, (d_mu + d_delta) * keep, d_precision * keep[..., None])


def _twist_generators(R: torch.Tensor, t: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """The 6 world twists seen from each camera: ``dX_cam = W X_cam + u``.

    A world twist ``(omega, v)`` is ``(R omega, R v + t x R omega)`` in camera coordinates,
    so for ``omega = e_j``: ``W = [R e_j]_x``, ``u = -W t``; for ``v = e_j``: ``W = 0``, ``u = R e_j``.

    Returns:
        W (C, 6, 3, 3) and u (C, 6, 3), directions ordered as in
        :func:`~torchconic.ellipsoids.rigid_motion_tangents`.
    """
    cols = R.transpose(-1, -2)  # (C, 3, 3): row j is R e_j
    c0, c1, c2 = cols.unbind(-1)
    z = torch.zeros_like(c0)
    skew = torch.stack([z, -c2, c1, c2, z, -c0, -c1, c0, z], -1).unflatten(-1, (3, 3))  # (C, 3, 3, 3)
    W = torch.cat([skew, torch.zeros_like(skew)], 1)
    u = torch.cat([-(skew @ t[:, None, :, None])[..., 0], cols], 1)
    return W, u


def project_ellipsoid_twists(centers: torch.Tensor, shapes: torch.Tensor, K: torch.Tensor, R: torch.Tensor,
                             t: torch.Tensor) -> ConicTangents:
    """Conics and their derivatives under the 6 world twists of each ellipsoid (the fast path).

    Equal to ``project_ellipsoid_tangents(centers, shapes, K, R, t, *rigid_motion_tangents(centers, shapes))``
    in far fewer ops. The pixel frame centred on ``mu`` is held fixed (it is only a choice of
    coordinates), so with ``K' = K - [0 | mu]`` the dual conic ``C* = K' (x x^T - S) K'^T =
    z^2 e3 e3^T - K' S K'^T`` (eq. 15; ``K' x = z e3``) moves, for ``dx = W x + u`` and
    ``dS = W S + (W S)^T``, by ``dC* = N + N^T`` with ``N = z (K' dx) e3^T - K' W S K'^T``
    (eq. 26), and the normalisation gives ``d kappa = dC*_33``,
    ``d delta = (dC*_{:2,3} - delta d kappa) / kappa`` and
    ``d Sigma = -dC*_{:2,:2} / kappa - (Sigma - delta delta^T) d kappa / kappa + sym(d delta delta^T)``.

    Args:
        centers: (B, E, 3); shapes: (B, E, 3, 3); K, R: (C, 3, 3); t: (C, 3).

    Returns:
        :class:`ConicTangents` with (B, C, E, 6, ...) tangents.
    """
    _check_ellipsoids_and_cameras(centers, shapes, K, R, t)
    x = centers[:, None] @ R.transpose(-1, -2)[None] + t[None, :, None]  # (B, C, E, 3)
    Rc = R[None, :, None]
    S = Rc @ shapes[:, None] @ Rc.transpose(-1, -2)  # (B, C, E, 3, 3)
    z = x[..., 2]
    in_front = z > 0
    z_safe = torch.where(in_front, z, torch.ones_like(z))
    mu = (x @ K[None, :, :2].transpose(-1, -2)) / z_safe[..., None]  # (B, C, E, 2)
    Kp = K[None, :, None] - torch.nn.functional.pad(mu[..., None], (2, 0, 0, 1))  # K' = K - [0 | mu]
    SKt = S @ Kp.transpose(-1, -2)
    G = Kp @ SKt  # K' S K'^T
    kappa = z_safe * z_safe - G[..., 2, 2]
    valid = in_front & (kappa > _MIN_KAPPA * z_safe * z_safe)
    kappa = torch.where(valid, kappa, z_safe * z_safe)[..., None]
    delta = -G[..., :2, 2] / kappa
    spread = G[..., :2, :2] / kappa[..., None]  # Sigma - delta delta^T
    cov = spread + delta[..., :, None] * delta[..., None, :]
    precision, valid = _inverse_2x2(cov, valid)
    conics = Conics(mu + delta, cov, precision, valid, z)
    W, u = _twist_generators(R, t)
    W, u = W[None, :, None], u[None, :, None]  # (1, C, 1, 6, 3, 3), (1, C, 1, 6, 3)
    dx = (W @ x[..., None, :, None])[..., 0] + u  # (B, C, E, 6, 3)
    Kp6 = Kp[..., None, :, :]
    N = -(Kp6 @ W @ SKt[..., None, :, :])
    N[..., 2] += z[..., None, None] * (Kp6 @ dx[..., None])[..., 0]  # z (K' dx) e3^T
    d_kappa = 2 * N[..., 2, 2]
    rel = (d_kappa / kappa)[..., None, None]
    d_delta = (N[..., :2, 2] + N[..., 2, :2] - delta[..., None, :] * d_kappa[..., None]) / kappa[..., None]
    top = N[..., :2, :2]
    outer = d_delta[..., :, None] * delta[..., None, None, :]
    d_cov = -(top + top.transpose(-1, -2)) / kappa[..., None, None] - spread[..., None, :, :] * rel + outer \
        + outer.transpose(-1, -2)
    A = precision[..., None, :, :]
    keep = valid[..., None, None].to(x.dtype)
    return ConicTangents(conics, d_delta * keep, -(A @ d_cov @ A) * keep[..., None])


def conic_matrix(center: torch.Tensor, precision: torch.Tensor) -> torch.Tensor:
    """The normalised 3x3 conic of an ellipse: ``m^T C m`` is -1 at ``m0``, 0 on the contour.

    Args:
        center: (..., 2) ellipse centres ``m0``.
        precision: (..., 2, 2) ``A = Sigma^-1``.

    Returns:
        (..., 3, 3) ``[[A, -A m0], [-m0^T A, m0^T A m0 - 1]]``.
    """
    am = (precision @ center[..., None])[..., 0]
    top = torch.cat([precision, -am[..., :, None]], dim=-1)
    bottom = torch.cat([-am, ((center * am).sum(-1) - 1)[..., None]], dim=-1)[..., None, :]
    return torch.cat([top, bottom], dim=-2)


def dual_quadric_to_conic(dual_quadric: torch.Tensor, camera_matrix: torch.Tensor) -> torch.Tensor:
    """Reference: eqs (15)-(17) literally, then normalised. For tests; loses digits in float32.

    Args:
        dual_quadric: (..., 4, 4) dual quadrics ``Q*``.
        camera_matrix: (..., 3, 4) ``P = K [R | t]``.

    Returns:
        (..., 3, 3) conics ``C = (P Q* P^T)^-1`` scaled so that the field is -1 at the centre.
    """
    envelope = camera_matrix @ dual_quadric @ camera_matrix.transpose(-1, -2)  # eq. (15)
    conic = torch.linalg.inv(envelope)  # eq. (17)
    A, b, c = conic[..., :2, :2], conic[..., :2, 2:], conic[..., 2, 2]
    at_center = c - (b.transpose(-1, -2) @ torch.linalg.solve(A, b))[..., 0, 0]
    return conic / -at_center[..., None, None]
