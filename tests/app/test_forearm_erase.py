"""torchconic.app.forearm: erasing the forearm from silhouettes, and tracking with it erased."""
import dataclasses
import math

import numpy as np
import pytest
import torch

from torchconic import Cameras, HandModel, ShapeError, SilhouetteRenderer, TorchconicError
from torchconic.app.forearm import (BORDER_DEPTH, FINGER, _backward_axis, border_pixels, erase_forearm, forearm_lines,
                                    touches_border)
from torchconic.app.synth import random_trajectory
from torchconic.app.tracking import (FrameFit, TrackHistory, TrackOptions, Tracker, _kept_refit,
                                     track_sequence)
from torchconic.cameras import demo_cameras
from torchconic.forearm import with_forearm

SIZE = (120, 160)


@pytest.fixture(scope="module")
def hand():
    return HandModel.default()


@pytest.fixture(scope="module")
def arm(hand):
    return with_forearm(hand)


def _masks(model, cameras, x):
    with torch.no_grad():
        return (SilhouetteRenderer(model, cameras)(x) > 0).float()


def _poses(hand, arm):
    """(F, 28) turned, moving hands with the wrist flexed against the forearm."""
    x = random_trajectory(hand, 30, 5.0, seed=3)[::6]
    return torch.cat([x, torch.tensor([[0.25, 0.1]], dtype=x.dtype).expand(x.shape[0], 2)], 1)


def _arm_frames(hand, arm, cameras):
    """Per pose of :func:`_poses`: the pose (28,), the arm's masks (C, H, W), the hand's own pixels
    and the forearm's (the arm's masks less the hand's), both (C, H, W) bool."""
    for x in _poses(hand, arm):
        data = _masks(arm, cameras, x[None])[0]
        plain = _masks(hand, cameras, x[None, :26])[0] > 0
        yield x, data, plain, (data > 0) & ~plain


def _nearest_margin(cameras, hand, state, margin):
    """(C,) the margin in pixels at the hand's nearest ellipsoid's depth (the most pixels it spans)."""
    centers = hand.ellipsoids(state.double())[0][0]  # (E, 3)
    nearest = (torch.einsum("cij,ej->ce", cameras.R.double(), centers) + cameras.t.double()[:, None, 2]).amin(-1)
    return margin * 0.5 * (cameras.K[:, 0, 0] + cameras.K[:, 1, 1]) / nearest


def _beside_region(cameras, hand, state, margin, forearm):
    """The forearm pixels (C, H, W) beyond the wrist line and before the half-plane's cut of
    :func:`forearm_lines` at ``state``; False in views left alone."""
    direction, _, offset, active = forearm_lines(cameras, hand, state, margin_mm=margin)
    wrist = hand.joints(state.double())[0, 0]
    cam = cameras.R.double() @ wrist + cameras.t.double()  # (C, 3) the wrist in camera coordinates
    image = (cameras.K.double() @ cam[..., None])[..., 0]
    image = image[:, :2] / image[:, 2:]
    u = torch.arange(SIZE[1], dtype=torch.float64)
    v = torch.arange(SIZE[0], dtype=torch.float64)[:, None]
    along = direction[:, 0, None, None] * u + direction[:, 1, None, None] * v  # (C, H, W)
    line = (direction * image).sum(-1)[:, None, None]
    return forearm & (along > line + 1e-3) & (along <= offset[:, None, None] - 1e-3) & active[:, None, None]


@pytest.mark.parametrize("margin", [0.0, 10.0])
def test_keeps_every_hand_pixel(hand, arm, margin):
    """The cut lies beyond the hand's own silhouette's extreme (exact support of its ellipses), so no
    pixel of the hand in the given pose is erased, however it is turned; band=1 keeps them as they are."""
    cameras = demo_cameras(3, SIZE)
    for x in _poses(hand, arm):
        data = _masks(arm, cameras, x[None])[0]
        plain = _masks(hand, cameras, x[None, :26])[0] > 0
        state = x[None, :26].float()
        assert (erase_forearm(data, cameras, hand, state, margin_mm=margin)[plain] > 0).all()
        assert (erase_forearm(data, cameras, hand, state, margin_mm=margin, band=1.0)[plain] == 1).all()


def test_inner_zero_keeps_every_pixel_within_the_hands_ellipses_whole(hand, arm):
    """inner=0 (the tracker's polish at a frame's own fit): every pixel of the hand in the given pose
    keeps its value, in the half-plane's band too, with any margin; the default inner (the ellipses
    shrunk by INNER times the margin) leaves the hand's rim near the arm undecided (1/2), so the test
    can fail."""
    cameras = demo_cameras(3, SIZE)
    halved = 0
    for x, data, plain, forearm in _arm_frames(hand, arm, cameras):
        state = x[None, :26].float()
        for margin in (0.0, 5.0, 10.0):
            assert (erase_forearm(data, cameras, hand, state, margin_mm=margin, inner=0.0)[plain] == 1).all()
        cut = erase_forearm(data, cameras, hand, state, margin_mm=5.0)
        halved += int((cut[plain] == 0.5).sum())
        assert (erase_forearm(data, cameras, hand, state, margin_mm=5.0, inner=0.0)[forearm] < 1).any()
    assert halved > 0


def test_removes_the_forearm(hand, arm):
    """Forearm pixels (the arm's masks less the hand's) beyond the hand's extreme along the axis by more
    than the margin (f * margin / depth of the wrist, in pixels) are zero, and those nearer are halved:
    the hand's extreme is taken from the hand's own rendered pixels (its ellipses' support lies at most
    a pixel beyond them). Forearm pixels beside the hand, before the band, are kept (the half-plane
    alone, ``beside=False``). A view that sees the axis edge-on gets no half-plane, and beside the hand
    only data beyond the grown ellipses are set to 0. With the cut beside the hand (the default) a finger's extreme gets
    ``FINGER`` times its own margin, so the cut lies at most that far beyond the hand's extreme (the
    margin at the nearest ellipsoid's depth)."""
    cameras = demo_cameras(3, SIZE)
    margin = 10.0
    u = torch.arange(SIZE[1], dtype=torch.float64)
    v = torch.arange(SIZE[0], dtype=torch.float64)[:, None]
    upright = arm.rest_state(1, dtype=torch.float64)
    upright[0, -2:] = torch.tensor([0.25, 0.1])
    focal = 0.5 * (cameras.K[:, 0, 0] + cameras.K[:, 1, 1])
    for i, x in enumerate(torch.cat([upright, _poses(hand, arm)])):
        data = _masks(arm, cameras, x[None])[0]
        plain = _masks(hand, cameras, x[None, :26])[0] > 0
        forearm = (data > 0) & ~plain
        out = erase_forearm(data, cameras, hand, x[None, :26], margin_mm=margin, beside=False)
        full = erase_forearm(data, cameras, hand, x[None, :26], margin_mm=margin)
        direction, _, _, active = forearm_lines(cameras, hand, x[None, :26], margin_mm=margin)
        wrist = hand.joints(x[None, :26].double())[0, 0]
        pixels = margin * focal / (cameras.R @ wrist + cameras.t)[:, 2]
        nearest = _nearest_margin(cameras, hand, x[None, :26], margin)
        for c in range(3):
            along = direction[c, 0] * u + direction[c, 1] * v
            extreme = along[plain[c]].max()
            if not active[c]:  # edge-on: no half-plane; beside the hand only 0 beyond the grown ellipses
                assert torch.equal(out[c], data[c]) and torch.equal(full[c][plain[c]], data[c][plain[c]])
                assert ((full[c] == data[c]) | (full[c] == 0)).all()
                continue
            far = forearm[c] & (along > extreme + pixels[c] + 1.0)
            if i == 0:  # upright, seen from the side: the 10 mm band is a small part of the visible forearm
                assert far.sum() > 0.5 * forearm[c].sum()
            assert (out[c][far] == 0).all()
            assert (full[c][forearm[c] & (along > extreme + FINGER * nearest[c] + 1.0)] == 0).all()
            # kept whole only before the band (beside the hand), which starts at most 1 px before extreme - margin
            kept = forearm[c] & (out[c] == 1)
            assert (along[kept] <= extreme + 1.0 - pixels[c]).all()
            assert ((out[c] == 0) | (out[c] == 0.5) | (out[c] == 1)).all()


def test_cuts_the_forearm_beside_the_hand(hand, arm):
    """With the wrist flexed and deviated the forearm leaves the hand at an angle, so part of it lies
    beside the hand, before the half-plane's cut. ``beside`` zeroes the forearm pixels beyond the wrist
    line that lie farther from the hand's silhouette than the grown ellipses reach (at most twice a
    finger's margin, FINGER times the margin, at the nearest ellipsoid's depth, plus a pixel for the
    pixel grid), keeps no forearm pixel beyond the wrist line whole (those within the margin get
    the band), and keeps every hand pixel; ``beside=False`` leaves those pixels as they were."""
    import cv2

    cameras = demo_cameras(3, SIZE)
    margin = 10.0
    erased_beside = 0
    for x, data, plain, forearm in _arm_frames(hand, arm, cameras):
        state = x[None, :26]
        out = erase_forearm(data, cameras, hand, state, margin_mm=margin)
        half_plane = erase_forearm(data, cameras, hand, state, margin_mm=margin, beside=False)
        assert (out[plain] > 0).all()
        behind = _beside_region(cameras, hand, state, margin, forearm)
        pixels = _nearest_margin(cameras, hand, state, margin)
        for c in range(3):
            distance = torch.from_numpy(cv2.distanceTransform((~plain[c]).numpy().astype(np.uint8), cv2.DIST_L2, 5))
            far = behind[c] & (distance > 2 * FINGER * pixels[c] + 1.5)
            assert (out[c][far] == 0).all()
            assert (out[c][behind[c]] < 1).all()
            assert (out[c][behind[c]] <= half_plane[c][behind[c]]).all()
            erased_beside += int(((out[c] == 0) & (half_plane[c] > 0) & behind[c]).sum())
    assert erased_beside > 100  # the poses do flex the forearm beside the hand


def test_a_hand_within_the_margin_keeps_its_pixels_and_no_arm_pixel_whole(hand, arm):
    """The cut at a pose a few mm from the data's (the hand moved between the expected pose and the
    frame): every hand pixel is kept (nonzero), and no forearm pixel beyond the wrist line and before
    the half-plane's cut is kept whole. Beside the hand only the ellipses shrunk by half the margin keep
    data whole, and every point of them lies within the moved hand (its image moves by less than
    half the margin: 4-4.3 mm here), so the arm left there is halved at most; ellipses of the
    expected pose itself would keep the arm where the hand was."""
    cameras = demo_cameras(3, SIZE)
    margin = 10.0
    kept_half = 0
    for x, data, plain, forearm in _arm_frames(hand, arm, cameras):
        for shift in ([4.0, 0.0, 0.0], [0.0, -4.0, 0.0], [0.0, 3.0, 3.0]):
            state = x[None, :26].clone()
            state[0, :3] += torch.tensor(shift, dtype=state.dtype)  # the root's position (mm)
            out = erase_forearm(data, cameras, hand, state, margin_mm=margin)
            assert (out[plain] > 0).all()
            behind = _beside_region(cameras, hand, state, margin, forearm)
            assert (out[behind] < 1).all()
            kept_half += int((out[behind] == 0.5).sum())
    assert kept_half > 50  # the shifted poses' grown ellipses do reach the arm


def test_an_edge_on_axis_gets_no_half_plane_but_a_cut_beyond_the_grown_ellipses_all_around(hand):
    """A camera looking along the forearm at the wrist: the projected axis is degenerate, so no
    half-plane is cut there (``forearm_lines`` leaves it alone), and with ``beside=False`` nothing
    is erased. With ``beside`` (the default) the data outside every grown ellipse of the hand are
    set to 0 all around it (the arm, seen end-on, may lie on any side of the wrist): here a patch in
    the image's far corner; every pixel of the hand in the pose cut at is kept whole there."""
    x = hand.rest_state(1)
    wrist = hand.joints(x.double())[0, 0]
    eye = wrist - torch.tensor([0.0, 500.0, 0.0], dtype=torch.float64)  # below the wrist, on the axis
    side = demo_cameras(1, SIZE)
    cameras = Cameras(torch.cat([side.K, side.K]),
                      torch.cat([Cameras.look_at(eye[None], wrist[None], image_size=SIZE).R, side.R]),
                      torch.cat([Cameras.look_at(eye[None], wrist[None], image_size=SIZE).t, side.t]), SIZE)
    data = _masks(hand, cameras, x)[0]
    hand_pixels = data[0] > 0
    assert hand_pixels.any()
    assert forearm_lines(cameras, hand, x)[3].tolist() == [False, True]
    assert torch.equal(erase_forearm(data, cameras, hand, x, beside=False)[0], data[0])
    rows, cols = hand_pixels.nonzero(as_tuple=True)
    far_corner = (0 if rows.float().mean() > SIZE[0] / 2 else SIZE[0] - 8,
                  0 if cols.float().mean() > SIZE[1] / 2 else SIZE[1] - 8)
    patch = torch.zeros_like(hand_pixels)
    patch[far_corner[0] + 2:far_corner[0] + 6, far_corner[1] + 2:far_corner[1] + 6] = True
    # far from the hand: more than 3 times the fingers' margin (2 mm) at the nearest ellipsoid's depth
    distance = torch.cdist(patch.nonzero().float(), hand_pixels.nonzero().float()).min()
    assert distance > 3 * FINGER * _nearest_margin(cameras, hand, x, 2.0)[0]
    marked = data.clone()
    marked[0][patch] = 1.0
    out = erase_forearm(marked, cameras, hand, x, margin_mm=2.0)
    assert torch.equal(out[0][hand_pixels], marked[0][hand_pixels]) and (out[0][patch] == 0).all()
    assert (out[1][marked[1] > 0] > 0).all()  # the side view: the hand's pixels kept there too


def test_kinds_and_shapes(hand):
    cameras = demo_cameras(2, SIZE)
    x = hand.rest_state(1)
    data = _masks(hand, cameras, x)[0]
    data[:, -10:] = 1.0  # a band of "forearm" at the image bottom
    out = erase_forearm(data, cameras, hand, x)
    assert out.shape == data.shape and out.dtype == data.dtype
    assert out[:, -10:].sum() == 0
    torch.testing.assert_close(erase_forearm(data[None], cameras, hand, x), out[None])
    as_numpy = erase_forearm((255 * data).to(torch.uint8).numpy(), cameras, hand, x)
    assert isinstance(as_numpy, np.ndarray) and as_numpy.dtype == np.uint8
    np.testing.assert_array_equal(as_numpy > 0, out.numpy() > 0)
    assert not torch.equal(data, out)  # a pure function: the input is left as it was
    assert data[:, -10:].sum() > 0


def test_bad_input(hand, arm):
    cameras = demo_cameras(2, SIZE)
    data = torch.zeros(2, *SIZE)
    x = hand.rest_state(1)
    with pytest.raises(ShapeError):
        erase_forearm(torch.zeros(3, *SIZE), cameras, hand, x)
    with pytest.raises(ShapeError):
        erase_forearm(data, cameras, hand, x[:, :20])
    with pytest.raises(TorchconicError, match="has a forearm"):
        erase_forearm(data, cameras, arm, arm.rest_state(1))
    with pytest.raises(TorchconicError, match="band"):
        erase_forearm(data, cameras, hand, x, band=2.0)
    with pytest.raises(TorchconicError, match="margin"):
        erase_forearm(data, cameras, hand, x, margin_mm=-1.0)
    for inner in (-0.5, float("nan")):
        with pytest.raises(TorchconicError, match="inner must be >= 0"):
            erase_forearm(data, cameras, hand, x, inner=inner)


def _track(hand, cameras, masks, init, erase):
    """The tracker's own erasing (``TrackOptions.forearm``), without the recovery: fast, one start a frame."""
    tracker = Tracker(hand, cameras, TrackOptions(recovery=False, forearm="erase" if erase else "none"))
    assert tracker.erases_forearm == erase
    return torch.cat([f.state for f in track_sequence(tracker, masks, init=init.float())]).double()


def test_tracks_a_forearm_sequence(hand, arm):
    """6 frames at 4 degrees of wrist turn per frame with a flexed forearm, 3 cameras 160x120, the
    tracker's erasing (at the predicted pose, then the polish at the fit), against the same motion
    without a forearm: the issue's bound, the wrist's mean error and the worst joint within 1.5 times
    those without it (measured 0.27-0.28 against 0.23-0.24 mm, 1.65-2.79 against 2.41 mm: at
    160x120 a fingertip's error is not set to better than a millimetre, and the kernel's and the
    torch path's rounding land it 1 mm apart); not erased, the forearm drags the wrist down the arm
    (its worst error measured 1.23 mm, 3 times the erased 0.38), so the test can fail."""
    cameras = demo_cameras(3, SIZE)
    truth = random_trajectory(hand, 6, 4.0, seed=0)
    masks = _masks(arm, cameras, torch.cat([truth, torch.tensor([[0.2, 0.1]], dtype=truth.dtype).expand(6, 2)], 1))
    errors = {}
    ways = (("plain", _masks(hand, cameras, truth), False), ("erased", masks, True), ("arm", masks, False))
    for way, data, erase in ways:
        states = _track(hand, cameras, data.numpy(), truth[:1], erase)
        errors[way] = (hand.joints(states) - hand.joints(truth)).norm(dim=-1)  # (frames, joints) mm
    plain, erased, arm_left = errors["plain"], errors["erased"], errors["arm"]
    assert erased[:, 0].mean() <= 1.5 * plain[:, 0].mean() and erased.max() <= 1.5 * plain.max(), errors
    assert arm_left[:, 0].max() > 2.0 * erased[:, 0].max(), errors


def test_at_border_cuts_only_the_views_where_the_data_beyond_leaves_the_image(hand, arm):
    """A forearm reaches the image border; the same hand moved beyond the cut (no forearm) does not:
    with ``at_border`` only the first view is cut, the second is returned as it is."""
    cameras = demo_cameras(3, SIZE)
    x = arm.rest_state(1)
    x[0, -2:] = torch.tensor([0.25, 0.1])
    with_arm = _masks(arm, cameras, x)[0]
    assert with_arm[:, [0, -1]].any() or with_arm[:, :, [0, -1]].any()  # the arm leaves some view
    moved = hand.rest_state(1)
    moved[0, 1] -= 30.0  # the hand 30 mm down its own axis from the pose the cut is placed at
    no_arm = _masks(hand, cameras, moved)[0]
    state = hand.rest_state(1)
    for data in (with_arm, no_arm):
        cut = erase_forearm(data, cameras, hand, state)
        kept = erase_forearm(data, cameras, hand, state, at_border=True)
        for c in range(cameras.num_cameras):
            beyond = (cut[c] == 0) & (data[c] > 0)
            leaves = bool(beyond[[0, -1]].any() or beyond[:, [0, -1]].any())
            torch.testing.assert_close(kept[c], cut[c] if leaves else data[c])
    assert not torch.equal(erase_forearm(with_arm, cameras, hand, state, at_border=True), with_arm)  # the arm is cut
    cut = erase_forearm(no_arm, cameras, hand, state)
    assert ((cut == 0) & (no_arm > 0)).any()  # without at_border, the moved hand itself would be cut
    torch.testing.assert_close(erase_forearm(no_arm, cameras, hand, state, at_border=True), no_arm)


def test_cut_share_also_cuts_an_arm_that_ends_inside_the_view(hand, arm):
    """With ``at_border``, a view whose arm ends inside the image (its cut data touches no border) is
    left as it is, unless the pixels the cut sets to 0 are at least ``cut_share`` of the image; views
    whose cut data reach the border are cut either way."""
    cameras = demo_cameras(3, SIZE)
    x = arm.rest_state(1)
    x[0, -2:] = torch.tensor([0.25, 0.1])
    state = hand.rest_state(1)
    data = _masks(arm, cameras, x)[0]
    hand_pixels = _masks(hand, cameras, state)[0] > 0
    inside = data.clone()
    inside[:, :12], inside[:, -12:], inside[:, :, :12], inside[:, :, -12:] = 0, 0, 0, 0  # the arm ends inside
    inside[0, :BORDER_DEPTH, 0] = 1.0  # a run on the border (before the cut), deep enough to count
    full = erase_forearm(inside, cameras, hand, state)
    zeroed = ((inside > 0) & (full == 0)).flatten(1).sum(-1) / (SIZE[0] * SIZE[1])  # (C,) share of the image
    share = 0.007  # between the views' shares (0.56-0.82% here): some views are cut, some not
    assert (zeroed > share).any() and (zeroed < share).any()
    assert torch.equal(erase_forearm(inside, cameras, hand, state, at_border=True), inside)
    some = erase_forearm(inside, cameras, hand, state, at_border=True, cut_share=share)
    for c in range(3):
        torch.testing.assert_close(some[c], full[c] if zeroed[c] >= share else inside[c])
    assert (some[hand_pixels] > 0).all()
    # a view whose cut data reach the border is cut, with or without cut_share
    torch.testing.assert_close(erase_forearm(data, cameras, hand, state, at_border=True, cut_share=0.01),
                               erase_forearm(data, cameras, hand, state, at_border=True))
    with pytest.raises(TorchconicError, match="cut_share"):
        erase_forearm(data, cameras, hand, state, at_border=True, cut_share=2.0)


def test_at_border_without_border_pixels_returns_a_copy_and_still_checks(hand, arm):
    """No view's data touches the border: ``at_border`` returns the data unchanged, as a new array (the
    input is never shared), without projecting the hand, and bad arguments are still refused."""
    cameras = demo_cameras(2, SIZE)
    x = hand.rest_state(1)
    data = _masks(hand, cameras, x)[0]
    assert not (data[:, [0, -1]].any() or data[:, :, [0, -1]].any())
    for kind in (data, data.numpy()):
        out = erase_forearm(kind, cameras, hand, x, at_border=True)
        assert type(out) is type(kind) and out is not kind
        np.testing.assert_array_equal(np.asarray(out), np.asarray(kind))
    with pytest.raises(TorchconicError, match="has a forearm"):
        erase_forearm(data, cameras, arm, arm.rest_state(1), at_border=True)
    with pytest.raises(TorchconicError, match="margin"):
        erase_forearm(data, cameras, hand, x, margin_mm=-1.0, at_border=True)
    with pytest.raises(ShapeError):
        erase_forearm(data, cameras, hand, x[:, :20], at_border=True)


def test_border_pixels_count_data_that_leaves_the_image_not_speckle():
    """A border pixel counts when it and its inward neighbours, BORDER_DEPTH pixels in all, are > 0
    (on each of the four sides, a corner either way); one pixel short does not, nor do isolated ones."""
    d = BORDER_DEPTH
    # per side: the run's pixels from the border inwards (row, column), on a (20, 30) image
    runs = [[(k, 9) for k in range(d)], [(19 - k, 9) for k in range(d)], [(7, k) for k in range(d)],
            [(7, 29 - k) for k in range(d)]]
    for run in runs:
        deep = torch.zeros(2, 20, 30)
        for r, c in run:
            deep[1, r, c] = 1.0
        short = deep.clone()
        short[(1, *run[-1])] = 0.0  # the innermost pixel off: one pixel short
        mask = border_pixels(deep)
        assert int(mask.sum()) == 1 and bool(mask[(1, *run[0])]) and touches_border(deep)
        assert not touches_border(short)
    corner = torch.zeros(1, 10, 10)
    corner[0, 0, :d] = 0.5  # along the top border from the corner: deep across the left border only
    assert bool(border_pixels(corner)[0, 0, 0]) and int(border_pixels(corner).sum()) == 1
    speckle = (torch.rand(3, 240, 320, generator=torch.Generator().manual_seed(0)) < 0.002).float()
    assert speckle[:, [0, -1]].any() and not touches_border(speckle)  # speckle on the border does not count
    tiny = torch.ones(1, 2, 2)  # smaller than BORDER_DEPTH: its whole height and width
    assert bool(border_pixels(tiny).all())


def test_speckle_on_the_border_leaves_the_views_uncut(hand):
    """Masks of a hand alone with speckle over the whole image: at_border cuts no view (before, any
    border pixel counted, and the speckle had every view cut)."""
    cameras = demo_cameras(3, SIZE)
    state = hand.rest_state(1)
    data = _masks(hand, cameras, state)[0]
    flips = torch.rand(data.shape, generator=torch.Generator().manual_seed(1)) < 0.01
    noisy = (data > 0).logical_xor(flips).float()
    assert noisy[:, [0, -1]].any() or noisy[:, :, [0, -1]].any()
    assert torch.equal(erase_forearm(noisy, cameras, hand, state, at_border=True), noisy)
    assert not torch.equal(erase_forearm(noisy, cameras, hand, state), noisy)  # without at_border: cut


def test_the_tracker_cuts_nothing_from_speckled_masks_without_an_arm(hand):
    """Speckle over the whole image, no arm, the hand inside every view: the default tracker's poses
    are those of forearm="none" bit for bit (before, the speckle on the border had every view cut
    after the first frame, and the cut's band took data of the hand)."""
    cameras = demo_cameras(3, SIZE)
    truth = random_trajectory(hand, 4, 2.0, seed=1)
    clean = _masks(hand, cameras, truth) > 0
    assert not touches_border(clean.float())
    flips = torch.rand(clean.shape, generator=torch.Generator().manual_seed(2)) < 0.002
    noisy = clean.logical_xor(flips).float()
    assert noisy[..., [0, -1], :].any()  # speckle on the border
    states = {}
    for forearm in ("erase", "none"):
        tracker = Tracker(hand, cameras, TrackOptions(recovery=False, forearm=forearm))
        states[forearm] = torch.cat([f.state for f in track_sequence(tracker, noisy.numpy(), init=truth[:1].float())])
    assert torch.equal(states["erase"], states["none"])


@pytest.mark.parametrize("forearm, after_good, beside", [("erase", (True, True), True),
                                                          ("erase-plane", (False, False), False),
                                                          ("erase-border", (True, False), False)])
def test_every_view_is_cut_after_a_good_frame(hand, monkeypatch, forearm, after_good, beside):
    """Once a frame was good (the pose is then trusted), forearm="erase" cuts every view as soon as
    some view's data leave the image outside the hand's grown ellipses (``all_views``; the run put
    on the border here is such data), and "erase-plane" as soon as any data touch the border; the border rule before that (the first frame, at its given start, too,
    where "erase" also cuts a view whose cut takes 1% of the image), after a suspect frame and on
    data that touch no border; "erase-border" keeps the border rule always. Only "erase" also cuts
    beside the hand. (The values seen are ``at_border, all_views``: at_border False cuts every view. The
    trackers have no polish, whose own cut at the fit test_the_polish_* tests.)"""
    from torchconic.app import tracking

    seen = []
    real = tracking.erase_forearm

    shares = []

    def spy(*args, **kwargs):
        seen.append((kwargs.get("at_border"), kwargs.get("all_views", False)))
        shares.append(kwargs.get("cut_share", 0.0))
        assert kwargs.get("beside") == beside
        return real(*args, **kwargs)

    monkeypatch.setattr(tracking, "erase_forearm", spy)
    cameras = demo_cameras(2, SIZE)
    truth = random_trajectory(hand, 4, 2.0, seed=1)
    inside = _masks(hand, cameras, truth).numpy()
    assert not (inside[..., [0, -1], :].any() or inside[..., :, [0, -1]].any())
    touching = inside.copy()
    touching[:, 1, :BORDER_DEPTH, 0] = 1.0  # a run on the border of one view, deep enough to count (an arm's end)
    tracker = Tracker(hand, cameras, TrackOptions(recovery=False, forearm=forearm, polish=None))
    fits = list(track_sequence(tracker, touching, init=truth[:1].float()))
    assert not any(f.suspect for f in fits)
    assert seen == [(True, False)] + [after_good] * 3  # the first frame: only the given start is known
    # ... though "erase" also cuts a first-frame view where the cut takes 1% of the image
    assert shares == [tracking.FIRST_CUT_SHARE if beside else 0.0] + [0.0] * 3 and tracking.FIRST_CUT_SHARE == 0.01
    seen.clear()
    list(track_sequence(Tracker(hand, cameras, TrackOptions(recovery=False, forearm=forearm, polish=None)), inside,
                        init=truth[:1].float()))
    assert seen == [(True, False)] + [after_good if forearm == "erase" else (True, False)] * 3  # nothing is cut
    seen.clear()
    history = tracking.TrackHistory()
    history.update(dataclasses.replace(fits[-1], suspect=True))
    history.update(dataclasses.replace(fits[-1], suspect=True))  # tracked, but suspect: border rule
    list(track_sequence(tracker, touching[:1], history=history))
    assert seen == [(True, False)]


def test_all_views_cuts_every_view_once_an_arm_leaves_one_and_nothing_for_a_hand_at_the_border(hand, arm):
    """``all_views`` (with ``at_border``): an arm that leaves the image in one view and ends inside the
    others gets every view cut, as without ``at_border``; the hand alone leaving the image (its
    fingers on the border, within its grown ellipses) gets none; without ``at_border`` it is refused."""
    cameras = demo_cameras(3, SIZE)
    x = arm.rest_state(1)
    x[0, -2:] = torch.tensor([0.25, 0.1])
    state = hand.rest_state(1)
    data = _masks(arm, cameras, x)[0]
    inside = data.clone()
    inside[1:, :12], inside[1:, -12:], inside[1:, :, :12], inside[1:, :, -12:] = 0, 0, 0, 0  # ends inside 1, 2
    assert touches_border(inside[:1]) and not touches_border(inside[1:])
    full = erase_forearm(inside, cameras, hand, state)
    some = erase_forearm(inside, cameras, hand, state, at_border=True)
    assert torch.equal(some[1:], inside[1:]) and not torch.equal(full[1:], inside[1:])  # the border rule alone
    torch.testing.assert_close(erase_forearm(inside, cameras, hand, state, at_border=True, all_views=True), full)
    # the hand alone, shifted along its fingers until they leave the image in some view
    for shift in range(0, 200, 10):
        moved = state.clone()
        moved[0, 1] += shift
        alone = _masks(hand, cameras, moved)[0]
        if touches_border(alone):
            break
    assert touches_border(alone) and not (erase_forearm(alone, cameras, hand, moved) == alone).all()
    assert torch.equal(erase_forearm(alone, cameras, hand, moved, at_border=True, all_views=True), alone)
    with pytest.raises(TorchconicError, match="all_views"):
        erase_forearm(inside, cameras, hand, state, all_views=True)  # without at_border


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.uint8])
@pytest.mark.parametrize("at_border", [False, True])
def test_the_sparse_pixel_work_is_the_dense_reference(dtype, at_border):
    """_scaled (nonzero pixels only) equals _scaled_dense (every pixel) bit for bit: masks with speckle,
    grey levels, a camera left alone (lines at +inf; or cut beside the hand all around it, its wrist
    line at -inf), integer masks, the border rule (and every view
    cut once the arm leaves one), with and without the cut beside the hand."""
    from torchconic.app.forearm import _Beside, _scaled, _scaled_dense

    gen = torch.Generator().manual_seed(4)
    data = (torch.rand(3, 40, 50, generator=gen) > 0.6).to(torch.float64) * torch.rand(3, 40, 50, generator=gen)
    data[0, :, -3:] = 1.0  # data beyond the cut that reaches the border in camera 0
    data = (255 * (data > 0)).to(dtype) if dtype == torch.uint8 else data.to(dtype)
    direction = torch.tensor([[1.0, 0.0], [0.6, 0.8], [0.0, -1.0]])
    far = torch.tensor([35.0, 40.0, float("inf")])
    near = torch.tensor([25.0, 30.0, float("inf")])
    # The cut beside the hand: two ellipses per camera, shrunk and grown by 3 px; camera 2 left alone (+inf).
    axes = torch.tensor([[6.0, 3.0], [4.0, 2.0]], dtype=torch.float64)
    turn = torch.tensor([[[1.0, 0.0], [0.0, 1.0]], [[0.8, -0.6], [0.6, 0.8]]], dtype=torch.float64)

    def inverse(extra):
        return (turn / (axes + extra).square()[:, None, :]) @ turn.transpose(-1, -2)

    centers = torch.tensor([[24.0, 15.0], [28.0, 22.0]], dtype=torch.float64).expand(3, 2, 2)
    thick = torch.tensor([True, False]).expand(3, 2)  # the second is thinner than its shrinking: no inner ellipse
    beside = _Beside(torch.tensor([18.0, 20.0, float("inf")], dtype=torch.float64), centers,
                     inverse(-1.5).expand(3, 2, 2, 2), inverse(3.0).expand(3, 2, 2, 2), thick)
    # camera 2 left alone by the half-plane but cut beside the hand all around it (wrist line -inf)
    around = beside._replace(wrist=torch.tensor([18.0, 20.0, -float("inf")], dtype=torch.float64))
    border = border_pixels(data) if at_border else None  # the border rule's pixels, or none
    all_around = _scaled(data, direction, far, near, 0.5, None, around)[2]
    assert not torch.equal(all_around, data[2]) and ((all_around == 0) | (all_around == data[2])).all()  # no band
    assert torch.equal(_scaled(data, direction, far, near, 0.5, None, beside)[2], data[2])
    for ellipses in (None, beside, around):
        for x in (data, data[None]):
            for share in (0.0, 0.002, 0.5):  # the share of the image a view's cut takes, that cuts it
                for every in (False, True) if at_border and ellipses is not None else (False,):
                    edges = border_pixels(x) if at_border else None
                    got = _scaled(x, direction, far, near, 0.5, edges, ellipses, share, every)
                    want = _scaled_dense(x, direction, far, near, 0.5, edges, ellipses, share, every)
                    assert got.dtype == want.dtype == x.dtype and got.shape == x.shape and torch.equal(got, want)
                    if every:  # data on the border outside the ellipses: every view is cut
                        assert torch.equal(got, _scaled(x, direction, far, near, 0.5, None, ellipses))
        assert not torch.equal(_scaled(data, direction, far, near, 0.5, border, ellipses), data)  # something was cut
    plain = _scaled_dense(data, direction, far, near, 0.5, border)
    cut = _scaled_dense(data, direction, far, near, 0.5, border, beside)
    assert not torch.equal(cut, plain)  # it cut more
    # ... and kept whole what the inner ellipse holds within the half-plane's band (camera 0)
    u = torch.arange(50, dtype=torch.float64)
    offset = torch.stack(torch.broadcast_tensors(u, torch.arange(40, dtype=torch.float64)[:, None]), -1) - centers[0, 0]
    held = (torch.einsum("hwi,ij,hwj->hw", offset, inverse(-1.5)[0], offset) <= 1) & (u > near[0]) & (u <= far[0])
    held &= data[0] != 0
    assert held.any() and torch.equal(cut[0][held], data[0][held]) and (plain[0][held] != data[0][held]).all()


def _arm_inside_view_1(hand, cameras):
    """A 3-frame motion and its last frame with a 100 mm forearm (flexed), which ends inside view 1
    and leaves the image in views 0 and 2: ``(truth (3, 26), frame (1, C, H, W) with the arm, plain
    (2, C, H, W) the first two frames without it)``. After a suspect frame the border rule cuts
    views 0 and 2 at the prediction, so no data of the cut frame reaches the border any more: the
    refit must judge the frame as given (before this was tested, it judged the cut data and never
    ran here)."""
    truth = random_trajectory(hand, 3, 2.0, seed=1)
    arm = with_forearm(hand, 100.0)
    flexed = torch.cat([truth, torch.tensor([[0.3, 0.2]], dtype=truth.dtype).expand(3, 2)], 1)
    frame = _masks(arm, cameras, flexed[2:]).numpy()
    assert border_pixels(torch.from_numpy(frame[0])).flatten(1).any(-1).tolist() == [True, False, True]
    cut = erase_forearm(frame, cameras, hand, truth[1:2].float(), at_border=True)
    assert not touches_border(torch.from_numpy(cut))
    return truth, frame, _masks(hand, cameras, truth[:2]).numpy()


def _after_a_suspect_frame(hand, cameras, options, truth, frame, plain):
    """``frame`` tracked with ``options`` after ``plain`` (good frames from the truth's first pose),
    the last of them marked suspect (so the border rule cuts): its :class:`FrameFit`."""
    tracker = Tracker(hand, cameras, options)
    history = TrackHistory()
    good = list(track_sequence(tracker, plain, init=truth[:1].float(), history=history))
    assert not any(f.suspect for f in good)
    history.update(dataclasses.replace(good[-1], suspect=True))  # the last frame suspect: the border rule
    return next(track_sequence(tracker, frame, history=history))


def test_a_suspect_frame_is_refitted_with_every_view_cut_at_its_fit(hand):
    """After a suspect frame only the views whose arm reaches the border are cut, so an arm that ends
    inside a view stays in its data and keeps the frame suspect (its IoU drops). forearm="erase" then
    cuts every view at the frame's own fit and refits: the frame passes the loss test (two starts:
    the fit and the refit). "erase-border" keeps the frame as it was fitted: suspect. The hand is
    held either way (measured 7.6 / 6.0 mm at worst at 160x120; the same frame without an arm 5.1 mm)."""
    cameras = demo_cameras(3, SIZE)
    truth, frame, plain = _arm_inside_view_1(hand, cameras)
    fits = {forearm: _after_a_suspect_frame(hand, cameras, TrackOptions(recovery=False, forearm=forearm),
                                            truth, frame, plain)
            for forearm in ("erase", "erase-border")}
    error = {k: (hand.joints(f.state.double()) - hand.joints(truth[2:])).norm(dim=-1).max().item()
             for k, f in fits.items()}
    assert fits["erase-border"].suspect and min(fits["erase-border"].iou) < 0.95
    assert not fits["erase"].suspect and fits["erase"].starts == 2 and min(fits["erase"].iou) > 0.95
    assert max(error.values()) < 12.0, error


def _first_frame_with_arm(hand, cameras, seed):
    """A pose of ``random_trajectory(hand, 3, 2.0, seed)`` (its last, (1, 26)) and its frame (1, C, H, W)
    with a 100 mm forearm flexed: the first frames of the tests below."""
    truth = random_trajectory(hand, 3, 2.0, seed=seed)[2:]
    flexed = torch.cat([truth, torch.tensor([[0.3, 0.2]], dtype=truth.dtype)], 1)
    return truth, _masks(with_forearm(hand, 100.0), cameras, flexed).numpy()


@pytest.mark.parametrize("seed", [0, 3])
def test_a_suspect_first_frame_is_refitted_with_every_view_cut_at_its_given_start(hand, monkeypatch, seed):
    """The first frame's cut at its given start cuts view 1, where a 100 mm arm ends inside the image,
    only when that cut takes FIRST_CUT_SHARE of the image: set beyond reach here (as for a short arm),
    the arm stays and the frame is suspect (its IoU there below ``suspect_iou``, the only rule
    without recent frames). forearm="erase" then cuts every view at the given start and refits from
    it: the refit passes the loss test and is kept (one start more). "erase-border" keeps the frame
    as fitted: suspect. The hand is held (seed 3: refitted from the suspect fit instead, on the cut
    at the fit, the thumb's tip ended 25 mm off at IoU 0.99; from the start 3 mm)."""
    import torchconic.app.tracking as tracking

    monkeypatch.setattr(tracking, "FIRST_CUT_SHARE", 1.0)
    cameras = demo_cameras(3, SIZE)
    truth, frame = _first_frame_with_arm(hand, cameras, seed)
    fits = {forearm: next(track_sequence(Tracker(hand, cameras, TrackOptions(recovery=False, forearm=forearm)),
                                         frame, init=truth.float()))
            for forearm in ("erase", "erase-border")}
    fit, kept = fits["erase"], fits["erase-border"]
    assert kept.suspect and min(kept.iou) < TrackOptions.suspect_iou and kept.starts == 1
    assert not fit.suspect and min(fit.iou) > 0.95 and fit.starts == 2
    error = {k: (hand.joints(f.state.double()) - hand.joints(truth)).norm(dim=-1).max().item() for k, f in fits.items()}
    assert max(error.values()) < 12.0, error


def test_a_suspect_first_frame_found_by_the_search_is_not_refitted_at_its_fit(hand, monkeypatch):
    """Without a given start the first frame's fit is the only pose known: a suspect one is not cut
    and refitted at itself (tracking._recut is not called; the search is replaced by a fit from the
    truth here, suspect as above)."""
    import torchconic.app.tracking as tracking

    monkeypatch.setattr(tracking, "FIRST_CUT_SHARE", 1.0)
    cameras = demo_cameras(3, SIZE)
    truth, frame = _first_frame_with_arm(hand, cameras, 0)
    calls = []
    monkeypatch.setattr(tracking, "_recut", lambda *args, **kwargs: calls.append(args) or (args[3], args[2]))
    monkeypatch.setattr(Tracker, "search", lambda self, target, rotations=None: self.fit(target, truth.float(),
                                                                                          first=True))
    fit = next(track_sequence(Tracker(hand, cameras, TrackOptions(recovery=False)), frame))
    assert fit.suspect and not calls


def test_a_suspect_frames_refit_is_not_polished(hand, monkeypatch):
    """The refit of the frame above at its own fit (kept: it passes the loss test) was judged on the
    frame cut at that fit, not on the cut at the prediction that Tracker.polish compares with: it is
    not polished (the polish runs on the good frames' fits: ``polished`` is not empty)."""
    polished = []
    real = Tracker.polish

    def spy(self, frame, target, fit, anchor):
        polished.append(fit)
        return real(self, frame, target, fit, anchor)

    monkeypatch.setattr(Tracker, "polish", spy)
    cameras = demo_cameras(3, SIZE)
    truth, frame, plain = _arm_inside_view_1(hand, cameras)
    fit = _after_a_suspect_frame(hand, cameras, TrackOptions(recovery=False), truth, frame, plain)
    assert not fit.suspect and fit.starts == 2  # the refit, kept
    assert polished and all(f is not fit for f in polished)


def test_a_refit_that_explains_the_views_better_is_kept_while_still_suspect(hand, monkeypatch):
    """The frame above with, in another view, a disc over the hand that no cut removes (an arm seen
    end-on in front of it): the refit on the data cut at the fit stays suspect, but its cut of
    view 1's arm raises the mean camera IoU by more than RECUT_GAIN, so it is kept, flagged (two
    starts). Without that rule (RECUT_GAIN infinite) the frame keeps its first fit (one start). The
    gain is set to 0.01 here: the rule, not the default's value, is under test (the mean rises by
    about 0.02 in this frame, and a few pixels' difference between CPUs must not decide it). Without the
    arm refit, which would refit the still suspect frame (tested below)."""
    import torchconic.app.tracking as tracking

    cameras = demo_cameras(3, SIZE)
    truth, frame, plain = _arm_inside_view_1(hand, cameras)
    frame = _disc_over_view_2(frame)
    fits = {}
    for gain in (0.01, float("inf")):
        monkeypatch.setattr(tracking, "RECUT_GAIN", gain)
        fits[gain] = _after_a_suspect_frame(hand, cameras, TrackOptions(recovery=False, arm_refit=False), truth,
                                            frame, plain)
    kept, first = fits[0.01], fits[float("inf")]
    assert kept.suspect and first.suspect  # view 2's blob keeps both suspect
    assert kept.starts == 2 and first.starts == 1
    assert sum(kept.iou) > sum(first.iou) + 0.01 * len(kept.iou)
    assert kept.iou[1] > first.iou[1]  # view 1's arm cut


def _disc_over_view_2(frame):
    """``frame`` (1, C, H, W) with a disc over the middle of the hand in view 2 (an arm seen end-on)."""
    rows, cols = np.nonzero(frame[0, 2])
    yy, xx = np.mgrid[:SIZE[0], :SIZE[1]]
    frame[0, 2][(yy - rows.mean()) ** 2 + (xx - cols.mean()) ** 2 < 25.0 ** 2] = 1.0
    return frame


def test_the_arm_refit_runs_on_a_frame_the_cut_at_its_fit_leaves_suspect(hand, monkeypatch):
    """Tracker.arm_refit runs (``TrackOptions.arm_refit``, the default) only on a frame still suspect
    after the refit at its own fit: not on the frame whose refit passes, nor with ``arm_refit=False``,
    nor for ``forearm`` other than "erase"; on the frame with view 2's disc, once."""
    calls = []
    real = Tracker.arm_refit

    def spy(self, frame, fit, anchor):
        calls.append(fit.suspect)
        return real(self, frame, fit, anchor)

    monkeypatch.setattr(Tracker, "arm_refit", spy)
    cameras = demo_cameras(3, SIZE)
    truth, frame, plain = _arm_inside_view_1(hand, cameras)
    assert not _after_a_suspect_frame(hand, cameras, TrackOptions(recovery=False), truth, frame, plain).suspect
    assert calls == []  # the refit at the fit passed
    frame = _disc_over_view_2(frame)
    _after_a_suspect_frame(hand, cameras, TrackOptions(recovery=False, arm_refit=False), truth, frame, plain)
    assert calls == []
    assert Tracker(hand, cameras, TrackOptions()).refits_arm
    assert not Tracker(hand, cameras, TrackOptions(forearm="erase-border")).refits_arm
    _after_a_suspect_frame(hand, cameras, TrackOptions(recovery=False), truth, frame, plain)
    assert calls == [True]


def test_the_arm_refit_explains_the_arm_that_pulls_the_hand(hand, arm):
    """Tracker.arm_refit, 3 cameras 160x120: the hand dragged 15 mm down its arm, fitted on the frame
    as given, stays on the arm (lowest camera IoU below 0.7: the arm's pixels unexplained, measured
    0.35-0.61; joints 1.6-7.7 mm off). Refitted with the arm modelled (its entries fitted from zero),
    every view's IoU, the modelled arm's, is above 0.95 (measured 0.984-0.995) and the hand's mean
    worst-joint error is less than half the first fit's (measured 1.6 against 4.5 mm); the state is
    the hand's 26 entries, from two starts. A frame without an arm gets no refit (None)."""
    cameras = demo_cameras(3, SIZE)
    tracker = Tracker(hand, cameras, TrackOptions())
    first, refitted = [], []
    for x in _poses(hand, arm):
        truth = x[None, :26]
        frame = _masks(arm, cameras, x[None])[0].numpy()
        _, axis = _backward_axis(hand, truth)
        dragged = truth.clone()
        dragged[0, :3] += 15.0 * axis
        dragged = dragged.float()
        fit = tracker.fit(tracker.target(frame), dragged, anchor=dragged)
        refit = tracker.arm_refit(frame, fit, dragged)
        assert min(fit.iou) < 0.7 and min(refit.iou) > 0.95, (fit.iou, refit.iou)
        assert refit.state.shape == (1, 26) and refit.starts == 2
        first.append((hand.joints(fit.state.double()) - hand.joints(truth)).norm(dim=-1).max().item())
        refitted.append((hand.joints(refit.state.double()) - hand.joints(truth)).norm(dim=-1).max().item())
    assert sum(refitted) < 0.5 * sum(first), (first, refitted)
    still = _poses(hand, arm)[:1, :26]
    plain = _masks(hand, cameras, still)[0].numpy()
    fit = tracker.fit(tracker.target(plain), still.float())
    assert tracker.arm_refit(plain, fit, fit.state) is None


def test_an_arm_refit_is_kept_only_where_it_passes_the_loss_test(hand):
    """_track_frame keeps an arm refit only where it passes the loss test (``gain`` infinite), not,
    as the refit at the fit, also still suspect where its mean IoU is higher: an arm of another shape
    than the user's explains more of a view and drags the hand (measured, scripts/forearm.py with a
    1.25 times wider, 320 mm arm in the data, seed 22: the wrist 0.4-0.7 -> 1.2-3.2 mm on seven
    frames kept so)."""
    tracker = Tracker(hand, demo_cameras(2, SIZE), TrackOptions())
    history = TrackHistory()
    state = torch.zeros(1, 26)
    for cost in (100.0, 110.0, 105.0):
        history.update(FrameFit(state, cost, 5, True, True, iou=(0.97, 0.96)))
    fit = FrameFit(state, 120.0, 5, True, True, iou=(0.5, 0.6), suspect=True)
    better = FrameFit(state, 130.0, 9, True, True, starts=3, iou=(0.7, 0.75))  # still suspect, IoU higher
    assert _kept_refit(tracker, dataclasses.replace(better), fit, history) is not fit  # RECUT_GAIN's rule
    assert _kept_refit(tracker, dataclasses.replace(better), fit, history, gain=math.inf) is fit
    good = FrameFit(state, 108.0, 9, True, True, starts=3, iou=(0.96, 0.97))
    kept = _kept_refit(tracker, good, fit, history, gain=math.inf)
    assert kept is good and not kept.suspect and kept.starts == 4
    assert _kept_refit(tracker, None, fit, history) is fit


def test_the_refiner_leaves_the_cuts_undecided_pixels_out_and_the_forward_fits_count_them(hand, arm):
    """ignore_undecided (the default): the polish's and the refinement's model (Tracker.refiner) is the
    judging profile with the band (1/2) left out of its data term, the forward fits' models count it;
    the refiner is the judge itself without the option, without a cut, on field images and for a hand
    with its own forearm. On a frame cut at its pose, the refiner's cost is the judge's over the pixels
    outside the band."""
    from torchconic.app.forearm import BAND
    cameras = demo_cameras(3, SIZE)
    tracker = Tracker(hand, cameras, TrackOptions())
    assert tracker.refiner is not tracker.judge and tracker.refiner.undecided == BAND
    assert tracker.refiner.settings == tracker.judge.settings
    assert all(m.undecided is None for m in (tracker.renderer, tracker.judge, *(s[0] for s in tracker.sharp)))
    for other in (Tracker(hand, cameras, TrackOptions(ignore_undecided=False)),
                  Tracker(hand, cameras, TrackOptions(forearm="none")), Tracker(hand, cameras, TrackOptions(), binary=False),
                  Tracker(arm, cameras, TrackOptions())):
        assert other.refiner is other.judge
    x = _poses(hand, arm)[:1]
    frame = _masks(arm, cameras, x)[0].numpy()
    target = tracker.target(erase_forearm(frame, cameras, hand, x[:, :26].float(), at_border=True, all_views=True))
    band = target == BAND
    assert band.sum() > 20
    state = x[:, :26].float()
    outside = torch.where(band, SilhouetteRenderer(hand, tracker.cameras, saturation=tracker.judge.saturation)(state),
                          target)
    torch.testing.assert_close(tracker.refiner.cost(state, target), tracker.judge.cost(state, outside))


def test_the_polish_takes_the_wrist_back_down_the_hands_axis(hand, arm):
    """Tracker.polish (TrackOptions.polish), 3 cameras 320x240: a frame cut at its true pose as the
    prediction, as the tracker cuts it, leaves the hand's rim near the arm undecided, the profile's
    outward pull at the wrist's end of the hand goes, and the fit from the truth sits up the hand's
    backward axis (towards the fingers: measured -0.08 to -0.15 mm). Refined on the frame cut afresh
    at the fit, with every pixel within the fit's ellipses kept whole, it moves back down by more
    than 0.03 mm on every frame it changes (measured 0.07-0.11), and the mean offset along the axis
    is less than half as large (measured -0.03 mm). The same refinement on the frame cut at the
    fit as at the prediction (``inner`` at its default) moves it by less than 0.002 mm: the test
    fails without the whole rim. A frame the prediction's cut did not change is not polished: the
    fit itself comes back."""
    cameras = demo_cameras(3, (240, 320))
    tracker = Tracker(hand, cameras, TrackOptions())
    assert tracker.polishes and not Tracker(hand, cameras, TrackOptions(polish=None)).polishes
    assert not Tracker(hand, cameras, TrackOptions(forearm="erase-plane")).polishes
    poses = _poses(hand, arm)
    before, after = [], []
    for x in poses:
        truth = x[None, :26]
        frame = _masks(arm, cameras, x[None])[0].numpy()
        target = tracker.target(erase_forearm(frame, cameras, hand, truth.float(), at_border=True, all_views=True))
        fit = tracker.fit(target, truth.float(), anchor=truth.float())
        polished = tracker.polish(frame, target, fit, truth.float())
        if torch.equal(target, tracker.target(frame)):
            assert polished is fit
            continue
        _, axis = _backward_axis(hand, truth)
        wrists = [hand.joints(f.state.double())[0, 0] - hand.joints(truth)[0, 0] for f in (fit, polished)]
        offset = [float(w @ axis) for w in wrists]
        assert offset[1] > offset[0] + 0.03, offset
        assert polished.iterations > fit.iterations and polished.starts == fit.starts
        assert polished.iou == tracker.iou(target, polished.state)  # judged on the prediction's cut, as every frame
        before.append(offset[0])
        after.append(offset[1])
    assert len(before) >= 2
    mean_before, mean_after = sum(before) / len(before), sum(after) / len(after)
    assert mean_before < -0.05 and abs(mean_after) < 0.5 * abs(mean_before), (before, after)
    plain = _masks(hand, cameras, poses[:1, :26])[0]
    target = tracker.target(plain)
    fit = tracker.fit(target, poses[:1, :26].float())
    assert tracker.polish(plain, target, fit, None) is fit
