"""Silhouette rendering: ellipsoids -> conics -> alpha images (paper section 3.4).

The composition is plain: :func:`~torchconic.projection.project_ellipsoids`
(eqs 15-17, normalised), then a rasteriser (eqs 18-19) from
:mod:`torchconic.raster`. :class:`SilhouetteRenderer` binds a
:class:`~torchconic.hand.HandModel` and :class:`~torchconic.cameras.Cameras`
so that ``renderer(x)`` maps states ``(B, 26)`` to images ``(B, C, H, W)``.
"""
from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from .cameras import Cameras
from .check import check_shape
from .ellipsoids import dual_quadric_to_ellipsoid
from .projection import Conics, project_ellipsoids
from .raster import check_render_options, rasterize_culled, rasterize_dense

__all__ = ["render_conics", "render_ellipsoids", "render_dual_quadrics", "SilhouetteRenderer"]

Method = Literal["culled", "dense"]
_RASTERIZERS = {"culled": rasterize_culled, "dense": rasterize_dense}


def _rasterizer(method: str):
    if method not in _RASTERIZERS:
        raise ValueError(f"method must be one of {sorted(_RASTERIZERS)}, got {method!r}")
    return _RASTERIZERS[method]


def _camera_tensors(cameras: Cameras, like: torch.Tensor):
    return cameras.K.to(like), cameras.R.to(like), cameras.t.to(like)


def render_conics(conics: Conics, image_size, tau: float = 0.0, edge_width: float = 0.0,
                  method: Method = "culled") -> torch.Tensor:
    """Rasterise normalised conics.

    Args:
        conics: :class:`~torchconic.projection.Conics` with (B, C, E, ...) fields.
        image_size: (H, W).
        tau: soft-min temperature (0: the paper's exact min, eq. 19).
        edge_width: edge softness, 0 (off) by default; see :mod:`torchconic.raster`.
        method: ``"culled"`` (fast, analytic derivatives) or ``"dense"`` (reference).

    Returns:
        (B, C, H, W) alpha images in [0, 1].
    """
    return _rasterizer(method)(conics.center, conics.precision, conics.valid, image_size, tau, edge_width)


def render_ellipsoids(centers: torch.Tensor, shapes: torch.Tensor, cameras: Cameras, tau: float = 0.0,
                      edge_width: float = 0.0, method: Method = "culled") -> torch.Tensor:
    """Render ellipsoids given by centre and shape matrix ``R diag(r^2) R^T``.

    Args:
        centers: (B, E, 3) in the world frame (mm).
        shapes: (B, E, 3, 3).
        cameras: C cameras sharing one image size.

    Returns:
        (B, C, H, W) alpha images: 1 at each conic's centre, 0 outside every conic.
    """
    conics = project_ellipsoids(centers, shapes, *_camera_tensors(cameras, centers))
    return render_conics(conics, cameras.image_size, tau, edge_width, method)


def render_dual_quadrics(dual_quadrics: torch.Tensor, cameras: Cameras, tau: float = 0.0,
                         edge_width: float = 0.0, method: Method = "culled") -> torch.Tensor:
    """Render any ellipsoids given as dual quadrics ``Q*`` (eq. 16).

    Ellipsoids that contain a camera centre or cross its principal plane do
    not project to ellipses; they are left out of that camera's image.

    Args:
        dual_quadrics: (B, E, 4, 4) symmetric, any scale.
        cameras: C cameras sharing one image size.
        tau, edge_width, method: as for :func:`render_conics`.

    Returns:
        (B, C, H, W) alpha images in [0, 1].

    Example:
        >>> Q = ellipsoid_dual_quadric(torch.zeros(1, 1, 3), torch.full((1, 1, 3), 10.), torch.eye(3))
        >>> render_dual_quadrics(Q, Cameras.around(num_cameras=2)).shape
        torch.Size([1, 2, 240, 320])
    """
    check_shape(dual_quadrics, ["B", "E", "4", "4"], "dual_quadrics")
    return render_ellipsoids(*dual_quadric_to_ellipsoid(dual_quadrics), cameras, tau, edge_width, method)


class SilhouetteRenderer(nn.Module):
    """Differentiable silhouette renderer of an articulated body: ``(B, D) -> (B, C, H, W)``.

    Args:
        hand: the body model (:class:`~torchconic.hand.HandModel`).
        cameras: C calibrated cameras sharing one image size.
        tau: soft-min temperature over conics; 0 is the paper's exact min (eq. 19).
        edge_width: edge softness (0 = off).
        method: ``"culled"`` (default) or ``"dense"`` (the reference path).

    Example:
        >>> hand = HandModel.default()
        >>> renderer = SilhouetteRenderer(hand, Cameras.around(num_cameras=3))
        >>> renderer(hand.rest_state(2)).shape
        torch.Size([2, 3, 240, 320])
    """

    def __init__(self, hand: nn.Module, cameras: Cameras, tau: float = 0.0, edge_width: float = 0.0,
                 method: Method = "culled"):
        super().__init__()
        check_render_options(tau, edge_width)
        _rasterizer(method)
        self.hand = hand
        self.cameras = cameras
        self.tau = float(tau)
        self.edge_width = float(edge_width)
        self.method = method

    @property
    def image_size(self):
        return self.cameras.image_size

    def conics(self, x: torch.Tensor) -> Conics:
        """Normalised conics of every ellipsoid in every camera, (B, C, E, ...)."""
        centers, shapes = self.hand.ellipsoids(x)
        return project_ellipsoids(centers, shapes, *_camera_tensors(self.cameras, x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Render states.

        Args:
            x: (B, num_dof) states.

        Returns:
            (B, C, H, W) alpha images in [0, 1].
        """
        return render_conics(self.conics(x), self.image_size, self.tau, self.edge_width, self.method)

    def extra_repr(self) -> str:
        return f"cameras={len(self.cameras)}, image_size={self.image_size}, tau={self.tau}, " \
               f"edge_width={self.edge_width}, method={self.method!r}"
