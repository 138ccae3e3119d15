"""Conic fields to images, eqs (18)-(19): the paper's min, a soft-min, and culling.

Every conic is normalised (see :mod:`torchconic.projection`), so its field at
pixel ``m`` is ``d^T A d - 1`` with ``d = m - m0``: -1 at the centre, 0 on the
contour. The renderer returns the alpha-like image ``alpha = -P`` (eq. 19),
i.e. per conic ``s = 1 - d^T A d`` clamped at 0, and per pixel

* **hard** (``tau = 0``): ``alpha = max_e s_e`` (the paper's min over conics);
* **soft** (``tau > 0``): the weighted mean ``sum_e a_e w_e / sum_e w_e`` with
  ``w_e = a_e^2 exp(a_e / tau)``. It stays in [0, 1] (a mean of values in
  [0, 1]), is smooth where conics overlap (a conic entering at its contour has
  weight and slope 0), equals the hard result wherever a single conic covers
  the pixel, and differs from it by at most O(tau) (exponentially less away
  from ties between conics);
* optional **edge softness** ``edge_width = w > 0``: the per-conic profile
  becomes ``(s + w)^2 / (4w)`` for ``|s| < w`` (``s`` for ``s >= w``, 0 below
  ``-w``), a C1 ramp that lets gradients reach pixels just outside a contour
  (up to ``d^T A d = 1 + w``). Off by default, because it moves the contour;
* optional **saturation** ``sigma < 1``: the profile becomes
  ``min(a / sigma, 1)``, flat (1) inside the ellipse ``s >= sigma`` and a ramp
  near the contour, closer to a binary silhouette than the paper's paraboloid
  (``sigma = 1``, the default, is the paper's profile).

Coordinates are centred on each conic (``d = m - m0`` with integer ``m``), so
float32 loses no digits to the cancellation of raw ``m^T C m``.

Two implementations: :func:`rasterize_dense` (every pixel x every conic, plain
autograd; the reference) and :func:`rasterize_culled`, which evaluates only the
pixel-conic pairs inside each conic's support (exact row spans) and carries its own analytic
backward and forward-mode derivative: the field is linear in the conic's
coefficients (docs/model.md section 6), ``ds/dm0 = 2 A d``, ``ds/dA = -d d^T``.
On CPU the same computation runs as loops in C (:mod:`torchconic.cpu_kernel`: the same
pixels, winners and values; soft mode within rounding, see
:func:`~torchconic.cpu_kernel.soft_margin`), and so does its backward where only reverse
mode is wanted (:func:`~torchconic.backend.kernel_differentiates`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple, Tuple

import torch
from torch.autograd.function import once_differentiable

from . import cpu_kernel
from .backend import kernel_applies, kernel_differentiates, wants_derivative
from .check import check_shape
from .errors import TorchconicError

__all__ = ["PixelPairs", "RenderSettings", "check_settings", "pixel_pairs", "rasterize_culled", "rasterize_dense",
           "rasterize_pairs"]


Method = Literal["culled", "dense"]
METHODS = ("culled", "dense")


@dataclass(frozen=True)
class RenderSettings:
    """How conic fields become pixels: one validated, immutable value passed down the whole chain.

    Attributes:
        tau: soft-min temperature over conics; 0 is the paper's exact min (eq. 19).
        edge_width: C1 edge softness ``w`` in [0, 1) (0: the paper's hard-edged field).
        saturation: flat-top profile ``min(alpha / saturation, 1)`` in (0, 1] (1: the paper's paraboloid).
        method: ``"culled"`` (exact row-span culling, analytic derivatives, the CPU kernel where it
            applies) or ``"dense"`` (every conic at every pixel, plain autograd: the reference).

    Raises:
        TorchconicError: a value out of its range, naming it.

    Example:
        >>> RenderSettings(tau=0.05).hard
        False
    """

    tau: float = 0.0
    edge_width: float = 0.0
    saturation: float = 1.0
    method: Method = "culled"

    def __post_init__(self) -> None:
        for name in ("tau", "edge_width", "saturation"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise TorchconicError(f"{name} must be a number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if not self.tau >= 0:
            raise TorchconicError(f"tau must be >= 0 (0 = the paper's hard min), got {self.tau}")
        if not 0 <= self.edge_width < 1:
            raise TorchconicError(f"edge_width must be in [0, 1), got {self.edge_width}")
        if not 0 < self.saturation <= 1:
            raise TorchconicError(f"saturation must be in (0, 1] (1 = the paper's profile), got {self.saturation}")
        if self.method not in METHODS:
            raise TorchconicError(f"method must be one of {list(METHODS)}, got {self.method!r}")

    @property
    def hard(self) -> bool:
        """The paper's exact min (``tau == 0``): one winning conic per pixel."""
        return self.tau == 0


def check_settings(settings: RenderSettings) -> RenderSettings:
    """``settings`` if it is a :class:`RenderSettings` (validated when made), else a TorchconicError naming it."""
    if not isinstance(settings, RenderSettings):
        raise TorchconicError(f"settings: expected a RenderSettings, got {type(settings).__name__}")
    return settings


def _check_conics(center: torch.Tensor, precision: torch.Tensor, valid: torch.Tensor, settings: RenderSettings) -> None:
    """The shared argument checks of the rasterisers (both take the same arguments)."""
    bound = check_shape(center, ["B", "C", "E", "2"], "center")
    check_shape(precision, [str(bound[k]) for k in "BCE"] + ["2", "2"], "precision")
    check_shape(valid, [str(bound[k]) for k in "BCE"], "valid")
    check_settings(settings)


def _profile(s: torch.Tensor, settings: RenderSettings) -> Tuple[torch.Tensor, torch.Tensor]:
    """Per-conic alpha from ``s = 1 - d^T A d`` and its slope d alpha / d s."""
    edge_width, saturation = settings.edge_width, settings.saturation
    if edge_width == 0:
        inside = s > 0
        alpha, slope = torch.where(inside, s, torch.zeros_like(s)), inside.to(s.dtype)
    else:
        w = edge_width
        ramp = (s + w).clamp(min=0)
        full = s >= w
        alpha = torch.where(full, s, ramp * ramp / (4 * w))
        slope = torch.where(full, torch.ones_like(s), ramp / (2 * w))
    if saturation == 1:
        return alpha, slope
    below = alpha < saturation
    return (torch.where(below, alpha / saturation, torch.ones_like(alpha)),
            torch.where(below, slope / saturation, torch.zeros_like(slope)))


def _soft_weights(a: torch.Tensor, a_max: torch.Tensor, tau: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """Soft-min weights ``a^2 exp(a / tau)`` (shifted by the pixel's max for range) and their slope."""
    e = torch.exp((a - a_max) / tau)
    return a * a * e, (2 * a + a * a / tau) * e


def rasterize_dense(
    center: torch.Tensor,
    precision: torch.Tensor,
    valid: torch.Tensor,
    image_size: Tuple[int, int],
    settings: RenderSettings = RenderSettings(),
) -> torch.Tensor:
    """Reference rasteriser: every conic at every pixel, differentiable by plain autograd.

    Args:
        center: (B, C, E, 2) conic centres (u, v) in pixels.
        precision: (B, C, E, 2, 2) ``A``; the conic's field is ``d^T A d - 1``.
        valid: (B, C, E) bool; invalid conics are left out.
        image_size: (H, W).
        settings: tau, edge width and saturation (:class:`RenderSettings`; its ``method`` is not read).

    Returns:
        (B, C, H, W) alpha images in [0, 1].
    """
    _check_conics(center, precision, valid, settings)
    tau = settings.tau
    H, W = image_size
    u = torch.arange(W, dtype=center.dtype, device=center.device)
    v = torch.arange(H, dtype=center.dtype, device=center.device)
    du = u - center[..., 0, None, None]  # (B, C, E, 1, W)
    dv = v[:, None] - center[..., 1, None, None]  # (B, C, E, H, 1)
    A = precision[..., None, None, :, :]
    s = 1 - (A[..., 0, 0] * du * du + (A[..., 0, 1] + A[..., 1, 0]) * du * dv + A[..., 1, 1] * dv * dv)
    a = _profile(s, settings)[0] * valid[..., None, None].to(s.dtype)  # (B, C, E, H, W)
    if tau == 0:
        return a.amax(dim=2)
    w = _soft_weights(a, a.detach().amax(dim=2, keepdim=True), tau)[0]
    num, den = (a * w).sum(2), w.sum(2)
    return torch.where(den > 0, num / torch.where(den > 0, den, torch.ones_like(den)), torch.zeros_like(den))


class PixelPairs(NamedTuple):
    """The (conic, pixel) pairs a culled render evaluates; all (N,) long.

    Attributes:
        conic: index into the conics flattened over (B, C, E).
        pixel: index into the images flattened over (B, C, H, W).
        u, v: the pixel's column and row.
    """

    conic: torch.Tensor
    pixel: torch.Tensor
    u: torch.Tensor
    v: torch.Tensor


def _expand(counts: torch.Tensor):
    """For segments of the given lengths: each element's segment and its index within it."""
    total = int(counts.sum())
    segment = torch.repeat_interleave(torch.arange(counts.numel(), device=counts.device), counts,
                                      output_size=total)
    offset = torch.arange(total, device=counts.device) - (torch.cumsum(counts, 0) - counts)[segment]
    return segment, offset


@torch.no_grad()
def pixel_pairs(
    center: torch.Tensor, precision: torch.Tensor, valid: torch.Tensor, image_size: Tuple[int, int],
    edge_width: float = 0.0,
) -> PixelPairs:
    """Every pixel inside the support of each valid conic: exact culling, row by row.

    The support is the ellipse ``d^T A d <= r`` with ``r = 1 + edge_width``. It spans
    the rows ``|d_v| <= sqrt(r Sigma_vv)`` (``Sigma = A^-1``), and in the row at offset
    ``d_v`` the columns ``|d_u + A_uv d_v / A_uu| <= sqrt(r A_uu - det(A) d_v^2) / A_uu``.
    Only those pixels are listed, so no pair is evaluated outside its conic.
    Costs two device-to-host syncs (the number of rows and of pairs).

    Args:
        center: (B, C, E, 2); precision: (B, C, E, 2, 2); valid: (B, C, E).
        image_size: (H, W).
        edge_width: widens the support as the edge profile does.

    Returns:
        :class:`PixelPairs`, ordered by conic and, within a conic, row-major.
    """
    H, W = image_size
    E = valid.shape[2]
    c = center.reshape(-1, 2)
    A = precision.reshape(-1, 2, 2)
    a, b, cc = A[:, 0, 0], A[:, 0, 1], A[:, 1, 1]
    det = a * cc - b * b
    ok = valid.reshape(-1) & (det > 0) & (a > 0)
    det = torch.where(ok, det, torch.ones_like(det))
    a = torch.where(ok, a, torch.ones_like(a))
    reach = 1.0 + edge_width

    def span(lo, hi, size):
        # Clip to the image before rounding: a huge ellipse centred far outside the image
        # still covers the part of it that it overlaps (and no integer overflows).
        lo = torch.nan_to_num(lo, nan=float(size)).clamp(0, size)
        hi = torch.nan_to_num(hi, nan=-1.0).clamp(-1, size - 1)
        return torch.ceil(lo).long(), torch.floor(hi).long()

    half_v = torch.sqrt((reach * a / det).clamp(min=0))
    v_lo, v_hi = span(c[:, 1] - half_v, c[:, 1] + half_v, H)
    rows = (v_hi - v_lo + 1).clamp(min=0) * ok.long()
    row_conic, row_offset = _expand(rows)
    # One gather of the packed per-conic values per row (instead of one per value).
    per_conic = torch.stack([c[:, 0], c[:, 1], b / a, det, reach * a, 1 / a, v_lo.to(c.dtype)], 1)
    cu, cv, slope, det_r, ra, inv_a, v_lo_r = per_conic.index_select(0, row_conic).unbind(1)
    v = v_lo_r.long() + row_offset
    dv = v.to(c.dtype) - cv
    half_u = torch.sqrt((ra - det_r * dv * dv).clamp(min=0)) * inv_a
    mid = cu - slope * dv
    u_lo, u_hi = span(mid - half_u, mid + half_u, W)
    pair_row, pair_offset = _expand((u_hi - u_lo + 1).clamp(min=0))
    # And one gather of the packed per-row integers per pair.
    row_start = (row_conic // E * H + v) * W + u_lo  # the pixel index of the row's first pair
    conic, pixel, u, v = torch.stack([row_conic, row_start, u_lo, v], 1).index_select(0, pair_row).unbind(1)
    return PixelPairs(conic, pixel + pair_offset, u + pair_offset, v)


def _pair_field(center: torch.Tensor, precision: torch.Tensor, pairs: PixelPairs, need_ad: bool = True):
    """Centred offsets (N, 2), ``A d`` (N, 2; None unless ``need_ad``) and ``s = 1 - d^T A d`` (N,).

    Pair quantities are computed as contiguous (N,) rows and returned as (N, 2) transposed
    views of (2, N) buffers: eager ops over a small last dimension are several times slower.
    """
    # One gather of the packed per-conic parameters instead of several fancy indexings.
    packed = torch.stack([center[:, 0], center[:, 1], precision[:, 0, 0], precision[:, 0, 1], precision[:, 1, 1]])
    cu, cv, a, b, c = packed.index_select(1, pairs.conic).unbind(0)  # (5, N) -> rows
    du = pairs.u.to(center.dtype) - cu
    dv = pairs.v.to(center.dtype) - cv
    adu = a * du + b * dv
    adv = b * du + c * dv
    s = 1 - (du * adu + dv * adv)
    d = torch.stack([du, dv]).T
    return d, (torch.stack([adu, adv]).T if need_ad else None), s


def _blend_pairs(a: torch.Tensor, pixel: torch.Tensor, num_pixels: int, tau: float, need_coeff: bool = True):
    """Per-pixel hard or soft max of pair values; returns the flat image and d image / d a per pair."""
    image = torch.zeros(num_pixels, dtype=a.dtype, device=a.device)
    image = image.scatter_reduce(0, pixel, a, "amax", include_self=True)
    if tau == 0 and not need_coeff:
        return image, None
    if tau == 0:
        # The winning conic of each pixel (eq. 23): the first pair reaching the pixel's max
        # (exact ties are rare: identical conics), found with a second scatter rather than a
        # check that would need the covered-pixel count (a host sync and two full-image passes).
        ids = torch.arange(a.numel(), device=a.device)
        candidate = torch.where((a == image.index_select(0, pixel)) & (a > 0), ids, a.numel())
        first = torch.full((num_pixels,), a.numel(), dtype=ids.dtype, device=a.device)
        first = first.scatter_reduce_(0, pixel, candidate, "amin")
        return image, (first.index_select(0, pixel) == ids).to(a.dtype)
    w, dw = _soft_weights(a, image[pixel], tau)
    num = torch.zeros_like(image).index_add(0, pixel, a * w)
    den = torch.zeros_like(image).index_add(0, pixel, w)
    safe = torch.where(den > 0, den, torch.ones_like(den))
    image = torch.where(den > 0, num / safe, torch.zeros_like(num))
    return image, (w + (a - image[pixel]) * dw) / safe[pixel]


def rasterize_pairs(center: torch.Tensor, precision: torch.Tensor, pairs: PixelPairs, num_pixels: int,
                    settings: RenderSettings, need_coeff: bool = True):
    """Blend the pixel-conic pairs of a culled render into flat images.

    Args:
        center: (K, 2) conic centres; precision: (K, 2, 2); K = B * C * E.
        pairs: from :func:`pixel_pairs`.
        num_pixels: B * C * H * W.

    Returns:
        image (num_pixels,), coeff (N,) = d image[pixel] / d s per pair (eqs 22-23:
        the winner's slope in hard mode; None unless ``need_coeff``), and the pairs'
        centred offsets d (N, 2).
    """
    d, _, s = _pair_field(center, precision, pairs, need_ad=False)
    a, slope = _profile(s, settings)
    image, d_image_d_a = _blend_pairs(a, pairs.pixel, num_pixels, settings.tau, need_coeff)
    if not need_coeff:
        return image, None, d
    return image, d_image_d_a * slope, d


class _CulledRaster(torch.autograd.Function):
    """Culled rasterisation with the analytic pixel derivative (backward and forward mode)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(center, precision, conic, pixel, u, v, num_pixels, settings):
        image, coeff, _ = rasterize_pairs(center, precision, PixelPairs(conic, pixel, u, v), num_pixels, settings)
        return image, coeff

    @staticmethod
    def setup_context(ctx, inputs, output):
        center, precision, conic, pixel, u, v = inputs[:6]
        coeff = output[1]
        ctx.mark_non_differentiable(coeff)
        ctx.save_for_backward(center, precision, conic, pixel, u, v, coeff)
        ctx.save_for_forward(center, precision, conic, pixel, u, v, coeff)
        ctx.num_conics = center.shape[0]
        ctx.num_pixels = inputs[6]

    @staticmethod
    def backward(ctx, grad_image, _grad_coeff):
        center, precision, conic, pixel, u, v, coeff = ctx.saved_tensors
        d, Ad, _ = _pair_field(center, precision, PixelPairs(conic, pixel, u, v))
        g = coeff * grad_image[pixel]  # d loss / d s per pair
        K = ctx.num_conics
        grad_center = torch.zeros(K, 2, dtype=g.dtype, device=g.device).index_add(0, conic, 2 * g[:, None] * Ad)
        outer = -g[:, None, None] * d[:, :, None] * d[:, None, :]
        grad_precision = torch.zeros(K, 2, 2, dtype=g.dtype, device=g.device).index_add(0, conic, outer)
        return grad_center, grad_precision, None, None, None, None, None, None

    @staticmethod
    def jvp(ctx, d_center, d_precision, *_):
        center, precision, conic, pixel, u, v, coeff = ctx.saved_tensors
        d, Ad, _ = _pair_field(center, precision, PixelPairs(conic, pixel, u, v))
        s_dot = 2 * (Ad * d_center[conic]).sum(-1) - (d[:, :, None] * d_precision[conic] * d[:, None, :]).sum((-1, -2))
        image_dot = torch.zeros(ctx.num_pixels, dtype=s_dot.dtype, device=s_dot.device).index_add(0, pixel, coeff * s_dot)
        return image_dot, None


class _KernelRaster(torch.autograd.Function):
    """The culled render in the C kernel, its backward the kernel's VJP (CPU, reverse mode only).

    :func:`~torchconic.cpu_kernel.field_vjp` gives per conic ``v = sum g coeff psi(d)``; as in
    :class:`_CulledRaster`, ``d/dm0 = sum 2 g A d = 2 A (v_u, v_v)`` and ``d/dA = -sum g d d^T``.
    """

    @staticmethod
    def forward(ctx, center, precision, valid, image_size, settings):
        raster = cpu_kernel.field_raster(center, precision, valid, image_size, settings)
        ctx.save_for_backward(center, precision, valid, raster.image)
        ctx.rest = raster.top, raster.den  # not outputs: kept on ctx
        ctx.image_size, ctx.settings = image_size, settings
        return raster.image

    @staticmethod
    @once_differentiable  # second derivatives: the torch path has none either
    def backward(ctx, grad_image):
        center, precision, valid, image = ctx.saved_tensors
        raster = cpu_kernel.FieldRaster(image, *ctx.rest)
        v = cpu_kernel.field_vjp(center, precision, valid, ctx.image_size, ctx.settings, raster,
                                 grad_image.to(center.dtype))
        a, b, c = precision[..., 0, 0], precision[..., 0, 1], precision[..., 1, 1]  # A d reads A_uv only
        grad_center = 2 * torch.stack([a * v[..., 3] + b * v[..., 4], b * v[..., 3] + c * v[..., 4]], -1)
        off = -0.5 * v[..., 1]
        grad_precision = torch.stack([-v[..., 0], off, off, -v[..., 2]], -1).unflatten(-1, (2, 2))
        return grad_center, grad_precision, None, None, None


def rasterize_culled(
    center: torch.Tensor,
    precision: torch.Tensor,
    valid: torch.Tensor,
    image_size: Tuple[int, int],
    settings: RenderSettings = RenderSettings(),
) -> torch.Tensor:
    """Fast rasteriser: only pixels inside each conic's support are evaluated (exact row spans).

    Same arguments and result as :func:`rasterize_dense` (and equal to it up to
    float rounding); gradients and ``torch.func.jacfwd`` use the analytic
    pixel derivative. Second derivatives are not supported.

    Returns:
        (B, C, H, W) alpha images in [0, 1].
    """
    _check_conics(center, precision, valid, settings)
    H, W = image_size
    B, C, _ = valid.shape
    if kernel_applies(center, precision):  # the C loops: the same pixels, winners and blend
        return cpu_kernel.field_raster(center, precision, valid, image_size, settings).image
    if kernel_differentiates(center) and kernel_differentiates(precision):  # and its VJP as the backward
        return _KernelRaster.apply(center, precision, valid, (H, W), settings)
    pairs = pixel_pairs(center.detach(), precision.detach(), valid, image_size, settings.edge_width)
    flat = (center.reshape(-1, 2), precision.reshape(-1, 2, 2))
    if not (wants_derivative(center) or wants_derivative(precision)):
        return rasterize_pairs(*flat, pairs, B * C * H * W, settings, need_coeff=False)[0].view(B, C, H, W)
    return _CulledRaster.apply(*flat, *pairs, B * C * H * W, settings)[0].view(B, C, H, W)
