"""Silhouette rendering: ellipsoids -> conics -> alpha images (paper section 3.4).

The composition is plain: :func:`~torchconic.projection.project_ellipsoids`
(eqs 15-17, normalised), then a rasteriser (eqs 18-19) from
:mod:`torchconic.raster`. :class:`SilhouetteRenderer` binds a
:class:`~torchconic.hand.HandModel` and :class:`~torchconic.cameras.Cameras`
so that ``renderer(x)`` maps states ``(B, 26)`` to images ``(B, C, H, W)``.
"""
from __future__ import annotations

from typing import Callable, Literal, Optional, Tuple

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from . import cpu_kernel
from . import jacobian as _jac
from .backend import kernel_applies, kernel_differentiates, wants_derivative
from .cameras import Cameras
from .check import check_shape
from .ellipsoids import dual_quadric_to_ellipsoid
from .errors import TorchconicError
from .hand import HandModel
from .precision import LOW_PRECISION, autocast_disabled, outside_autocast
from .projection import Conics, project_ellipsoid_tangents, project_ellipsoid_twists, project_ellipsoids
from .raster import Method, RenderSettings, check_settings, rasterize_culled, rasterize_dense

__all__ = ["RenderSettings", "SilhouetteRenderer", "render_conics", "render_dual_quadrics", "render_ellipsoids"]

Derivative = Literal["analytic", "autograd"]
_RASTERIZERS = {"culled": rasterize_culled, "dense": rasterize_dense}
_DEFAULT = RenderSettings()


def _settings(settings: Optional[RenderSettings], tau: float, edge_width: float, method: Method,
              saturation: float) -> RenderSettings:
    """One validated :class:`RenderSettings` from either ``settings`` or the loose keyword arguments."""
    if settings is None:
        return RenderSettings(tau, edge_width, saturation, method)
    check_settings(settings)
    if (tau, edge_width, saturation, method) != (_DEFAULT.tau, _DEFAULT.edge_width, _DEFAULT.saturation,
                                                 _DEFAULT.method):
        raise TorchconicError("give either settings or tau/edge_width/saturation/method, not both")
    return settings


class _AnalyticRender(torch.autograd.Function):
    """Render with the fully analytic derivative of docs/model.md section 6 (backward and forward mode).

    ``linearize(params) -> Linearization``; ``params`` is (B, D) for shared parameters (a
    hand state) or (B, E, ...) with ``groups = E`` per-ellipsoid parameter blocks.
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(params, linearize: Callable, groups: int):
        lin = linearize(params)
        return lin.image, lin.coeff, lin.features, lin.tangents, lin.pairs.conic, lin.pairs.pixel

    @staticmethod
    def setup_context(ctx, inputs, output):
        ctx.mark_non_differentiable(*output[1:])
        ctx.save_for_backward(*output)
        ctx.save_for_forward(*output)
        ctx.groups = inputs[2]
        ctx.param_shape = inputs[0].shape

    @staticmethod
    def _linearization(ctx) -> _jac.Linearization:
        image, coeff, features, tangents, conic, pixel = ctx.saved_tensors
        pairs = (conic, pixel, None, None)
        return _jac.Linearization(image, _jac.PixelPairs(*pairs), coeff, features, tangents, ctx.groups)

    @staticmethod
    def backward(ctx, grad_image, *_):
        with autocast_disabled():  # backward runs under the caller's autocast state, not the forward's
            grad = _jac.vjp(_AnalyticRender._linearization(ctx), grad_image.float()
                            if grad_image.dtype in LOW_PRECISION else grad_image)
        return grad.reshape(ctx.param_shape), None, None

    @staticmethod
    def jvp(ctx, params_dot, *_):
        lin = _AnalyticRender._linearization(ctx)
        x_dot = params_dot.reshape(params_dot.shape[0], ctx.groups, -1)
        with autocast_disabled():
            return _jac.jvp(lin, x_dot), None, None, None, None, None


class _KernelRender(torch.autograd.Function):
    """Render in the C kernel; the backward is the kernel's VJP through the analytic tangents (CPU, reverse mode).

    The fast path of :class:`_AnalyticRender` (the same derivative, docs/model.md section 6):
    ``prepare(params)`` gives the conics ``center`` (B, C, E, 2), ``precision`` (B, C, E, 2, 2),
    ``valid`` (B, C, E), their field tangents (B, C, E, T, 5) in T directions (``ds/dt = psi . W[t]``)
    and either directions (B, E, T, D) mapping those to the batch item's D shared parameters
    (a hand state: the bones' twists) or None, when the T directions are the parameters of the
    conic's own ellipsoid (``params`` (B, E, ...) with T entries each: dual quadrics). The
    kernel's per-conic sums ``v = sum g coeff psi`` (:func:`~torchconic.cpu_kernel.field_vjp`)
    then give ``d loss / dt = W v``, summed over the cameras and mapped by the directions.
    """

    @staticmethod
    def forward(ctx, params, prepare: Callable, image_size, settings: RenderSettings):
        with torch.no_grad():
            conics = prepare(params.detach())
        raster = cpu_kernel.field_raster(*conics[:3], image_size, settings)
        ctx.save_for_backward(raster.image)
        ctx.conics, ctx.rest = conics, raster[1:]  # not outputs: kept on ctx
        ctx.image_size, ctx.settings, ctx.param_shape = image_size, settings, params.shape
        return raster.image

    @staticmethod
    @once_differentiable  # second derivatives: the torch path has none either
    def backward(ctx, grad_image):
        image, = ctx.saved_tensors
        center, precision, valid, tangents, directions = ctx.conics
        with autocast_disabled():  # backward runs under the caller's autocast state, not the forward's
            v = cpu_kernel.field_vjp(center, precision, valid, ctx.image_size, ctx.settings,
                                     cpu_kernel.FieldRaster(image, *ctx.rest), grad_image.to(center.dtype))
            grad = cpu_kernel.tangent_vjp(v, tangents, directions)
        return grad.reshape(ctx.param_shape), None, None, None


def _camera_tensors(cameras: Cameras, like: torch.Tensor):
    """The cameras' K, R, t in ``like``'s dtype and device."""
    return cameras.K.to(like), cameras.R.to(like), cameras.t.to(like)


@outside_autocast
def render_conics(conics: Conics, image_size, tau: float = 0.0, edge_width: float = 0.0, method: Method = "culled",
                  saturation: float = 1.0, *, settings: Optional[RenderSettings] = None) -> torch.Tensor:
    """Rasterise normalised conics.

    Args:
        conics: :class:`~torchconic.projection.Conics` with (B, C, E, ...) fields.
        image_size: (H, W).
        tau, edge_width, method, saturation: the fields of :class:`~torchconic.raster.RenderSettings`
            (soft-min temperature, edge softness, rasteriser, flat-top profile), or
        settings: all of them as one :class:`~torchconic.raster.RenderSettings`.

    Returns:
        (B, C, H, W) alpha images in [0, 1].
    """
    settings = _settings(settings, tau, edge_width, method, saturation)
    return _RASTERIZERS[settings.method](conics.center, conics.precision, conics.valid, image_size, settings)


@outside_autocast
def render_ellipsoids(centers: torch.Tensor, shapes: torch.Tensor, cameras: Cameras, tau: float = 0.0,
                      edge_width: float = 0.0, method: Method = "culled", saturation: float = 1.0, *,
                      settings: Optional[RenderSettings] = None) -> torch.Tensor:
    """Render ellipsoids given by centre and shape matrix ``R diag(r^2) R^T``.

    Args:
        centers: (B, E, 3) in the world frame (mm).
        shapes: (B, E, 3, 3).
        cameras: C cameras sharing one image size.
        tau, edge_width, method, saturation, settings: as for :func:`render_conics`.

    Returns:
        (B, C, H, W) alpha images: 1 at each conic's centre, 0 outside every conic.
    """
    settings = _settings(settings, tau, edge_width, method, saturation)
    conics = project_ellipsoids(centers, shapes, *_camera_tensors(cameras, centers))
    return render_conics(conics, cameras.image_size, settings=settings)


@outside_autocast
def render_dual_quadrics(dual_quadrics: torch.Tensor, cameras: Cameras, tau: float = 0.0, edge_width: float = 0.0,
                         method: Method = "culled", saturation: float = 1.0, *,
                         settings: Optional[RenderSettings] = None) -> torch.Tensor:
    """Render any ellipsoids given as dual quadrics ``Q*`` (eq. 16).

    Ellipsoids that contain a camera centre or cross its principal plane do
    not project to ellipses; they are left out of that camera's image.

    Args:
        dual_quadrics: (B, E, 4, 4) symmetric, any scale.
        cameras: C cameras sharing one image size.
        tau, edge_width, method, saturation, settings: as for :func:`render_conics`.

    Returns:
        (B, C, H, W) alpha images in [0, 1].

    Example:
        >>> Q = ellipsoid_dual_quadric(torch.zeros(1, 1, 3), torch.full((1, 1, 3), 10.), torch.eye(3))
        >>> render_dual_quadrics(Q, Cameras.around(num_cameras=2)).shape
        torch.Size([1, 2, 240, 320])
    """
    settings = _settings(settings, tau, edge_width, method, saturation)
    check_shape(dual_quadrics, ["B", "E", "4", "4"], "dual_quadrics")
    if settings.method == "culled" and wants_derivative(dual_quadrics):
        # Analytic derivative w.r.t. each ellipsoid's own 16 entries (eqs 25-26 and the pixel moments).
        if kernel_differentiates(dual_quadrics):  # the C kernel renders and runs the backward
            def prepare(q):
                centers, shapes, d_centers, d_shapes = _jac.dual_quadric_tangents(q)
                conics, d_m, d_a = project_ellipsoid_tangents(centers, shapes, *_camera_tensors(cameras, q),
                                                              d_centers, d_shapes)
                tangents = _jac.field_tangents(conics.precision, d_m, d_a)
                return conics.center, conics.precision, conics.valid, tangents, None

            return _KernelRender.apply(dual_quadrics, prepare, cameras.image_size, settings)

        def linearize(q):
            centers, shapes, d_centers, d_shapes = _jac.dual_quadric_tangents(q)
            conics, d_m, d_a = project_ellipsoid_tangents(centers, shapes, *_camera_tensors(cameras, q),
                                                          d_centers, d_shapes)
            return _jac.linearize(conics, d_m, d_a, cameras.image_size, settings, q.shape[1])

        return _AnalyticRender.apply(dual_quadrics, linearize, dual_quadrics.shape[1])[0]
    return render_ellipsoids(*dual_quadric_to_ellipsoid(dual_quadrics), cameras, settings=settings)


class SilhouetteRenderer(nn.Module):
    """Differentiable silhouette renderer of an articulated body: ``(B, D) -> (B, C, H, W)``.

    Args:
        hand: the body model (:class:`~torchconic.hand.HandModel`, or any module with its
            ``ellipsoids``, ``ellipsoid_twists`` and ``ellipsoid_tangents`` methods).
        cameras: C calibrated cameras sharing one image size.
        tau: soft-min temperature over conics; 0 is the paper's exact min (eq. 19).
        edge_width: edge softness (0 = off).
        method: ``"culled"`` (default) or ``"dense"`` (the reference path, plain autograd).
        derivative: for ``"culled"``: ``"analytic"`` (default) differentiates the whole chain
            state -> conics -> pixels analytically (eqs 21-39) in both autograd modes;
            ``"autograd"`` keeps the analytic pixel part but lets autograd differentiate the
            geometry, so gradients also reach the hand's and cameras' tensors.
        saturation: flat-top profile below 1, closer to binary silhouettes (1 = the paper's field).
        settings: tau, edge_width, saturation and method as one :class:`~torchconic.raster.RenderSettings`
            (instead of the loose arguments).
        undecided: a target value that means "unknown" (a mask's regions of no information): pixels
            whose target equals it add nothing to :meth:`cost` and :meth:`normal_equations` (their
            rows of ``J`` and ``r`` are 0). As data, a value of 1/2 draws the model's edge onto it
            (its cost ``(1/2 - alpha)^2`` is least at alpha = 1/2); docs/forearm.md measures both
            on the tracker's forearm cut, whose band is 1/2. None: every pixel counts.

    On the CPU the compiled kernel computes the same images (hard and soft), the hard-mode
    normal equations (:func:`torchconic.backend.kernel_applies` decides) and, for autograd's
    reverse mode with the analytic derivative, the backward (``loss.backward()``: the kernel's
    VJP, :func:`torchconic.backend.kernel_differentiates` decides); forward-mode AD,
    ``torch.func`` transforms and CUDA take the torch path.

    Example:
        >>> hand = HandModel.default()
        >>> renderer = SilhouetteRenderer(hand, Cameras.around(num_cameras=3))
        >>> renderer(hand.rest_state(2)).shape
        torch.Size([2, 3, 240, 320])
    """

    def __init__(self, hand: nn.Module, cameras: Cameras, tau: float = 0.0, edge_width: float = 0.0,
                 method: Method = "culled", derivative: Derivative = "analytic", saturation: float = 1.0, *,
                 settings: Optional[RenderSettings] = None, undecided: Optional[float] = None):
        super().__init__()
        if derivative not in ("analytic", "autograd"):
            raise TorchconicError(f"derivative must be 'analytic' or 'autograd', got {derivative!r}")
        self.settings = _settings(settings, tau, edge_width, method, saturation)
        self.hand = hand
        self.cameras = cameras
        self.derivative = derivative
        self.undecided = None if undecided is None else float(undecided)

    # The settings' fields, read-only (a renderer with other settings is a new renderer).
    tau = property(lambda self: self.settings.tau)
    edge_width = property(lambda self: self.settings.edge_width)
    saturation = property(lambda self: self.settings.saturation)
    method = property(lambda self: self.settings.method)

    @property
    def image_size(self) -> Tuple[int, int]:
        return self.cameras.image_size

    def _cameras_like(self, x: torch.Tensor):
        return _camera_tensors(self.cameras, x)

    def conics(self, x: torch.Tensor) -> Conics:
        """Normalised conics of every ellipsoid in every camera, (B, C, E, ...)."""
        centers, shapes = self.hand.ellipsoids(x)
        return project_ellipsoids(centers, shapes, *self._cameras_like(x))

    @outside_autocast
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Render states.

        Args:
            x: (B, num_dof) states.

        Returns:
            (B, C, H, W) alpha images in [0, 1].
        """
        if self.method == "culled" and self.derivative == "analytic" and wants_derivative(x):
            self.hand._check_state(x)
            if kernel_differentiates(x):  # the learning path: render and backward in the C kernel
                return _KernelRender.apply(x, self._kernel_conics, self.image_size, self.settings)
            return _AnalyticRender.apply(x, self.linearize, 1)[0]
        return self._render(x)

    def _kernel_conics(self, x: torch.Tensor):
        """``_KernelRender``'s conics of ``x`` (no derivative wanted): centres, precisions, valid,
        field tangents under the bones' 6 twists, and the twists (B, E, 6, D) of the state."""
        cams = self._cameras_like(x)
        centers, shapes, twists = self.hand.ellipsoid_twists(x)
        if kernel_applies(centers, shapes, *cams):
            return (*cpu_kernel.project_twists(centers, shapes, *cams), twists)
        conics, d_m, d_a = project_ellipsoid_twists(centers, shapes, *cams)
        return conics.center, conics.precision, conics.valid, _jac.field_tangents(conics.precision, d_m, d_a), twists

    def _render(self, x: torch.Tensor) -> torch.Tensor:
        cams = self._cameras_like(x)
        if self._kernel_renders(x, cams):  # the same image, in loops
            center, precision, valid = cpu_kernel.project_conics(*cpu_kernel.hand_ellipsoids(self.hand, x), *cams)
            return cpu_kernel.field_raster(center, precision, valid, self.image_size, self.settings).image
        return render_conics(self.conics(x), self.image_size, settings=self.settings)

    def _kernel_renders(self, x: torch.Tensor, cams) -> bool:
        """Whether the C kernel renders ``x`` (the hand's ellipsoids, their conics and the raster):
        culled settings, a :class:`~torchconic.hand.HandModel`, and no derivative wanted of the
        state, the cameras or the hand's own tensors."""
        return self.method == "culled" and isinstance(self.hand, HandModel) and self.hand.uses_kernel(x, *cams)

    def _check_target(self, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """``target`` as (B, C, H, W) in ``x``'s dtype; a ShapeError (a ValueError) naming ``target`` otherwise."""
        check_shape(target, [str(x.shape[0]), str(len(self.cameras)), *map(str, self.image_size)], "target")
        if target.device != x.device:
            raise TorchconicError(f"target: expected a tensor on {x.device} (the state's device), got {target.device}")
        if target.is_complex():
            raise TorchconicError(f"target: expected real silhouettes in [0, 1], got {target.dtype}")
        return target.to(x.dtype)

    @torch.no_grad()
    def linearize(self, x: torch.Tensor, chain: Literal["twist", "paper"] = "twist") -> _jac.Linearization:
        """Render ``x`` and keep the analytic derivative's ingredients (see :mod:`torchconic.jacobian`).

        Args:
            x: (B, num_dof).
            chain: ``"twist"`` (fast, default) differentiates each ellipsoid's projection in the
                6 rigid-motion directions of its bone and maps them to the state with the
                bones' twists; ``"paper"`` carries all 26 tangents through eqs (30)-(39) (the
                reference; both agree to rounding).
        """
        cams = self._cameras_like(x)
        if chain == "twist":
            centers, shapes, twists = self.hand.ellipsoid_twists(x)
            conics, d_m, d_a = project_ellipsoid_twists(centers, shapes, *cams)
            return _jac.linearize(conics, d_m, d_a, self.image_size, self.settings, directions=twists)
        if chain != "paper":
            raise TorchconicError(f"chain must be 'twist' or 'paper', got {chain!r}")
        centers, shapes, d_centers, d_shapes = self.hand.ellipsoid_tangents(x)
        conics, d_m, d_a = project_ellipsoid_tangents(centers, shapes, *cams, d_centers, d_shapes)
        return _jac.linearize(conics, d_m, d_a, self.image_size, self.settings)

    def jacobian(self, x: torch.Tensor, method: Literal["analytic", "jacfwd"] = "analytic") -> torch.Tensor:
        """Dense Jacobian of the images w.r.t. the state (eq. 21); for small images and tests.

        Args:
            x: (B, num_dof).
            method: ``"analytic"`` (eqs 21-39) or ``"jacfwd"`` (``torch.func.jacfwd`` through
                the geometry, with the culled rasteriser's own forward-mode rule).

        Returns:
            (B, C*H*W, num_dof).
        """
        if method == "analytic":
            return _jac.dense_jacobian(self.linearize(x))
        if method != "jacfwd":
            raise TorchconicError(f"method must be 'analytic' or 'jacfwd', got {method!r}")
        def single(xi):
            return self._render(xi[None]).reshape(-1)
        return torch.stack([torch.func.jacfwd(single)(xi) for xi in x])

    @outside_autocast
    def normal_equations(self, x: torch.Tensor, target: torch.Tensor):
        """Gauss-Newton normal equations for ``r = target - renderer(x)`` (paper eq. 3).

        Built from per-conic pixel moments (hard mode) or covered-pixel rows (soft mode),
        never a dense (C*H*W, D) Jacobian.

        Args:
            x: (B, num_dof); target: (B, C, H, W) silhouettes or alpha images in [0, 1].

        Returns:
            JtJ (B, D, D), Jtr (B, D), cost (B,) = sum r^2.
        """
        target = self._check_target(x, target)
        cams = self._cameras_like(x)
        # The CPU fast path (hard mode; soft mode sums covered-pixel rows): the hand's kinematics,
        # the conics, their pixels' moments and the reduction in one call into C, equal to the torch
        # path to rounding (tests/test_cpu_kernel.py; the reduction in double instead of x's dtype).
        if self.settings.hard and self._kernel_renders(x, cams):
            JtJ, Jtr, cost = cpu_kernel.hand_equations(self.hand, x, *cams, self.image_size, self.settings, target,
                                                       undecided=self.undecided)
            return JtJ.to(x.dtype), Jtr.to(x.dtype), cost.to(x.dtype)
        return _jac.normal_equations(self.linearize(x), target, self.settings, self.undecided)

    @outside_autocast
    @torch.no_grad()
    def cost(self, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """``sum (target - renderer(x))^2`` per batch item, (B,), over the decided pixels (``undecided``);
        ``target`` as for :meth:`normal_equations`."""
        target = self._check_target(x, target)
        r = target - self._render(x)
        if self.undecided is not None:
            r = r.masked_fill(target == self.undecided, 0.0)
        return (r * r).flatten(1).sum(-1)

    @torch.no_grad()
    def overlap(self, x: torch.Tensor, target: torch.Tensor, above: float = 0.5,
                band: Optional[float] = None) -> torch.Tensor:
        """How the silhouettes of ``x`` (alpha > 0) overlap the data's, ``target > above``, per image.

        Args:
            x: (B, num_dof) states.
            target: (B, C, H, W) as for :meth:`normal_equations`.
            above: the data's silhouette threshold.
            band: pixels with ``|target - 1/2| <= band`` count in neither union (undecided); None:
                every pixel is decided.

        Returns:
            (B, C, 2) int64: the pixels in both silhouettes, and the decided pixels in either
            (their IoU is the first over the second).

        The C kernel counts the render's positive pixels without writing the image (the same
        pixels to the bit, ``cpu_kernel.silhouette_overlap``); the torch path renders and counts.
        """
        target = self._check_target(x, target)
        cams = self._cameras_like(x)
        if self.settings.hard and self._kernel_renders(x, cams):
            center, precision, valid = cpu_kernel.project_conics(*cpu_kernel.hand_ellipsoids(self.hand, x), *cams)
            return cpu_kernel.silhouette_overlap(center, precision, valid, self.image_size, self.settings, target,
                                                 above, band)
        return _overlap_reference(self._render(x) > 0, target, above, band)

    def extra_repr(self) -> str:
        return f"cameras={len(self.cameras)}, image_size={self.image_size}, {self.settings}, " \
               f"derivative={self.derivative!r}" + (f", undecided={self.undecided}" if self.undecided is not None else "")


def _overlap_reference(model: torch.Tensor, target: torch.Tensor, above: float, band: Optional[float]) -> torch.Tensor:
    """:meth:`SilhouetteRenderer.overlap` from the model's silhouettes ``model`` (B, C, H, W) bool: (B, C, 2) int64."""
    data = target > above
    decided = (target - 0.5).abs() > band if band is not None else torch.ones_like(data)
    both = (model & data).flatten(-2).sum(-1)
    either = ((model | data) & decided).flatten(-2).sum(-1)
    return torch.stack([both, either], -1)

