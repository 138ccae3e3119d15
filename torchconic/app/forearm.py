"""Erasing the forearm from silhouettes: the data beyond the wrist that the hand model cannot explain.

Real silhouettes hold the forearm (skin-colour masks reach the image border); the 26-DOF hand
has none, so LM drags the wrist down the arm. :func:`erase_forearm` removes, per camera, the
silhouette beyond the hand along the forearm's direction, given a pose of the hand (when
tracking, the previous frame's fit):

1. the hand's backward axis ``b`` in that pose: from the middle knuckle (the far end of bone
   ``metacarpal_middle``; the root bone's ``-y`` for hands without one) through the wrist (the
   root joint), and its image direction ``a`` at the projected wrist (the image motion of the
   wrist moved 1 mm along ``b``, normalised);
2. the hand's own silhouette's extent ``s`` along ``a``: the maximum over the hand's ellipsoids of
   the support function of their image ellipses, ``a . m0 + sqrt(a^T Sigma a)`` (the conics of
   :func:`~torchconic.projection.project_ellipsoids`, exact under perspective), so that no pixel
   of the model's hand in that pose lies beyond it, however the hand is turned;
3. with ``m`` = ``margin_mm`` in pixels at the wrist's depth (the room the hand has to move between
   that pose and the data), every pixel centre ``p`` with ``a . p > s + m`` is set to 0 (the
   forearm), and every one with ``s - m < a . p <= s + m`` is multiplied by ``band`` (0.5 by
   default): near the cut the data is the hand's or the forearm's, and a binary value of 1/2 costs
   the same whether the model covers it or not, so neither the rest of the forearm (a stump that
   pulls the wrist down the arm) nor a cut through the hand (that pushes it up) biases the fit.

4. with ``beside`` (the default), the arm beside the hand, and room for the fingers:

   - the wrist flexed or deviated against the hand's axis turns the arm away from ``a``, so part
     of it lies beside the hand, before the cut, where the half-plane keeps it. Of the pixels
     beyond the wrist's own line (``a . p > a . w``, ``w`` the projected wrist) and before the
     cut, those outside every ellipse of the hand grown by the margin (at each ellipsoid's depth)
     are set to 0 and the others get at most ``band``;
   - before the cut, data within the hand's ellipses shrunk by ``INNER`` times the margin (the
     argument ``inner``) is kept whole, in the half-plane's band too: a hand within that distance
     of ``state`` still covers it, so it is the hand's; everything else near the hand is
     undecided. So the arm where a finger was at ``state`` is not kept whole once the finger
     moved away from it (which pulled the finger back onto the arm), and the thumb and palm near
     the wrist keep their data;
   - the fingers' ellipsoids (those moved by a joint other than the root's) get ``FINGER`` times
     the margin, in the grown ellipses and in the half-plane's cut (``s`` + the margin, or a
     finger's own extreme + its margin, the farther): a fingertip moves 2-3 times as far as the
     wrist in a frame (17-25 mm against 8-12 in ``scripts/forearm.py``'s sequences).

   The hand in a pose within the margin of ``state`` keeps every pixel (tested), as for the
   half-plane alone. Measured on the way (a one-off harness over ``scripts/forearm.py``'s
   sequences, seeds 0-14, each rule added to the ones before): the inner ellipses got back a
   little finger pulled onto the arm for ten frames (seed 7: fingertips 1.91 -> 0.55 times the
   error without a forearm) and a lost thumb (seed 14: 55% -> 85% of frames within 10 mm).
   Tried and not kept: in a view within 30 degrees of the axis (the arm seen end-on around the
   fingers), the same cut all around the hand, not only beyond the wrist line: seed 13 62.5% ->
   95%, but a hand moving 10 degrees a frame without an arm outruns the grown ellipses there
   (``scripts/robustness.py``, 2 cameras seed 1: 100% -> 37.5%).

5. the image border (``at_border``, the tracker's setting): a view is cut only where its data
   beyond the cut leave the image (an arm does; a hand that moved past the cut does not), and with
   ``all_views`` every view as soon as some view's data leave the image outside every grown
   ellipse of the hand (data the hand cannot explain: an arm; the hand's own fingers leaving the
   image are not one). A border pixel counts when it and its inward neighbours, ``BORDER_DEPTH``
   pixels in all, are data (:func:`border_pixels`), so speckle on the border is not an arm.
   Measured (``scripts/robustness.py``, README): before these two rules the speckle of its masks
   (no arm) had every view cut on every frame, and so did a hand whose fingers left a view; the
   cut's band then took data of the hand (a fingertip curled towards the wrist lies at the hand's
   extreme along ``a``, in the band), and over seeds 0-7 the default tracker held fewer frames than
   the same tracker without any erasing.

Measured (``scripts/forearm.py``, README; 3 sequences, 4 cameras, 5 deg/frame): a hard cut at
``s + 10 mm`` (``band=1``) leaves a stump that pulls the wrist down the arm (95.8% of frames within
10 mm, fingertips 19 mm at worst); with the band, 100% and 7.6 mm, as without a forearm.

A camera that sees the axis within ``asin(min_sin)`` of its viewing ray (the hand turned edge-on:
``a`` is then ill-defined) gets no half-plane cut. With ``beside`` its data outside every grown
ellipse of the hand (step 4's) are set to 0 all around the hand, and the rest is kept whole: with
the wrist flexed or deviated, the arm seen end-on lies beside the hand on any side, not behind it,
and such a view kept up to 1,700 pixels of arm whole (measured, ``scripts/forearm.py``'s sequences
drawn for this check, seeds 46-68: seed 59's wrist 1.64 -> 1.12 times the error without an arm, and
its 4 flagged frames none; ``docs/forearm.md``). Not step 4's band there: all around the hand it
takes the rim of every finger and of the palm, and the wrist lost its hold (seed 24: 1.27 -> 1.70
times). A camera for which an ellipsoid does not project to an ellipse keeps its silhouette as it is.
No connected components: steps 2 and 4 already spare every pixel the hand can explain at that pose
(tried for step 4, the arm beside the hand cut only where it joins the data beyond the cut: as good
on 9 sequences overall, better on two, worse on one; not kept). With ``beside=False`` the cut is
the half-plane of steps 1-3 alone (``TrackOptions(forearm="erase-plane")``), and
:func:`forearm_lines` always gives its lines.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Optional, Union

import numpy as np
import torch

from ..cameras import Cameras
from ..check import check_shape
from ..errors import TorchconicError
from ..forearm import FOREARM_BONES
from ..projection import project_ellipsoids

__all__ = ["BAND", "BORDER_DEPTH", "FINGER", "INNER", "MARGIN_MM", "MIN_SIN", "border_pixels", "erase_forearm",
           "forearm_lines", "touches_border"]

MARGIN_MM = 10.0  # see scripts/forearm.py: the README's measurements per margin
BAND = 0.5  # the data's factor near the cut: undecided between hand and forearm
INNER = 0.5  # the hand's ellipses that keep data whole are shrunk by INNER * margin
FINGER = 2.0  # the fingers' ellipsoids get FINGER * margin
MIN_SIN = 0.2  # the axis within 11.5 degrees of a camera's viewing ray: that camera is left alone
KNUCKLE_BONE = "metacarpal_middle"
# A border pixel counts as data leaving the image when it and its BORDER_DEPTH - 1 inward neighbours
# are all > 0 (border_pixels): isolated speckle (0.2% of the pixels in scripts/robustness.py) is
# that deep with probability 0.002 ** 3 = 8e-9 per border pixel, an arm leaving the image is many
# pixels deep. Measured: any border pixel let speckle cut every view of masks without an arm.
BORDER_DEPTH = 3


def _check_arguments(hand, state: torch.Tensor, margin_mm: float, min_sin: float) -> None:
    """The checks of :func:`forearm_lines` (also made where :func:`erase_forearm` needs no lines)."""
    check_shape(state, ["1", str(hand.num_dof)], "state")
    if any(name in hand.bone_names for name in FOREARM_BONES):
        raise TorchconicError("erase_forearm: the hand has a forearm; give the hand without one "
                              "(the forearm's own ellipsoid would keep every forearm pixel)")
    if not (margin_mm >= 0 and 0 <= min_sin < 1):
        raise TorchconicError(f"erase_forearm: need margin_mm >= 0 and 0 <= min_sin < 1, got {margin_mm}, {min_sin}")


def _backward_axis(hand, x: torch.Tensor):
    """The wrist (3,) and the unit axis (3,) from the middle knuckle through it, at state ``x`` (1, D)."""
    joints = hand.joints(x)[0]
    if KNUCKLE_BONE in hand.bone_names:
        axis = joints[0] - joints[hand.bone_names.index(KNUCKLE_BONE) + 1]
    else:
        axis = -hand.bone_poses(x).rotations[0, 0, :, 1]
    return joints[0], axis / axis.norm().clamp_min(1e-9)


class _Beside(NamedTuple):
    """Per camera, what the cut beside the hand needs (:func:`_beside_scale`): ``wrist`` (C,) ``a . w``
    at the projected wrist (-inf for a camera the half-plane leaves alone at an edge-on axis, its
    data outside the grown ellipses set to 0 all around the hand; +inf for one left alone whole),
    the hand's image ellipses' ``centers``
    (C, E, 2), the inverse covariances (C, E, 2, 2) of those ellipses with both semi-axes shorter by
    ``INNER`` times the margin (``inner``) and longer by the margin, ``FINGER`` times it for a
    finger's (``grown``), in pixels at the ellipsoid's depth, all float64; ``thick`` (C, E) bool,
    False where the shorter semi-axis is not longer than the shrinking (no inner ellipse: a finger
    thinner than that). An ellipse with semi-axes ``p + m``, ``q + m`` holds every point within
    ``m`` of the one with ``p``, ``q``; every point of the one with ``p - m``, ``q - m`` lies at
    least ``m`` inside it."""

    wrist: torch.Tensor
    centers: torch.Tensor
    inner: torch.Tensor
    grown: torch.Tensor
    thick: torch.Tensor


@torch.no_grad()
def forearm_lines(cameras: Cameras, hand, state: torch.Tensor, margin_mm: float = MARGIN_MM,
                  min_sin: float = MIN_SIN):
    """Per camera, the line beyond which :func:`erase_forearm` erases (see the module docstring).

    Args:
        cameras: C cameras.
        hand: the :class:`~torchconic.hand.HandModel` tracked (without a forearm), D state entries.
        state: (1, D) its pose.
        margin_mm, min_sin: as for :func:`erase_forearm`.

    Returns:
        direction (C, 2) float64: unit image direction ``a`` (u, v) of the backward axis;
        support (C,) float64: the hand's silhouette's extreme ``s`` along ``a`` (pixels);
        offset (C,) float64: ``s + m``: pixels with ``a . (u, v) > offset`` are erased, those within
        ``offset - s`` of ``s`` on either side scaled by ``band``;
        active (C,) bool: False for a camera that is left alone (edge-on axis, or an ellipsoid that
        does not project to an ellipse).
    """
    return _lines(cameras, hand, state, margin_mm, min_sin, beside=False, inner=INNER)[:4]


@torch.no_grad()
def _lines(cameras: Cameras, hand, state: torch.Tensor, margin_mm: float, min_sin: float, beside: bool,
           inner: float):
    """:func:`forearm_lines`'s four values (with ``beside``, the cut ``offset`` also beyond each finger's
    extreme by its margin), the band's near line ``s - m`` (C,), and the :class:`_Beside` of the same
    pose (None unless ``beside``; its inner ellipses shrunk by ``inner`` times the margin)."""
    _check_arguments(hand, state, margin_mm, min_sin)
    f64 = torch.float64
    x = state.to(device=hand.lengths.device, dtype=f64)
    K, R, t = (v.to(device=x.device, dtype=f64) for v in (cameras.K, cameras.R, cameras.t))
    wrist, axis = _backward_axis(hand, x)
    cam = R @ wrist + t  # (C, 3) the wrist in camera coordinates
    ray = cam / cam.norm(dim=-1, keepdim=True)
    along = R @ axis  # (C, 3)
    sine = (along - (along * ray).sum(-1, keepdim=True) * ray).norm(dim=-1)  # sin(axis, viewing ray)

    def project(points):  # (C, 3) camera coordinates -> (C, 2) pixels
        hom = (K @ points[..., None])[..., 0]
        return hom[:, :2] / hom[:, 2:]

    direction = project(cam + along) - project(cam)  # the wrist moved 1 mm along the axis
    direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    centers, shapes = hand.ellipsoids(x)
    conics = project_ellipsoids(centers, shapes, K, R, t)  # (1, C, E, ...)
    m0, cov = conics.center[0], conics.covariance[0]  # (C, E, 2), (C, E, 2, 2)
    spread = torch.einsum("ci,ceij,cj->ce", direction, cov, direction).clamp_min(0).sqrt()
    extremes = (m0 * direction[:, None]).sum(-1) + spread  # (C, E) each ellipse's extreme along a
    support = extremes.amax(-1)  # (C,) the hand's extreme along a
    focal = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
    pixels = margin_mm * focal / cam[:, 2]  # (C,) the margin in pixels at the wrist's depth
    offset = support + pixels
    active = (sine >= min_sin) & conics.valid[0].all(-1) & (cam[:, 2] > 0)
    near = support - pixels
    if not beside:
        return direction, support, offset, active, near, None
    # A view left alone by the half-plane (the axis within asin(min_sin) of its viewing ray) whose
    # ellipses are ellipses gets the 0 beyond the grown ellipses all around the hand: its wrist line
    # at -inf (every pixel lies beyond it). The others left alone never reach the ellipses: +inf.
    around = ~active & conics.valid[0].all(-1) & (cam[:, 2] > 0)
    wrist = torch.where(active, (direction * project(cam)).sum(-1),
                        torch.where(around, -math.inf, math.inf).to(offset))
    # The margin in pixels at each ellipsoid's own depth (a finger nearer the camera than the wrist
    # moves more pixels for the same millimetres), FINGER times it for the fingers' ellipsoids.
    depth = torch.einsum("cij,ej->ce", R, centers[0]) + t[:, None, 2]  # (C, E)
    by = margin_mm * focal[:, None] / depth.clamp_min(1e-6)
    grown_by = torch.where(_finger_ellipsoids(hand).to(x.device), FINGER * by, by)
    offset = torch.maximum(offset, (extremes + grown_by).amax(-1))  # a finger's extreme + its margin
    # The ellipses shrunk by INNER times the margin and grown by theirs, by the eigen form
    # cov = V diag(l) V^T: semi-axes sqrt(l) - INNER m and sqrt(l) + m (the identity's where a view
    # has no ellipses: its wrist line at +inf never reaches them).
    values, vectors = torch.linalg.eigh(torch.where((active | around)[:, None, None, None], cov,
                                                    torch.eye(2, dtype=f64)))
    semi = values.clamp_min(1e-12).sqrt()

    def inverse(axes):  # (C, E, 2) semi-axes along the eigenvectors -> (C, E, 2, 2) inverse covariances
        return (vectors / axes.square()[..., None, :]) @ vectors.transpose(-1, -2)

    shrink = inner * by[..., None]
    thick = (semi > shrink).all(-1)
    shrunk = inverse(torch.where(thick[..., None], semi - shrink, semi))  # unused where not thick
    ellipses = _Beside(wrist, m0, shrunk, inverse(semi + grown_by[..., None]), thick)
    return direction, support, offset, active, near, ellipses


def _finger_ellipsoids(hand) -> torch.Tensor:
    """(E,) bool: the ellipsoids moved by a state entry other than the root's (the fingers')."""
    # _ellipsoid_moves (E, D): which state entries move each ellipsoid (the twists' own mask)
    return hand._ellipsoid_moves[:, ~hand.root_mask()].any(-1)


def erase_forearm(silhouettes: Union[torch.Tensor, np.ndarray], cameras: Cameras, hand, state: torch.Tensor,
                  margin_mm: float = MARGIN_MM, min_sin: float = MIN_SIN,
                  band: float = BAND, at_border: bool = False, beside: bool = True,
                  cut_share: float = 0.0, all_views: bool = False, inner: float = INNER
                  ) -> Union[torch.Tensor, np.ndarray]:
    """The silhouettes with the pixels beyond the hand along the forearm's direction set to 0, and those
    near the hand's end scaled by ``band``.

    A pure function (see the module docstring): nothing is changed in place.

    Args:
        silhouettes: (C, H, W) or (1, C, H, W), tensor or numpy array, any dtype (masks or fields),
            in the cameras' order and image size.
        cameras: the C cameras.
        hand: the hand tracked, **without** a forearm (e.g. ``HandModel.default()``), D state entries.
        state: (1, D) a pose of the hand near the data's (when tracking: the previous frame's fit).
        margin_mm: half-width of the band around the hand's own silhouette's extreme, in mm at the
            wrist's depth: room for the hand's motion between ``state`` and the data.
        min_sin: a camera whose viewing ray is within ``asin(min_sin)`` of the backward axis gets no
            half-plane cut: with ``beside=False`` it keeps its silhouette, with ``beside`` its data
            outside every grown ellipse of the hand are set to 0, all around the hand.
        band: the factor of the data within the band (0.5: undecided; 1: a hard cut at ``s + m``).
        at_border: cut only the views where the data beyond the cut reaches the image border (a
            forearm leaves the image; a hand that moved more than the margin does not), and leave
            the others as they are (the tracker's setting). Measured: requiring 2% of the border
            instead of any pixel (against speckle there) left real arms in some views (77.5% of
            frames within 10 mm instead of 100%, ``scripts/forearm.py``). Only when some view's
            data reach the border: else nothing is cut, whatever ``cut_share``.
        beside: also cut beside the hand (module docstring, step 4): of the pixels beyond the
            wrist along ``a`` and before the cut, those farther than the margin (a finger's:
            ``FINGER`` times it) from every ellipse of the hand's silhouette at ``state`` are set
            to 0 and the others scaled by ``band``, but data more than ``INNER`` times the margin
            inside an ellipse is kept whole (in the half-plane's band too); the cut itself also
            lies beyond each finger's extreme by its margin. The forearm leaves the hand at the
            wrist flexed and deviated against the hand's axis, so part of it lies beside the hand,
            not beyond it; the hand in a pose within the margin of ``state`` keeps every pixel.
            False: the half-plane alone.
        cut_share: with ``at_border``, also cut a view whose pixels set to 0 would be at least this
            share of the image's (an arm that ends inside the view, while the hand leaves it: the
            tracker's first frame at its given start, ``TrackOptions.forearm="erase"``); 0: the
            border alone.
        all_views: with ``at_border`` and ``beside``, cut every view as soon as some view's data
            leave the image outside every grown ellipse of the hand (data the hand within its margin
            cannot explain: an arm), or some view is cut by the border rule; else none. The
            tracker's setting once a pose is trusted: the arm leaves the image in some view, and the
            views where it ends inside are cut too, while the hand's own fingers leaving the image
            cut nothing. Views left alone (``min_sin``) do not count.
        inner: with ``beside``, data inside the hand's ellipses shrunk by this many times the margin
            is kept whole (``INNER``: room for the hand to move between ``state`` and the data); 0
            keeps every pixel within the ellipses of ``state`` itself (the tracker's polish at a
            frame's own fit, :attr:`~torchconic.app.tracking.TrackOptions.polish`).

    Returns:
        the same shape, dtype, device and kind (tensor or numpy) as ``silhouettes``.

    Raises:
        TorchconicError: bad shapes (:class:`~torchconic.errors.ShapeError`), a hand with a forearm,
            a negative margin or ``inner``, or a band outside [0, 1].

    Example (in a tracking loop, ``state`` the last fit):
        >>> clean = erase_forearm(masks, tracker.cameras, tracker.hand, state)
    """
    if not 0 <= band <= 1:
        raise TorchconicError(f"erase_forearm: band must be in [0, 1], got {band}")
    if not 0 <= cut_share <= 1:
        raise TorchconicError(f"erase_forearm: cut_share must be in [0, 1], got {cut_share}")
    if not inner >= 0:  # NaN fails too
        raise TorchconicError(f"erase_forearm: inner must be >= 0, got {inner}")
    if all_views and not (at_border and beside):
        raise TorchconicError("erase_forearm: all_views needs at_border=True and beside=True")
    as_numpy = isinstance(silhouettes, np.ndarray)
    data = torch.from_numpy(silhouettes) if as_numpy else silhouettes
    H, W = cameras.image_size
    if data.dim() == 4:
        check_shape(data, ["1", str(cameras.num_cameras), str(H), str(W)], "silhouettes")
    else:
        check_shape(data, [str(cameras.num_cameras), str(H), str(W)], "silhouettes")
    border = border_pixels(data) if at_border else None  # once: the early exit and the border rule
    if border is not None and not border.any():
        _check_arguments(hand, state, margin_mm, min_sin)
        # No view's data reaches the border, so none has a forearm to cut: the lines (a pose's
        # projection, 4-6 ms a frame) are not needed. The same values as below, a new array.
        return silhouettes.copy() if as_numpy else silhouettes.clone()
    direction, _, offset, active, near, ellipses = _lines(cameras, hand, state, margin_mm, min_sin, beside, inner)
    direction, offset, active, near = (v.to(data.device) for v in (direction, offset, active, near))
    ellipses = _Beside(*(v.to(data.device) for v in ellipses)) if beside else None
    # A camera left alone gets lines at +inf.
    inf = torch.tensor(float("inf"), dtype=torch.float64, device=data.device)
    far = torch.where(active, offset, inf).float()
    near = torch.where(active, near, inf).float()
    out = _scaled(data, direction.float(), far, near, band, border, ellipses, cut_share, all_views)
    return out.numpy() if as_numpy else out


def _beside_scale(beside: _Beside, cam: torch.Tensor, cols: torch.Tensor, rows: torch.Tensor,
                  along: torch.Tensor, plane: torch.Tensor, near: torch.Tensor, far: torch.Tensor,
                  band: float) -> torch.Tensor:
    """The factor of the cut with the arm beside the hand (``erase_forearm(beside=True)``) at the
    pixels (N,) of cameras ``cam``, columns ``cols`` and rows ``rows``, ``along`` their ``a . p``,
    ``plane`` (N,) the half-plane's factor there, ``near``, ``far`` (C,) its lines: 0 beyond ``far``;
    before it, 1 within the hand's ellipses shrunk by ``INNER`` times the margin (the hand's, as long
    as it moved less than that), else the half-plane's factor and, beyond the wrist line, at most
    ``band`` within the grown ellipses and 0 outside them; in a view whose wrist line is at -inf
    (edge-on: every pixel beyond it), 0 outside the grown ellipses and the data kept within them."""
    scale = plane.clone()
    start = torch.minimum(beside.wrist.float(), near)
    near_hand = ((along > start[cam]) & (along <= far[cam])).nonzero(as_tuple=True)[0]
    if near_hand.numel():
        c, u, v = cam[near_hand], cols[near_hand], rows[near_hand]
        inside = _in_ellipses(beside, beside.inner, c, u, v, of=beside.thick)
        behind = along[near_hand] > beside.wrist[c].float()
        # beyond the wrist line: band near the hand, 0 beyond the grown ellipses; in a view cut all
        # around the hand (its wrist line at -inf) only the 0 beyond them
        grown = _in_ellipses(beside, beside.grown, c, u, v)
        near_hand_value = torch.where(torch.isneginf(beside.wrist[c]), 1.0, band)
        lateral = torch.where(behind, torch.where(grown, near_hand_value, 0.0), 1.0).to(scale.dtype)
        scale[near_hand] = torch.where(inside, torch.ones_like(lateral), torch.minimum(plane[near_hand], lateral))
    return scale


def _in_ellipses(beside: _Beside, inverse: torch.Tensor, cam: torch.Tensor, cols: torch.Tensor,
                 rows: torch.Tensor, of: Optional[torch.Tensor] = None) -> torch.Tensor:
    """(N,) bool: whether each pixel (N,) of cameras ``cam``, columns ``cols`` and rows ``rows`` lies in
    some ellipse of its camera, centred at :class:`_Beside`'s ``centers`` with inverse covariances
    ``inverse`` (C, E, 2, 2) (its ``inner`` or ``grown``), of those ``of`` (C, E) bool marks (None:
    all). Camera by camera, the quadratic form from the inverse's entries, with no (N, E, 2, 2) copy
    of the ellipses per pixel (the same pixels as an einsum over such copies on 600 calls of
    ``scripts/forearm.py``'s frames; 7.3 against 7.5 ms a cut at 4 cameras 320x240)."""
    points = torch.stack([cols, rows], -1).double()
    xx, xy, yy = inverse[..., 0, 0], inverse[..., 0, 1] + inverse[..., 1, 0], inverse[..., 1, 1]  # (C, E)
    inside = torch.zeros(cam.shape, dtype=torch.bool, device=cam.device)
    for k in torch.unique(cam).tolist():
        pixels = (cam == k).nonzero(as_tuple=True)[0]
        offset = points[pixels, None] - beside.centers[k]  # (n, E, 2)
        x, y = offset[..., 0], offset[..., 1]
        held = (xx[k] * x + xy[k] * y) * x + yy[k] * y * y <= 1  # (n, E)
        inside[pixels] = (held if of is None else held & of[k]).any(-1)
    return inside


def _arm_leaves(beside: _Beside, on: torch.Tensor, cam: torch.Tensor, cols: torch.Tensor,
                rows: torch.Tensor) -> torch.Tensor:
    """() bool: whether some of the pixels (N,) marked ``on`` (data on the border, deep enough) lie
    outside every grown ellipse of the hand, in a view that is not left alone: the arm's. An edge-on
    view (its wrist line at -inf, cut beyond the grown ellipses all the same) does not count either."""
    on = (on & torch.isfinite(beside.wrist)[cam]).nonzero(as_tuple=True)[0]
    if not on.numel():
        return torch.zeros((), dtype=torch.bool, device=cam.device)
    return ~_in_ellipses(beside, beside.grown, cam[on], cols[on], rows[on]).all()


def _scaled(data: torch.Tensor, direction: torch.Tensor, far: torch.Tensor, near: torch.Tensor, band: float,
            border: Optional[torch.Tensor], beside: Optional[_Beside] = None, cut_share: float = 0.0,
            all_views: bool = False) -> torch.Tensor:
    """:func:`erase_forearm`'s pixel work on the nonzero pixels of ``data`` only (a zero stays zero):
    the same values as :func:`_scaled_dense`, its reference (tested), for a tenth of the time on
    masks (a hand covers a few percent of a view).

    ``data`` (C, H, W) or (1, C, H, W); ``direction`` (C, 2), ``far``, ``near`` (C,) float32;
    ``border``: :func:`border_pixels` of ``data`` for the border rule (``erase_forearm(at_border=True)``),
    None: no border rule; ``beside``: the cut beside the hand (:func:`_beside_scale`), None: none;
    ``cut_share``, ``all_views``: as for :func:`erase_forearm`.
    """
    C, H, W = data.shape[-3:]
    flat = data.reshape(C, H * W)
    cam, pixel = (flat != 0).nonzero(as_tuple=True)
    rows, cols = pixel // W, pixel % W
    # a . p at the pixel centres p = (column, row), in float32 as the dense form (|a . p| < 1e4 px).
    along = direction[cam, 0] * cols.float() + direction[cam, 1] * rows.float()
    scale = torch.where(along > far[cam], 0.0, torch.where(along > near[cam], band, 1.0))
    if beside is not None:
        scale = _beside_scale(beside, cam, cols, rows, along, scale, near, far, band)
    values = flat[cam, pixel]
    if border is not None:
        edge = border.reshape(C, H * W)[cam, pixel]
        zeroed = (values > 0) & (scale == 0)
        leaves = torch.zeros(C, dtype=torch.bool, device=data.device).index_put_((cam,), zeroed & edge, accumulate=True)
        if cut_share > 0:
            count = torch.zeros(C, dtype=torch.long, device=data.device)
            count.index_put_((cam,), zeroed.long(), accumulate=True)
            leaves |= count >= cut_share * H * W
        if all_views:  # every view once some view's border data are the arm's (or some view is cut)
            leaves = (leaves.any() | _arm_leaves(beside, edge & (values > 0), cam, cols, rows)).expand(C)
        scale = torch.where(leaves[cam], scale, torch.ones_like(scale))
    out = flat.clone()
    out[cam, pixel] = (values * scale).to(data.dtype)  # integer masks (0 / 255) get 127 in the band
    return out.reshape(data.shape)


def _scaled_dense(data: torch.Tensor, direction: torch.Tensor, far: torch.Tensor, near: torch.Tensor, band: float,
                  border: Optional[torch.Tensor], beside: Optional[_Beside] = None, cut_share: float = 0.0,
                  all_views: bool = False) -> torch.Tensor:
    """The reference form of :func:`_scaled`: every pixel of every view (C, H, W)."""
    C, H, W = data.shape[-3:]
    u = torch.arange(W, dtype=torch.float32, device=data.device)
    v = torch.arange(H, dtype=torch.float32, device=data.device)
    along = direction[:, 0, None, None] * u + direction[:, 1, None, None] * v[:, None]
    scale = torch.where(along > far[:, None, None], 0.0, torch.where(along > near[:, None, None], band, 1.0))
    # every pixel's camera, column and row (N = C H W,)
    cam = torch.arange(C, device=data.device)[:, None, None].expand(C, H, W).reshape(-1)
    cols = torch.arange(W, device=data.device).expand(C, H, W).reshape(-1)
    rows = torch.arange(H, device=data.device)[:, None].expand(C, H, W).reshape(-1)
    if beside is not None:
        scale = _beside_scale(beside, cam, cols, rows, along.reshape(-1), scale.reshape(-1), near, far,
                              band).reshape(C, H, W)
    if border is not None:
        border = border.reshape(scale.shape)
        beyond = (data.reshape(scale.shape) > 0) & (scale == 0)
        # (C,): the data beyond the cut leaves the image, BORDER_DEPTH pixels deep
        leaves = (beyond & border).flatten(1).any(-1)
        if cut_share > 0:
            leaves |= beyond.flatten(1).sum(-1) >= cut_share * H * W  # or is a large part of it
        if all_views:  # every view once some view's border data are the arm's (or some view is cut)
            on = ((data.reshape(scale.shape) > 0) & border).reshape(-1)
            leaves = (leaves.any() | _arm_leaves(beside, on, cam, cols, rows)).expand(C)
        scale = torch.where(leaves[:, None, None], scale, torch.ones_like(scale))
    return (data * scale).to(data.dtype)


def border_pixels(data: torch.Tensor, depth: int = BORDER_DEPTH) -> torch.Tensor:
    """(..., H, W) bool: the border pixels of ``data`` (..., H, W) where the data leaves the image,
    each > 0 with its ``depth - 1`` inward neighbours (across the border it lies on; a corner
    either way), so that isolated speckle on the border does not count (:data:`BORDER_DEPTH`).
    An image smaller than ``depth`` either way uses its whole height or width."""
    H, W = data.shape[-2:]
    out = torch.zeros(data.shape, dtype=torch.bool, device=data.device)
    dh, dw = min(depth, H), min(depth, W)
    out[..., 0, :] = (data[..., :dh, :] > 0).all(-2)
    out[..., -1, :] |= (data[..., H - dh:, :] > 0).all(-2)
    out[..., :, 0] |= (data[..., :, :dw] > 0).all(-1)
    out[..., :, -1] |= (data[..., :, W - dw:] > 0).all(-1)
    return out


def touches_border(data: torch.Tensor) -> bool:
    """Whether any view of ``data`` (..., H, W) leaves the image: a border pixel of :func:`border_pixels`
    (> 0, and :data:`BORDER_DEPTH` pixels deep, not speckle)."""
    return bool(border_pixels(data).any())
