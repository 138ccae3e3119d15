"""The analytic Jacobian of rendered silhouettes, eqs (21)-(39), and the normal equations.

The chain has two parts (docs/model.md section 6):

* **geometric**: state -> bone transforms -> ellipsoids -> normalised conics,
  carried in forward mode for every state parameter by
  ``HandModel.ellipsoid_tangents(x)`` (eqs 30-39) and
  ``project_ellipsoids(..., tangents=...)`` (eqs 25-26 through the
  normalisation). Per conic this gives ``W_e`` (D, 5): the derivative of the
  conic's field ``s = 1 - d^T A d`` is **linear** in the pixel features
  ``psi(d) = [d_u^2, 2 d_u d_v, d_v^2, d_u, d_v]`` (``d = m - m0``, centred on
  the conic for float32 accuracy):

  .. math::  \\partial s / \\partial x_k = \\psi(d) \\cdot W_e[k],\\quad
      W_e[k] = [-\\dot A_{uu}, -\\dot A_{uv}, -\\dot A_{vv}, 2 (A \\dot m_0)_u, 2 (A \\dot m_0)_v];

* **pixel**: in hard mode each pixel takes the derivative of the conic that
  wins it (eqs 22-24), so ``J[p] = c_p psi_p^T W_e`` with ``c_p`` the edge
  profile's slope; the normal equations then need only per-conic 5x5 moments
  of the pixels (``J^T J = sum_e W_e^T (sum_{p won by e} c_p^2 psi_p psi_p^T) W_e``),
  never a (P, D) matrix. With the fast "twist" chain each ``W_e = w_e V_e`` factors
  through the 6 rigid-motion directions of the ellipsoid's bone (``V_e`` (6, D), shared by
  all cameras), so the moments are first reduced to 6x6 per ellipsoid, summed over the
  cameras, and mapped to (D, D) once (:func:`normal_equations`). In soft mode ``c_p`` is the exact derivative of the
  soft-min for every covering conic; pixels covered by several conics couple
  their conics, so the normal equations are accumulated from the rows of the
  covered pixels only.

:class:`Linearization` holds one such evaluation; :func:`vjp` / :func:`jvp`
are the reverse- and forward-mode products used by the custom autograd
functions of :mod:`torchconic.renderer`.
"""
from __future__ import annotations

from typing import NamedTuple, Optional, Tuple

import torch

from .ellipsoids import dual_quadric_to_ellipsoid
from .errors import TorchconicError
from .projection import Conics
from .raster import PixelPairs, RenderSettings, pixel_pairs, rasterize_pairs

__all__ = [
    "Linearization", "field_tangents", "pixel_features", "linearize", "dense_jacobian", "normal_equations",
    "vjp", "jvp", "dual_quadric_tangents", "reduced_normal_equations", "moments_from_sums", "PixelPairs",
]


class Linearization(NamedTuple):
    """A culled render together with everything its derivatives need.

    Attributes:
        image: (B, C, H, W) rendered alpha.
        pairs: the (conic, pixel) pairs evaluated (:class:`~torchconic.raster.PixelPairs`), N of them.
        coeff: (N,) ``d alpha[pixel] / d s`` per pair (0 for pairs that do not win in hard mode).
        features: (N, 5) ``psi(d)`` per pair.
        tangents: (K, D, 5) ``W_e`` per conic, K = B * C * E.
        num_dof_groups: how conics share parameters: 1 when every conic of a batch item
            depends on the same D parameters (a hand state), E when conic e depends only on
            its own ellipsoid's D parameters (dual quadrics).
        direction_tangents: optional (K, T, 5): ``W_e`` in T directions per ellipsoid (e.g. its
            6 rigid-motion twists), with ``tangents = direction_tangents`` mapped by ``directions``.
        directions: optional (B, E, T, D): each parameter's derivative as a combination of
            the T directions; with them the normal equations reduce over cameras in the
            T-dimensional space first (T x T per ellipsoid instead of D x D per conic).
    """

    image: torch.Tensor
    pairs: PixelPairs
    coeff: torch.Tensor
    features: torch.Tensor
    tangents: torch.Tensor
    num_dof_groups: int
    direction_tangents: Optional[torch.Tensor] = None
    directions: Optional[torch.Tensor] = None


def field_tangents(precision: torch.Tensor, d_center: torch.Tensor, d_precision: torch.Tensor) -> torch.Tensor:
    """Per-conic ``W`` such that ``ds/dx_k = psi(d) . W[k]`` (see the module docstring).

    Args:
        precision: (..., 2, 2) ``A``.
        d_center: (..., D, 2) derivatives of the centres ``m0``.
        d_precision: (..., D, 2, 2) derivatives of ``A``.

    Returns:
        (..., D, 5).
    """
    a_dm = (precision[..., None, :, :] @ d_center[..., None])[..., 0]
    return torch.stack([-d_precision[..., 0, 0], -d_precision[..., 0, 1], -d_precision[..., 1, 1],
                        2 * a_dm[..., 0], 2 * a_dm[..., 1]], dim=-1)


def pixel_features(d: torch.Tensor) -> torch.Tensor:
    """``psi(d) = [d_u^2, 2 d_u d_v, d_v^2, d_u, d_v]``: the field is linear in these (docs/model.md section 6).

    Args:
        d: (..., 2) pixel offsets from the conic centre.

    Returns:
        (..., 5).
    """
    du, dv = d.unbind(-1)
    # Built as contiguous rows and returned as a view with the features last: eager ops over
    # a last dimension of 5 are several times slower (the moments read the rows).
    return torch.stack([du * du, 2 * du * dv, dv * dv, du, dv]).movedim(0, -1)


def linearize(conics: Conics, d_center: torch.Tensor, d_precision: torch.Tensor, image_size: Tuple[int, int],
              settings: RenderSettings, num_dof_groups: int = 1,
              directions: Optional[torch.Tensor] = None) -> Linearization:
    """Render conics and keep what the analytic derivatives need.

    Args:
        conics: (B, C, E, ...) normalised conics.
        d_center: (B, C, E, T, 2), d_precision: (B, C, E, T, 2, 2): their tangents in T directions.
        image_size: (H, W).
        settings: the :class:`~torchconic.raster.RenderSettings` of the render.
        num_dof_groups: see :class:`Linearization`.
        directions: optional (B, E, T, D): the parameters' derivatives as combinations of the
            T tangent directions (e.g. the 6 rigid-motion twists of each ellipsoid's bone);
            None when the tangents are already per parameter (T = D).

    Returns:
        :class:`Linearization`.
    """
    B, C, E = conics.valid.shape
    H, W = image_size
    pairs = pixel_pairs(conics.center, conics.precision, conics.valid, image_size, settings.edge_width)
    center = conics.center.reshape(-1, 2)
    precision = conics.precision.reshape(-1, 2, 2)
    image, coeff, d = rasterize_pairs(center, precision, pairs, B * C * H * W, settings)
    local = field_tangents(conics.precision, d_center, d_precision)  # (B, C, E, T, 5)
    if directions is None:
        return Linearization(image.view(B, C, H, W), pairs, coeff, pixel_features(d), local.flatten(0, 2),
                             num_dof_groups)
    tangents = torch.einsum("bcetf,betd->bcedf", local, directions).flatten(0, 2)
    return Linearization(image.view(B, C, H, W), pairs, coeff, pixel_features(d), tangents, num_dof_groups,
                         local.flatten(0, 2), directions)


def _group_of_conic(lin: Linearization) -> torch.Tensor:
    """(K,) index of the parameter group each conic belongs to, in a (B * groups) flattening."""
    B, C = lin.image.shape[:2]
    K = lin.tangents.shape[0]
    E = K // (B * C)
    k = torch.arange(K, device=lin.tangents.device)
    b, e = k // (C * E), k % E
    return b * lin.num_dof_groups + (e if lin.num_dof_groups > 1 else 0)


def vjp(lin: Linearization, grad_image: torch.Tensor) -> torch.Tensor:
    """Reverse mode: ``sum_p grad_p J[p]`` from per-conic moments.

    Args:
        grad_image: (B, C, H, W) cotangent.

    Returns:
        (B, groups, D) (groups = ``lin.num_dof_groups``).
    """
    g = lin.coeff * grad_image.reshape(-1)[lin.pairs.pixel]
    K, D, _ = lin.tangents.shape
    v = torch.zeros(K, 5, dtype=g.dtype, device=g.device).index_add(0, lin.pairs.conic, g[:, None] * lin.features)
    per_conic = torch.einsum("kdf,kf->kd", lin.tangents, v)
    B = lin.image.shape[0]
    out = torch.zeros(B * lin.num_dof_groups, D, dtype=g.dtype, device=g.device)
    return out.index_add(0, _group_of_conic(lin), per_conic).view(B, lin.num_dof_groups, D)


def jvp(lin: Linearization, x_dot: torch.Tensor) -> torch.Tensor:
    """Forward mode: ``J x_dot`` as images.

    Args:
        x_dot: (B, groups, D) tangent of the parameters.

    Returns:
        (B, C, H, W).
    """
    per_conic = x_dot.reshape(-1, x_dot.shape[-1])[_group_of_conic(lin)]  # (K, D)
    field = torch.einsum("kdf,kd->kf", lin.tangents, per_conic)  # (K, 5)
    s_dot = (lin.features * field[lin.pairs.conic]).sum(-1)
    out = torch.zeros(lin.image.numel(), dtype=s_dot.dtype, device=s_dot.device)
    return out.index_add(0, lin.pairs.pixel, lin.coeff * s_dot).view(lin.image.shape)


def _pixel_rows(lin: Linearization) -> torch.Tensor:
    """(N, D) Jacobian contribution of every pair: ``coeff psi^T W_e``."""
    return torch.einsum("nf,ndf->nd", lin.coeff[:, None] * lin.features, lin.tangents[lin.pairs.conic])


def dense_jacobian(lin: Linearization) -> torch.Tensor:
    """The full Jacobian (eq. 21) as a dense matrix: for small images and tests.

    Returns:
        (B, C*H*W, D) for a shared-parameter linearisation (``num_dof_groups == 1``).
    """
    if lin.num_dof_groups != 1:
        raise TorchconicError("dense_jacobian needs parameters shared by all conics (num_dof_groups == 1)")
    B = lin.image.shape[0]
    D = lin.tangents.shape[1]
    rows = _pixel_rows(lin)
    J = torch.zeros(lin.image.numel(), D, dtype=rows.dtype, device=rows.device).index_add(0, lin.pairs.pixel, rows)
    return J.view(B, -1, D)


def normal_equations(lin: Linearization, target: torch.Tensor, settings: RenderSettings,
                     undecided: Optional[float] = None):
    """``J^T J``, ``J^T r`` and ``sum r^2`` for ``r = target - alpha``, without a dense Jacobian.

    Args:
        lin: a shared-parameter linearisation (a hand state).
        target: (B, C, H, W).
        settings: the settings ``lin`` was rendered with (hard mode: per-conic moments suffice).
        undecided: pixels whose target equals it are left out (their rows of ``J`` and ``r``
            are 0): data of unknown value, as the forearm cut's band; None: every pixel counts.

    Returns:
        JtJ (B, D, D), Jtr (B, D), cost (B,).
    """
    if undecided is not None:
        decided = target != undecided
        target = torch.where(decided, target, lin.image)
        lin = lin._replace(coeff=lin.coeff * decided.reshape(-1)[lin.pairs.pixel])
    B = lin.image.shape[0]
    K, D, _ = lin.tangents.shape
    r = (target - lin.image).reshape(B, -1)
    cost = (r * r).sum(-1)
    r = r.reshape(-1)
    pixel = lin.pairs.pixel
    batch_of_conic = _group_of_conic(lin)
    if settings.hard:
        # One winning conic per pixel: J^T J = sum_e W_e^T M_e W_e with 5x5 pixel moments
        # M_e = sum c^2 psi psi^T over the pixels e wins, accumulated with sum c psi r
        # (losing pairs have c = 0).
        moments, g = _winner_moments(lin, r.index_select(0, pixel), K)
        if lin.directions is not None:
            return (*reduced_normal_equations(lin.direction_tangents, lin.directions, moments, g), cost)
        W = lin.tangents
        jtj_k = W @ moments @ W.transpose(-1, -2)  # (K, D, D)
        jtr_k = (W @ g)[..., 0]
        JtJ = torch.zeros(B, D, D, dtype=W.dtype, device=W.device).index_add(0, batch_of_conic, jtj_k)
        Jtr = torch.zeros(B, D, dtype=W.dtype, device=W.device).index_add(0, batch_of_conic, jtr_k)
        return JtJ, Jtr, cost
    # Soft-min: rows of the covered pixels only (conics overlapping at a pixel are coupled).
    covered, where = torch.unique(pixel, return_inverse=True)
    pair_rows = _pixel_rows(lin)
    rows = torch.zeros(covered.numel(), D, dtype=pair_rows.dtype, device=pair_rows.device).index_add(
        0, where, pair_rows)
    batch = covered // (lin.image.numel() // B)
    Jtr = torch.zeros(B, D, dtype=rows.dtype, device=rows.device).index_add(0, batch, rows * r[covered, None])
    counts = torch.bincount(batch, minlength=B).tolist()
    JtJ = torch.stack([Jb.T @ Jb for Jb in rows.split(counts)])
    return JtJ, Jtr, cost


# The 5x5 moment matrix of psi = [du^2, 2 du dv, dv^2, du, dv] from the 12 monomial sums
# [du^4, du^3 dv, du^2 dv^2, du dv^3, dv^4, du^3, du^2 dv, du dv^2, dv^3, du^2, du dv, dv^2]:
# (row, column) -> (monomial, factor), upper triangle.
_MOMENT_TERMS = {(0, 0): (0, 1), (0, 1): (1, 2), (0, 2): (2, 1), (0, 3): (5, 1), (0, 4): (6, 1),
                 (1, 1): (2, 4), (1, 2): (3, 2), (1, 3): (6, 2), (1, 4): (7, 2),
                 (2, 2): (4, 1), (2, 3): (7, 1), (2, 4): (8, 1),
                 (3, 3): (9, 1), (3, 4): (10, 1), (4, 4): (11, 1)}


def _moment_map() -> list:
    """(12, 25) nested list: monomial sums -> the flattened symmetric 5x5 moments."""
    L = [[0.0] * 25 for _ in range(12)]
    for (i, j), (m, factor) in _MOMENT_TERMS.items():
        L[m][5 * i + j] = L[m][5 * j + i] = float(factor)
    return L


_MOMENT_MAP = _moment_map()


def _winner_moments(lin: Linearization, r_pair: torch.Tensor, K: int):
    """Per conic ``M = sum c^2 psi psi^T`` (K, 5, 5) and ``g = sum c r psi`` (K, 5, 1).

    The sums run over every pair (losing pairs have ``c = 0``), row-wise in a (17, N) layout:
    12 monomials of the centred offsets (degree 2-4) weighted by ``c^2`` and the 5 features
    weighted by ``c r``, reduced by conic segments in one op (pairs are sorted by conic).
    """
    du2, uv2, dv2, du, dv = lin.features.unbind(1)  # contiguous rows when from pixel_features
    uv = du * dv
    rows = torch.stack([du2 * du2, du2 * uv, du2 * dv2, uv * dv2, dv2 * dv2, du2 * du, du2 * dv, dv2 * du,
                        dv2 * dv, du2, uv, dv2, du2, uv2, dv2, du, dv])  # (17, N)
    c = lin.coeff
    rows[:12] *= c * c
    rows[12:] *= c * r_pair
    counts = torch.bincount(lin.pairs.conic, minlength=K)
    sums = torch.segment_reduce(rows, "sum", lengths=counts.expand(rows.shape[0], K), axis=1)  # (17, K)
    return moments_from_sums(sums.T)


def reduced_normal_equations(direction_tangents: torch.Tensor, directions: torch.Tensor, moments: torch.Tensor,
                             g: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """``J^T J`` and ``J^T r`` from per-conic moments through T directions per ellipsoid (the twists).

    Per ellipsoid ``m_e = sum_c w_ce M_ce w_ce^T`` (T x T, summed over the cameras), then
    ``J^T J = sum_e V_e^T m_e V_e`` with ``V_e`` (T, D) the directions, as one product.

    Args:
        direction_tangents: (B * C * E, T, 5) ``w`` per conic.
        directions: (B, E, T, D) ``V``.
        moments: (B * C * E, 5, 5) ``M = sum c^2 psi psi^T`` over each conic's winning pixels.
        g: (B * C * E, 5, 1) ``sum c r psi``.

    Returns:
        JtJ (B, D, D), Jtr (B, D).
    """
    B, E, T, D = directions.shape
    w = direction_tangents.view(B, -1, E, T, 5)
    m = (w @ moments.view(B, -1, E, 5, 5) @ w.transpose(-1, -2)).sum(1)  # (B, E, T, T)
    gt = (w @ g.view(B, -1, E, 5, 1)).sum(1)  # (B, E, T, 1)
    V = directions.reshape(B, E * T, D)
    JtJ = V.transpose(1, 2) @ (m @ directions).reshape(B, E * T, D)
    Jtr = (V.transpose(1, 2) @ gt.reshape(B, E * T, 1))[..., 0]
    return JtJ, Jtr


def moments_from_sums(sums: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """(K, 17) sums (12 weighted monomials, 5 weighted features) -> M (K, 5, 5) and g (K, 5, 1)."""
    K = sums.shape[0]
    moments = (sums[:, :12] @ torch.tensor(_MOMENT_MAP, dtype=sums.dtype, device=sums.device)).view(K, 5, 5)
    return moments, sums[:, 12:, None]


def dual_quadric_tangents(dual_quadric: torch.Tensor):
    """Derivatives of :func:`~torchconic.ellipsoids.dual_quadric_to_ellipsoid` w.r.t. the 16 entries.

    With ``Q`` symmetrised, ``sigma = -Q[3, 3]`` and ``q = Q / sigma``: ``dq = (dQ - q dsigma) / sigma``,
    ``dc = -dq[:3, 3]``, ``dS = dq[:3, :3] + dc c^T + c dc^T``; a unit change of entry (i, j) is
    the symmetric change ``(E_ij + E_ji) / 2``.

    Args:
        dual_quadric: (B, E, 4, 4).

    Returns:
        center (B, E, 3), shape (B, E, 3, 3), d_center (B, E, 16, 3), d_shape (B, E, 16, 3, 3);
        direction k is the entry ``(k // 4, k % 4)``.
    """
    center, shape = dual_quadric_to_ellipsoid(dual_quadric)
    sym = 0.5 * (dual_quadric + dual_quadric.transpose(-1, -2))
    sigma = -sym[..., 3, 3]
    sigma = torch.where(sigma == 0, torch.ones_like(sigma), sigma)[..., None, None]
    q = sym / sigma
    unit = torch.eye(16, dtype=q.dtype, device=q.device).view(16, 4, 4)
    unit = 0.5 * (unit + unit.transpose(-1, -2))
    d_sigma = -unit[:, 3, 3]  # (16,)
    dq = (unit - q[..., None, :, :] * d_sigma[:, None, None]) / sigma[..., None, :, :]
    d_center = -dq[..., :3, 3]
    outer = d_center[..., :, None] * center[..., None, None, :]
    return center, shape, d_center, dq[..., :3, :3] + outer + outer.transpose(-1, -2)
