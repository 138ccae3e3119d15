"""The C kernel of the CPU fast path against the torch path it mirrors, and its checked boundary.

The two paths are compared by tolerances derived from rounding, not bitwise, so that either
may be refactored: see :func:`_pair_bounds` for the derivation.
"""
import contextlib
import logging
import threading
import warnings

import pytest
import torch

import torchconic as tc
from torchconic import backend, cpu_kernel
from torchconic import jacobian as _jac
from torchconic.cameras import demo_cameras
from torchconic.errors import ShapeError, TorchconicError
from torchconic.projection import project_ellipsoid_twists
from torchconic.raster import RenderSettings, pixel_pairs, rasterize_pairs

pytestmark = pytest.mark.skipif(not cpu_kernel.available(), reason="no C compiler: the torch path is used")

H, W = 60, 80


@pytest.fixture(scope="module")
def hand():
    return tc.HandModel.default()


def _cameras_like(cams, x):
    return cams.K.to(x), cams.R.to(x), cams.t.to(x)


def _scene(hand, dtype, batch=2, seed=0, cameras=3):
    cams = demo_cameras(cameras, (H, W), distance=420.0).to(dtype=dtype)
    gen = torch.Generator().manual_seed(seed)
    x = hand.rest_state(batch, dtype=torch.float64)
    x[:, 3:] += 0.3 * torch.randn(batch, 23, generator=gen, dtype=torch.float64)
    x[:, :3] += 8 * torch.randn(batch, 3, generator=gen, dtype=torch.float64)
    x = x.to(dtype)
    target = (tc.SilhouetteRenderer(hand, cams)(x + 0.03) > 0).to(dtype)
    return cams, x, target


def _conics(hand, cams, x):
    with backend.torch_only():
        return tc.SilhouetteRenderer(hand, cams).conics(x)


def test_torch_only_blocks_restore_the_kernel(hand):
    x = hand.rest_state(1, dtype=torch.float64)
    with backend.torch_only():
        with backend.torch_only():
            assert not backend.kernel_applies(x)
        assert not backend.kernel_applies(x)
        assert cpu_kernel.available()  # the library itself is not affected
    assert backend.kernel_applies(x)
    assert not backend.kernel_applies(x.to("meta"))  # a non-CPU tensor: the torch path


# ---------------------------------------------------------------- rounding-derived tolerances

def _profile64(s, w, sat):
    """The documented per-conic profile (torchconic.raster), in float64."""
    a = s.clamp(min=0) if w == 0 else torch.where(s >= w, s, (s + w).clamp(min=0) ** 2 / (4 * w))
    return a if sat == 1 else (a / sat).clamp(max=1)


def _pair_bounds(center, precision, pairs, settings):
    """Per (conic, pixel) pair, bounds [lo, hi] on the alpha any float implementation computes.

    Both paths compute ``s = 1 - d^T A d`` with ``d = (u, v) - m0`` in the inputs' dtype. Each of
    the ~6 roundings (d, A d, d^T A d, 1 - q) has relative error eps on a value of magnitude at
    most ``m = |d|^T |A| |d|`` (or 1), so ``|s - s_exact| <= 8 eps (1 + m)`` (8: the op count with
    headroom; ``m / q`` is the conditioning). The profile is monotone in ``s`` with slope <= 1 /
    saturation (evaluated at the shifted ``s``, so the slope is accounted for exactly) and adds a
    few roundings of a value <= 1 (``4 eps``), except where it is exactly 1 (the saturated
    plateau, ``s >= max(sat, w)``) or exactly 0 (``s <= -w``) for every ``s`` in the interval.
    """
    eps = torch.finfo(center.dtype).eps
    w, sat = settings.edge_width, settings.saturation
    c = center.reshape(-1, 2).double()[pairs.conic]
    A = precision.reshape(-1, 2, 2).double()[pairs.conic]
    du, dv = pairs.u.double() - c[:, 0], pairs.v.double() - c[:, 1]
    a, b, cc = A[:, 0, 0], A[:, 0, 1], A[:, 1, 1]
    s = 1 - (du * (a * du + b * dv) + dv * (b * du + cc * dv))
    m = du.abs() * (a.abs() * du.abs() + b.abs() * dv.abs()) + dv.abs() * (b.abs() * du.abs() + cc.abs() * dv.abs())
    ts = 8 * eps * (1 + m)
    lo, hi = _profile64(s - ts, w, sat) - 4 * eps, _profile64(s + ts, w, sat) + 4 * eps
    one = (s - ts >= max(sat, w)) if sat < 1 else torch.zeros_like(s, dtype=torch.bool)
    zero = s + ts <= -w
    lo = torch.where(one, 1.0, torch.where(zero, 0.0, lo.clamp(min=0)))
    hi = torch.where(one, 1.0, torch.where(zero, 0.0, hi))
    return lo, hi


def _decided_winners(pairs, lo, hi, num_pixels):
    """Per pixel the winner every implementation within the bounds must find, and where that is decided.

    The rule of both paths: a pixel's winner is the first conic (lowest index) reaching its max,
    none (-1) where no conic has alpha > 0. Conic ``w`` surely wins when ``lo_w`` is the largest
    lower bound (lowest index among equal ones) and no other conic can take the pixel: every
    earlier conic has ``hi < lo_w``, every later one ``hi <= lo_w`` (and ``lo_w > 0``).
    Elsewhere (near-ties within rounding) the pixel is undecided.

    Returns:
        winner (num_pixels,) long, decided (num_pixels,) bool, and per pixel [max lo, max hi].
    """
    zeros = torch.zeros(num_pixels, dtype=torch.float64)
    lo_max = zeros.scatter_reduce(0, pairs.pixel, lo, "amax")
    hi_max = zeros.scatter_reduce(0, pairs.pixel, hi, "amax")
    none = torch.iinfo(torch.int64).max
    best = torch.where((lo == lo_max[pairs.pixel]) & (lo > 0), pairs.conic, none)
    winner = torch.full((num_pixels,), none).scatter_reduce(0, pairs.pixel, best, "amin")
    winner = torch.where(winner == none, -1, winner)
    w_pair, lo_w = winner[pairs.pixel], lo_max[pairs.pixel]
    beats = torch.where(pairs.conic < w_pair, hi >= lo_w, hi > lo_w) & (pairs.conic != w_pair)
    undecided = torch.zeros(num_pixels, dtype=torch.bool).index_put((pairs.pixel,), beats, accumulate=True)
    return winner, ~undecided, lo_max, hi_max


def _torch_render(center, precision, valid, settings, need_coeff=True):
    with backend.torch_only():
        pairs = pixel_pairs(center, precision, valid, (H, W), settings.edge_width)
        image, coeff, d = rasterize_pairs(center.reshape(-1, 2), precision.reshape(-1, 2, 2), pairs,
                                          valid.numel() // valid.shape[-1] * H * W, settings, need_coeff=need_coeff)
    return pairs, image, coeff, d


def _tol(dtype):
    return 1e-5 if dtype == torch.float32 else 1e-11


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("edge,sat", [(0.0, 1.0), (0.3, 1.0), (0.0, 0.5), (0.2, 0.6)])
def test_raster_and_moments_agree_with_the_torch_path(hand, dtype, edge, sat):
    cams, x, target = _scene(hand, dtype)
    conics = _conics(hand, cams, x)
    settings = RenderSettings(edge_width=edge, saturation=sat)
    image, sums, cost = cpu_kernel.hard_moments(conics.center, conics.precision, conics.valid, (H, W), settings,
                                                target)
    _, c_winner, _, _ = cpu_kernel._moments(conics.center, conics.precision, conics.valid, (H, W), settings, target,
                                            None)
    assert torch.equal(image, cpu_kernel.hard_raster(conics.center, conics.precision, conics.valid, (H, W),
                                                     settings))  # one kernel: the same image either way
    pairs, ref, coeff, d = _torch_render(conics.center, conics.precision, conics.valid, settings)

    # Images: both within the rounding band of every pixel's max, so within its width of each other.
    lo, hi = _pair_bounds(conics.center, conics.precision, pairs, settings)
    winner, decided, lo_max, hi_max = _decided_winners(pairs, lo, hi, image.numel())
    band = hi_max - lo_max
    assert band.max() < 1e3 * torch.finfo(dtype).eps  # the bounds are tight: the check is not vacuous
    for got in (image.reshape(-1).double(), ref.double()):
        assert ((got >= lo_max) & (got <= hi_max)).all()
    assert ((image.reshape(-1).double() - ref.double()).abs() <= band).all()

    # Winners: equal on every pixel away from near-ties; near-ties are rare.
    covered = torch.zeros(image.numel(), dtype=torch.bool)
    covered[pairs.pixel] = True
    assert (~decided).sum() <= 0.005 * covered.sum()  # near-ties: under 0.5% of the covered pixels
    assert torch.equal(c_winner.long()[decided], winner[decided])
    won = coeff != 0  # the torch path's winning pairs (those whose slope is not 0)
    assert torch.equal(pairs.conic[won & decided[pairs.pixel]], winner[pairs.pixel[won & decided[pairs.pixel]]])

    # Moments and cost: the same sums as the torch path's, to rounding.
    lin = _jac.Linearization(image, pairs, coeff, _jac.pixel_features(d), torch.zeros(sums.shape[0], 1, 5), 1)
    r = (target - image).reshape(-1)
    moments, g = _jac._winner_moments(lin, r[pairs.pixel], sums.shape[0])
    got_m, got_g = _jac.moments_from_sums(sums.to(dtype))
    assert ((got_m - moments).abs().max() / moments.abs().max()) < _tol(dtype)
    assert ((got_g - g).abs().max() / g.abs().max()) < _tol(dtype)
    assert torch.allclose(cost.to(dtype), (r * r).view(2, -1).sum(-1), rtol=_tol(dtype))


def test_sum_layout_is_the_one_moments_from_sums_reads():
    layout = cpu_kernel.sum_layout()
    gen = torch.Generator().manual_seed(3)
    d, c, r = torch.randn(7, 2, generator=gen, dtype=torch.float64), torch.rand(7, dtype=torch.float64), \
        torch.randn(7, dtype=torch.float64)
    weight = torch.stack([c * c, c * r])[layout[:, 0]]  # (S, 7)
    sums = (layout[:, 3:4] * weight * d[:, 0] ** layout[:, 1:2] * d[:, 1] ** layout[:, 2:3]).sum(1)
    moments, g = _jac.moments_from_sums(sums[None])
    psi = _jac.pixel_features(d)  # (7, 5)
    assert torch.allclose(moments[0], (c[:, None, None] ** 2 * psi[:, :, None] * psi[:, None, :]).sum(0))
    assert torch.allclose(g[0, :, 0], ((c * r)[:, None] * psi).sum(0))


def test_invalid_and_invisible_conics(hand):
    cams = tc.Cameras.look_at(torch.tensor([[0.0, 0.0, 500.0], [0.0, 0.0, -500.0]]), torch.zeros(3), up=(0, 1, 0),
                              image_size=(H, W)).to(dtype=torch.float64)
    x = hand.rest_state(1, dtype=torch.float64)
    x[0, :3] = torch.tensor([0.0, 0.0, 480.0])  # in front of camera 1, around camera 0
    conics = _conics(hand, cams, x)
    assert not conics.valid.all()
    settings = RenderSettings()
    image, sums, cost = cpu_kernel.hard_moments(conics.center, conics.precision, conics.valid, (H, W), settings,
                                                torch.zeros(1, 2, H, W, dtype=torch.float64))
    pairs, ref, _, _ = _torch_render(conics.center, conics.precision, conics.valid, settings, need_coeff=False)
    lo, hi = _pair_bounds(conics.center, conics.precision, pairs, settings)
    _, _, lo_max, hi_max = _decided_winners(pairs, lo, hi, image.numel())
    assert ((image.reshape(-1) >= lo_max) & (image.reshape(-1) <= hi_max)).all()
    assert (image.reshape(-1) - ref).abs().max() <= (hi_max - lo_max).max()
    assert torch.isfinite(sums).all() and torch.isfinite(cost).all()
    away = tc.Cameras.look_at(torch.tensor([[0.0, 0.0, 500.0]]), torch.tensor([0.0, 0.0, 1000.0]), up=(0, 1, 0),
                              image_size=(H, W)).to(dtype=torch.float64)
    conics = _conics(hand, away, hand.rest_state(1, dtype=torch.float64))
    image, sums, cost = cpu_kernel.hard_moments(conics.center, conics.precision, conics.valid, (H, W), settings,
                                                torch.ones(1, 1, H, W, dtype=torch.float64))
    assert (image == 0).all() and (sums == 0).all() and cost.item() == H * W


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_geometry_agrees_with_the_torch_path(hand, dtype):
    cams, x, _ = _scene(hand, dtype, batch=3, seed=4)
    x[0, 3:] = hand.rest_state(1, dtype=dtype)[0, 3:]  # rest rotations: the series branch
    with backend.torch_only():
        centers, shapes, twists = hand.ellipsoid_twists(x)
    got = cpu_kernel.hand_twists(hand, x)
    assert isinstance(got, cpu_kernel.HandTwists)
    tol = _tol(dtype)
    assert (got.centers - centers).abs().max() / centers.abs().max() < tol
    assert (got.shapes - shapes).abs().max() / shapes.abs().max() < tol
    assert (got.twists - twists).abs().max() / twists.abs().max() < 10 * tol
    tangents = project_ellipsoid_twists(centers, shapes, *_cameras_like(cams, x))
    conics = tangents.conics
    w = _jac.field_tangents(conics.precision, tangents.d_center, tangents.d_precision)
    center, precision, valid, w2 = projected = cpu_kernel.project_twists(centers, shapes, *_cameras_like(cams, x))
    assert isinstance(projected, cpu_kernel.ProjectedTwists) and projected.tangents is w2
    assert torch.equal(valid, conics.valid)
    assert (center - conics.center).abs().max() < 1e3 * tol
    assert (precision - conics.precision).abs().max() / conics.precision.abs().max() < tol
    assert (w2 - w).abs().max() / w.abs().max() < tol


@pytest.mark.parametrize("edge,sat", [(0.0, 1.0), (0.25, 0.5)])
def test_renderer_uses_the_kernel_and_agrees_with_the_torch_path(hand, monkeypatch, edge, sat):
    cams, x, target = _scene(hand, torch.float64, seed=2)
    renderer = tc.SilhouetteRenderer(hand, cams, edge_width=edge, saturation=sat)
    calls = []
    for name in ("field_raster", "hand_equations"):
        real = getattr(cpu_kernel, name)
        monkeypatch.setattr(cpu_kernel, name, lambda *a, _real=real, _name=name, **k: calls.append(_name)
                            or _real(*a, **k))
    fast_image = renderer(x)
    fast = renderer.normal_equations(x, target)
    assert calls == ["field_raster", "hand_equations"]
    with backend.torch_only():
        assert (renderer(x) - fast_image).abs().max() < 1e-12
        for got, want in zip(fast, renderer.normal_equations(x, target)):
            assert torch.allclose(got, want, rtol=1e-9, atol=1e-9 * want.abs().max().item())
    assert len(calls) == 2


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("edge,sat", [(0.0, 1.0), (0.25, 0.5)])
def test_the_one_call_equals_its_four_calls_to_the_bit(hand, dtype, edge, sat):
    # The same C functions on the same arguments in the same order (hard_raster's tiles on scratch
    # rows instead of an image): equal bits, not a tolerance.
    cams, x, target = _scene(hand, dtype, batch=3, seed=4)
    settings = RenderSettings(edge_width=edge, saturation=sat)
    K, R, t = cams.K.to(dtype), cams.R.to(dtype), cams.t.to(dtype)
    banded = target.clone()
    banded[..., ::4] *= 0.5  # undecided pixels (the forearm cut's band)
    for threads in (1, 2):
        one = cpu_kernel.hand_equations(hand, x, K, R, t, (H, W), settings, target, threads)
        parts = cpu_kernel.hand_equations_in_parts(hand, x, K, R, t, (H, W), settings, target, threads)
        assert [v.shape for v in one] == [(3, 26, 26), (3, 26), (3,)] and all(v.dtype == torch.float64 for v in one)
        assert all(torch.equal(a, b) for a, b in zip(one, parts))
        assert one[2].min() > 0 and one[1].abs().max() > 0
        # undecided: the same bits both ways, and where no pixel has that value, those of before
        one = cpu_kernel.hand_equations(hand, x, K, R, t, (H, W), settings, banded, threads, undecided=0.5)
        parts = cpu_kernel.hand_equations_in_parts(hand, x, K, R, t, (H, W), settings, banded, threads, undecided=0.5)
        assert all(torch.equal(a, b) for a, b in zip(one, parts))
        counted = cpu_kernel.hand_equations(hand, x, K, R, t, (H, W), settings, banded, threads)
        assert (one[2] < counted[2]).all()
        assert all(torch.equal(a, b) for a, b in zip(
            cpu_kernel.hand_equations(hand, x, K, R, t, (H, W), settings, target, threads, undecided=0.5),
            cpu_kernel.hand_equations(hand, x, K, R, t, (H, W), settings, target, threads)))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_render_calls_are_the_twist_calls_without_their_tangents(hand, dtype):
    # A render needs the ellipsoids and conics only: the same C code with the tangents skipped,
    # so the same bits as the calls that also write them.
    cams, x, _ = _scene(hand, dtype, batch=3, seed=6)
    K, R, t = cams.K.to(dtype), cams.R.to(dtype), cams.t.to(dtype)
    twisted = cpu_kernel.hand_twists(hand, x)
    plain = cpu_kernel.hand_ellipsoids(hand, x)
    assert len(plain) == 2 and all(torch.equal(a, b) for a, b in zip(plain, twisted[:2]))
    projected = cpu_kernel.project_twists(*twisted[:2], K, R, t)
    conics = cpu_kernel.project_conics(*plain, K, R, t)
    assert len(conics) == 3 and all(torch.equal(a, b) for a, b in zip(conics, projected[:3]))
    assert bool(conics[2].any())


def test_the_one_call_reads_a_hand_tensor_made_a_parameter():
    # Shape fitting may make a hand's tensor a Parameter (no longer a buffer); under no_grad the
    # kernel still applies and must find it.
    hand = tc.HandModel.default()
    cams, x, target = _scene(hand, torch.float64, batch=1)
    renderer = tc.SilhouetteRenderer(hand, cams)
    with torch.no_grad():
        want = renderer.normal_equations(x, target)
        hand.lengths = torch.nn.Parameter(hand.lengths.clone())
        assert "lengths" not in hand._buffers
        got = renderer.normal_equations(x, target)
    assert all(torch.equal(a, b) for a, b in zip(got, want))


def test_the_one_call_checks_its_tensors(hand):
    cams, x, target = _scene(hand, torch.float64, batch=1)
    K, R, t = cams.K, cams.R, cams.t
    with pytest.raises(ShapeError, match="target"):
        cpu_kernel.hand_equations(hand, x, K, R, t, (H, W), RenderSettings(), target[:, :2])
    with pytest.raises(ShapeError, match="state"):
        cpu_kernel.hand_equations(hand, x[:, :20], K, R, t, (H, W), RenderSettings(), target)
    with pytest.raises(TorchconicError, match="dtype"):
        cpu_kernel.hand_equations(hand, x, K.float(), R, t, (H, W), RenderSettings(), target)
    with pytest.raises(TorchconicError, match="tau"):
        cpu_kernel.hand_equations(hand, x, K, R, t, (H, W), RenderSettings(tau=0.1), target)


def test_autograd_derivatives_reach_the_hand_tensors(hand):
    cams, x, _ = _scene(hand, torch.float64, batch=1)
    renderer = tc.SilhouetteRenderer(hand, cams, derivative="autograd")
    radii = hand.ellipsoid_local_shape.clone().requires_grad_()
    other = tc.HandModel.default()
    other.ellipsoid_local_shape = radii  # a buffer that wants gradients
    image = tc.SilhouetteRenderer(other, cams, derivative="autograd")(x)
    image.sum().backward()
    assert radii.grad is not None and radii.grad.abs().sum() > 0
    xg = x.clone().requires_grad_()
    renderer(xg).sum().backward()
    assert xg.grad.abs().sum() > 0


def test_fit_with_the_kernel_matches_the_torch_path(hand):
    cams, x, target = _scene(hand, torch.float64, batch=1, seed=5)
    renderer = tc.SilhouetteRenderer(hand, cams)
    fast = tc.fit(renderer, target, x, max_iters=8, linearize_trials=True)
    with backend.torch_only():
        ref = tc.fit(renderer, target, x, max_iters=8, linearize_trials=True)
    assert torch.allclose(fast.state, ref.state, atol=1e-8) and torch.allclose(fast.cost, ref.cost)
    assert fast.iterations.item() == ref.iterations.item() and fast.cost < 0.7 * fast.history[0]


def test_another_hand_file_agrees_with_the_torch_path():
    import json
    from importlib import resources

    spec = json.loads(resources.files("torchconic").joinpath("data/default_hand.json").read_text())
    spec.pop("dof", None)
    spec["bones"][2]["mobility"] = [1, 1, 1]  # more and fewer mobile entries than the default
    spec["bones"][7]["mobility"] = [0, 0, 0]
    spec["bones"][7].pop("limits", None)
    spec["bones"][2].pop("limits", None)
    spec["bones"][5]["rest_rotation"] = [0.1, -0.2, 0.05]
    spec["ellipsoids"][3]["rotation"] = [0.2, 0.1, -0.3]
    other = tc.HandModel(spec)
    assert other.num_dof != 26
    cams = demo_cameras(2, (H, W), distance=420.0).to(dtype=torch.float64)
    gen = torch.Generator().manual_seed(8)
    x = other.rest_state(2, dtype=torch.float64)
    x[:, 3:] += 0.3 * torch.randn(2, other.num_dof - 3, generator=gen, dtype=torch.float64)
    renderer = tc.SilhouetteRenderer(other, cams)
    target = (renderer(x + 0.02) > 0).to(torch.float64)
    fast = renderer.normal_equations(x, target)
    with backend.torch_only():
        for got, want in zip(fast, renderer.normal_equations(x, target)):
            assert torch.allclose(got, want, rtol=1e-9, atol=1e-9 * want.abs().max().item())


# ------------------------------------------------------------------------- the learning path

# (tau, edge_width, saturation): hard, hard with soft edges, soft, soft with both, and a small
# tau whose soft-min margin (cpu_kernel.soft_margin) is below 1 in float32, so that weights are culled.
LEARN_MODES = [(0.0, 0.0, 1.0), (0.0, 0.3, 0.6), (0.05, 0.0, 1.0), (0.05, 0.3, 0.6), (0.02, 0.0, 1.0)]
LEARN_IDS = ["hard", "hard-edge-sat", "soft", "soft-edge-sat", "soft-culled"]


def _learning_conics(hand, dtype, batch=2, seed=0):
    """Hand conics in ``dtype``, and the same values in float64 (the reference's exact inputs)."""
    cams, x, _ = _scene(hand, torch.float64, batch=batch, seed=seed)
    conics = _conics(hand, cams, x)
    low = (conics.center.to(dtype), conics.precision.to(dtype), conics.valid)
    return low, (low[0].double(), low[1].double(), low[2])


def _saturation_s(w, sat):
    """The ``s`` at which the profile reaches ``sat`` (its slope jumps to 0 there)."""
    if sat >= 1:
        return None
    return sat if w == 0 or sat >= w else 2 * (w * sat) ** 0.5 - w


def _pair_alpha(center, precision, pairs, settings):
    """Per pair the profile's alpha, in float64."""
    c = center.reshape(-1, 2).double()[pairs.conic]
    A = precision.reshape(-1, 2, 2).double()[pairs.conic]
    du, dv = pairs.u.double() - c[:, 0], pairs.v.double() - c[:, 1]
    s = 1 - (du * (A[:, 0, 0] * du + A[:, 0, 1] * dv) + dv * (A[:, 0, 1] * du + A[:, 1, 1] * dv))
    return _profile64(s, settings.edge_width, settings.saturation)


def _reference_vjp(center, precision, valid, settings, grad, dtype):
    """The torch path's per-conic VJP sums in float64, and per conic a bound on any float implementation's error.

    The sums are ``v_k = sum g coeff psi(d)`` over conic k's pairs (what cpu_kernel.field_vjp returns).
    Pixels where the derivative is discontinuous within rounding are masked out of ``grad``
    (an implementation may take either side there): a winner not decided within the
    :func:`_pair_bounds` of ``dtype``, or a pair whose ``s`` interval holds a jump of the
    profile's slope (the contour without edge softness, the saturation level). Elsewhere each
    term's error follows from the error ``ts = 8 eps (1 + m)`` of ``s`` (see _pair_bounds): the
    alpha moves by ``ts / sat``, the slope by ``ts / (2 w sat)`` (edge softness), the soft
    coefficient by ``(1 / tau)^2`` times that (two derivatives of ``exp(a / tau)``), and the
    feature and product roundings add ``4 eps``: with a factor 8 of headroom the bound is
    ``64 eps (1 + m) (1 + 1 / w + 1 / tau^2) / sat^2 * |g| |psi|`` summed over the conic's pairs
    (it also covers the culled soft weights, ``u (3 + 1 / tau)`` each).

    Returns:
        the masked grad (in float64), v (K, 5) and bound (K, 5).
    """
    eps = torch.finfo(dtype).eps
    w, sat, tau = settings.edge_width, settings.saturation, settings.tau
    pairs, image, coeff, d = _torch_render(center, precision, valid, settings)
    P = image.numel()
    A = precision.reshape(-1, 2, 2)[pairs.conic]
    du, dv = d.unbind(-1)
    s = 1 - (du * (A[:, 0, 0] * du + A[:, 0, 1] * dv) + dv * (A[:, 0, 1] * du + A[:, 1, 1] * dv))
    m = du.abs() * (A[:, 0, 0].abs() * du.abs() + A[:, 0, 1].abs() * dv.abs()) + \
        dv.abs() * (A[:, 0, 1].abs() * du.abs() + A[:, 1, 1].abs() * dv.abs())
    ts = 8 * eps * (1 + m)
    kinks = [k for k in ([0.0] if w == 0 else []) + [_saturation_s(w, sat)] if k is not None]
    jump = torch.zeros_like(s, dtype=torch.bool)
    for k in kinks:
        jump |= (s - ts <= k) & (k <= s + ts)
    masked = torch.zeros(P, dtype=torch.bool).index_put((pairs.pixel,), jump, accumulate=True)
    if settings.hard:
        lo, hi = _pair_bounds(center.to(dtype), precision.to(dtype), pairs, settings)
        masked |= ~_decided_winners(pairs, lo, hi, P)[1]
    assert masked.float().mean() < 0.05  # the comparison covers almost every pixel
    g = torch.where(masked, 0.0, grad.reshape(-1).double())
    psi = _jac.pixel_features(d)
    K = center.shape[:3].numel()
    v = torch.zeros(K, 5, dtype=torch.float64).index_add(0, pairs.conic, (g[pairs.pixel] * coeff)[:, None] * psi)
    scale = 64 * eps * (1 + (1 / w if w else 0) + (1 / tau ** 2 if tau else 0)) / sat ** 2
    term = (scale * (1 + m) * g[pairs.pixel].abs())[:, None] * psi.abs()
    bound = torch.zeros(K, 5, dtype=torch.float64).index_add(0, pairs.conic, term)
    return g.view_as(grad), v, bound


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("tau,edge,sat", LEARN_MODES, ids=LEARN_IDS)
def test_field_vjp_agrees_with_the_torch_path(hand, dtype, tau, edge, sat):
    settings = RenderSettings(tau, edge, sat)
    low, exact = _learning_conics(hand, dtype, seed=3)
    grad = torch.randn(2, 3, H, W, generator=torch.Generator().manual_seed(4)).to(dtype)
    g, v_ref, bound = _reference_vjp(*exact, settings, grad, dtype)
    raster = cpu_kernel.field_raster(*low, (H, W), settings)
    v = cpu_kernel.field_vjp(*low, (H, W), settings, raster, g.to(dtype))
    assert v.dtype == dtype and v.shape == (2, 3, hand.num_ellipsoids, 5)
    err = (v.reshape(-1, 5).double() - v_ref).abs()
    assert (err <= bound + 1e-300).all(), float((err / bound.clamp_min(1e-300)).max())
    assert v_ref.abs().max() > 0 and (v_ref.abs() > bound).float().mean() > 0.5  # a test that can fail


@pytest.mark.parametrize("tau,edge,sat", LEARN_MODES, ids=LEARN_IDS)
def test_soft_and_hard_images_agree_with_the_torch_path(hand, tau, edge, sat):
    """float32 kernel vs the float64 torch path on the same conics; soft: within the culling bound.

    The kernel's soft blend leaves out weights below u = 2^-24 of the pixel's top one
    (cpu_kernel.soft_margin): each changes alpha by less than u. The rest is rounding: s is off by
    ``ts`` (_pair_bounds: ``hi - lo`` per pair), and the blend amplifies that by at most ``3 + 1 / tau``
    (the sum over conics of ``|d alpha / d a_e| <= (w_e / den) (1 + |a_e - alpha| (2 / a_e + 1 / tau))``;
    the max of hard mode by 1); the exp and the sums add a few eps.
    """
    settings = RenderSettings(tau, edge, sat)
    low, exact = _learning_conics(hand, torch.float32, seed=5)
    eps = torch.finfo(torch.float32).eps
    pairs, ref, _, d = _torch_render(*exact, settings)
    lo, hi = _pair_bounds(*low[:2], pairs, settings)
    image = cpu_kernel.field_raster(*low, (H, W), settings).image
    assert image.dtype == torch.float32 and cpu_kernel.render_threads(6) >= 1
    # |lo - hi| / 2 bounds alpha's rounding per pair; the worst at each pixel, amplified by the blend
    spread = torch.zeros(ref.numel(), dtype=torch.float64).scatter_reduce(0, pairs.pixel, (hi - lo), "amax")
    covering = torch.bincount(pairs.pixel, minlength=ref.numel()).double()
    bound = spread * (1 if settings.hard else 3 + 1 / tau) + 8 * eps + covering * eps / 2
    err = (image.reshape(-1).double() - ref).abs()
    assert (err <= bound).all(), float((err / bound).max())
    if tau == 0.02:  # the culling happened: some covered pairs lie below their pixel's top by the margin
        a = _pair_alpha(*exact[:2], pairs, settings)
        top = torch.zeros(ref.numel(), dtype=torch.float64).scatter_reduce(0, pairs.pixel, a, "amax")
        assert ((a > 0) & (a < top[pairs.pixel] - cpu_kernel.soft_margin(tau, torch.float32))).sum() > 0


def test_an_exact_tie_gives_the_gradient_to_the_first_conic():
    """Two identical conics: every pixel's winner is the first (the torch path's rule), found again by the VJP."""
    center = torch.tensor([[[[12.3, 10.4], [12.3, 10.4], [20.0, 12.0]]]], dtype=torch.float64)
    precision = torch.tensor([[1 / 30, 0.004], [0.004, 1 / 20]], dtype=torch.float64).expand(1, 1, 3, 2, 2)
    valid = torch.ones(1, 1, 3, dtype=torch.bool)
    grad = torch.randn(1, 1, H, W, generator=torch.Generator().manual_seed(12), dtype=torch.float64)
    settings = RenderSettings()
    v = cpu_kernel.field_vjp(center, precision, valid, (H, W), settings,
                             cpu_kernel.field_raster(center, precision, valid, (H, W), settings), grad)
    pairs, image, coeff, d = _torch_render(center, precision, valid, settings)
    v_ref = torch.zeros(3, 5, dtype=torch.float64).index_add(
        0, pairs.conic, (grad.reshape(-1)[pairs.pixel] * coeff)[:, None] * _jac.pixel_features(d))
    assert v_ref[0].abs().max() > 0 and v_ref[1].abs().max() == 0  # the second twin wins nothing
    assert torch.allclose(v.reshape(3, 5), v_ref, rtol=1e-12, atol=1e-12 * v_ref.abs().max().item())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("edge,sat", [(0.0, 1.0), (0.3, 0.5)])
def test_silhouette_overlap_counts_the_renders_positive_pixels(hand, dtype, edge, sat):
    """The counts are those of field_raster's own image (alpha > 0), exactly: the kernel evaluates each
    pixel by the render's operations. Binary data with an undecided band, and field data (no band)."""
    settings = RenderSettings(edge_width=edge, saturation=sat)
    cams, x, target = _scene(hand, dtype, batch=2, seed=8)
    conics = _conics(hand, cams, x)
    args = (conics.center, conics.precision, conics.valid)
    model = cpu_kernel.field_raster(*args, (H, W), settings).image > 0
    gen = torch.Generator().manual_seed(9)
    band = torch.rand(target.shape, generator=gen) < 0.05  # some pixels at 1/2 (a cut's band)
    data = torch.where(band, torch.full_like(target, 0.5), target)
    for above, width in ((0.5, 0.25), (0.0, None), (0.5, None)):
        counts = cpu_kernel.silhouette_overlap(*args, (H, W), settings, data, above, width)
        inside = data > above
        decided = (data - 0.5).abs() > width if width is not None else torch.ones_like(inside)
        assert counts.shape == (2, 3, 2) and counts.dtype == torch.int64
        assert torch.equal(counts[..., 0], (model & inside).flatten(2).sum(-1))
        assert torch.equal(counts[..., 1], ((model | inside) & decided).flatten(2).sum(-1))
        assert (counts[..., 0] > 0).all() and (counts[..., 0] < counts[..., 1]).all()  # not vacuous
    for threads in (1, 4):
        assert torch.equal(cpu_kernel.silhouette_overlap(*args, (H, W), settings, data, 0.5, 0.25, threads=threads),
                           cpu_kernel.silhouette_overlap(*args, (H, W), settings, data, 0.5, 0.25, threads=2))
    with pytest.raises(TorchconicError, match="hard min"):
        cpu_kernel.silhouette_overlap(*args, (H, W), RenderSettings(tau=0.05), data, 0.5, 0.25)


def test_renderer_overlap_counts_each_paths_render(hand):
    """SilhouetteRenderer.overlap counts the positive pixels of the render of the path it runs on; the two
    paths' renders differ in positivity only where alpha is within rounding of 0 (the silhouette's rim)."""
    cams, x, target = _scene(hand, torch.float64, batch=2, seed=10)
    renderer = tc.SilhouetteRenderer(hand, cams)
    images, counts = [], []
    for torch_path in (False, True):
        with backend.torch_only() if torch_path else contextlib.nullcontext():
            images.append(renderer(x))
            counts.append(renderer.overlap(x, target, 0.5, 0.25))
        model, data = images[-1] > 0, target > 0.5
        decided = (target - 0.5).abs() > 0.25
        assert torch.equal(counts[-1], torch.stack([(model & data).flatten(2).sum(-1),
                                                    ((model | data) & decided).flatten(2).sum(-1)], -1))
    differ = (images[0] > 0) != (images[1] > 0)
    assert (torch.maximum(*images)[differ] < 1e-9).all()  # alpha = s here: rounding of s ~ 1e-14
    assert (counts[0][..., 0] > 0).all()


def test_threads_give_the_same_results(hand):
    """Each image is one thread's, in the same order: any thread count gives the same bits."""
    low, _ = _learning_conics(hand, torch.float32, batch=3, seed=6)
    grad = torch.randn(3, 3, H, W, generator=torch.Generator().manual_seed(7))
    for settings in (RenderSettings(), RenderSettings(tau=0.05, edge_width=0.2)):
        one = cpu_kernel.field_raster(*low, (H, W), settings, threads=1)
        for threads in (2, 4, 9):  # 9 images: also more threads than images per thread
            many = cpu_kernel.field_raster(*low, (H, W), settings, threads=threads)
            for a, b in zip(one, many):
                assert (a is None and b is None) or torch.equal(a, b)
            assert torch.equal(cpu_kernel.field_vjp(*low, (H, W), settings, one, grad, threads=1),
                               cpu_kernel.field_vjp(*low, (H, W), settings, many, grad, threads=threads))


def test_moment_threads_give_the_same_results(hand):
    """hard_moments splits its images into tiles of rows and adds each conic's tile sums in row order:
    any thread count gives the same bits, and so does any batch around an image (a state's result is
    its own, as the tracker's search relies on)."""
    low, _ = _learning_conics(hand, torch.float64, batch=3, seed=6)
    target = (torch.rand(3, 3, H, W, generator=torch.Generator().manual_seed(8)) > 0.5).double()
    settings = RenderSettings(saturation=0.5, edge_width=0.2)
    one = cpu_kernel.hard_moments(*low, (H, W), settings, target, threads=1)
    assert H > 32  # several tiles per image: the split is exercised
    for threads in (2, 3, 7):
        many = cpu_kernel.hard_moments(*low, (H, W), settings, target, threads=threads)
        for a, b in zip(one, many):
            assert torch.equal(a, b)
    alone = cpu_kernel.hard_moments(*(t[1:2] for t in low), (H, W), settings, target[1:2], threads=2)
    E = low[0].shape[2]
    assert torch.equal(alone.image, one.image[1:2]) and torch.equal(alone.cost, one.cost[1:2])
    assert torch.equal(alone.sums, one.sums.view(3, -1, one.sums.shape[-1])[1].view_as(alone.sums))
    assert E * 3 == alone.sums.shape[0]


def test_kernel_threads_are_set_and_checked(monkeypatch):
    monkeypatch.setattr(torch, "get_num_threads", lambda: 3)
    try:
        assert cpu_kernel.get_threads() == 3 and cpu_kernel.moment_threads(3) == 3
        assert cpu_kernel.threads_setting() is None
        cpu_kernel.set_threads(2)
        assert cpu_kernel.threads_setting() == 2
        assert cpu_kernel.get_threads() == 2 and cpu_kernel.moment_threads(1) == 2
        assert cpu_kernel.render_threads(48) == 2
        with cpu_kernel.one_thread():  # this thread's share of a batch others work on: one thread
            assert cpu_kernel.moment_threads(3) == 1 and cpu_kernel.render_threads(48) == 1
            with cpu_kernel.one_thread():
                pass
            assert cpu_kernel.moment_threads(3) == 1  # nested: restored to the outer's
        assert cpu_kernel.moment_threads(3) == 2
        for bad in (0, -1, 1.5, True, "2"):
            with pytest.raises(TorchconicError, match="threads"):
                cpu_kernel.set_threads(bad)
        assert cpu_kernel.get_threads() == 2
    finally:
        cpu_kernel.set_threads(None)
    assert cpu_kernel.get_threads() == 3


def test_render_threads_follow_torch_and_stay_single_off_the_main_thread(monkeypatch):
    import threading

    monkeypatch.setattr(torch, "get_num_threads", lambda: 2)
    assert cpu_kernel.render_threads(48) == 2  # a batch of 16 x 3 cameras: both cores
    assert cpu_kernel.render_threads(3) == 1  # a single small render (1 x 3 cameras) stays on one
    monkeypatch.setattr(torch, "get_num_threads", lambda: 1)
    assert cpu_kernel.render_threads(48) == 1
    monkeypatch.setattr(torch, "get_num_threads", lambda: 8)
    seen = []
    worker = threading.Thread(target=lambda: seen.append(cpu_kernel.render_threads(48)))
    worker.start()
    worker.join()
    assert seen == [1]  # a caller's worker thread (tc.fit_multistart) has spent the budget


def _spy(monkeypatch, *names):
    """Count calls of the named functions of cpu_kernel and of the torch path's VJP."""
    calls = []
    for module, name in [(cpu_kernel, n) for n in names] + [(_jac, "vjp")]:
        real = getattr(module, name)
        monkeypatch.setattr(module, name, lambda *a, _real=real, _name=name, **k: calls.append(_name)
                            or _real(*a, **k))
    return calls


@pytest.mark.parametrize("tau,edge", [(0.0, 0.0), (0.05, 0.3)], ids=["hard", "soft-edge"])
def test_loss_backward_runs_in_the_kernel_and_agrees_with_the_torch_path(hand, monkeypatch, tau, edge):
    cams, x, target = _scene(hand, torch.float64, seed=8)
    renderer = tc.SilhouetteRenderer(hand, cams, tau=tau, edge_width=edge)
    grads = {}
    for path in ("kernel", "torch"):
        xg = x.clone().requires_grad_()
        calls = _spy(monkeypatch, "field_raster", "field_vjp")
        if path == "torch":
            with backend.torch_only():
                ((renderer(xg) - target) ** 2).sum().backward()
            assert calls == ["vjp"]
        else:
            ((renderer(xg) - target) ** 2).sum().backward()
            assert calls == ["field_raster", "field_vjp"]  # and no torch VJP
        monkeypatch.undo()
        grads[path] = xg.grad
    assert torch.allclose(grads["kernel"], grads["torch"], rtol=1e-9, atol=1e-9 * grads["torch"].abs().max().item())


def test_float32_gradients_are_as_close_to_float64_as_the_torch_paths(hand):
    """float32: the kernel's state gradient is no farther from the float64 one than the torch path's
    own float32 gradient, up to a factor 4 (both round the geometry and the pixel sums differently),
    plus 100 eps of the gradient's size (the float32 conditioning of the chain)."""
    cams, x, target = _scene(hand, torch.float64, seed=9)
    renderer = tc.SilhouetteRenderer(hand, cams, tau=0.05)
    reference = tc.SilhouetteRenderer(hand, cams.to(dtype=torch.float32), tau=0.05)

    def grad(r, x, torch_path):
        xg = x.clone().requires_grad_()
        with backend.torch_only() if torch_path else _nothing():
            ((r(xg) - target.to(x.dtype)) ** 2).sum().backward()
        return xg.grad.double()

    exact = grad(renderer, x, True)
    kernel32, torch32 = grad(reference, x.float(), False), grad(reference, x.float(), True)
    scale = exact.abs().max()
    assert (kernel32 - exact).abs().max() <= 4 * (torch32 - exact).abs().max() + 100 * 1.2e-7 * scale


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *_):
        return False


def test_dual_quadric_gradients_run_in_the_kernel(monkeypatch):
    cams = tc.Cameras.look_at(torch.tensor([[0.0, 0.0, 300.0], [200.0, 0.0, 220.0]], dtype=torch.float64),
                              torch.zeros(3, dtype=torch.float64), up=(0.0, 1.0, 0.0), image_size=(24, 32),
                              fov_deg=30.0)
    rot = tc.rotvec_to_rotmat(torch.tensor([[0.3, -0.2, 0.5], [-0.4, 0.1, 0.2]], dtype=torch.float64))
    Q = tc.ellipsoid_dual_quadric(torch.tensor([[5.0, 3.0, 0.0], [-20.0, -8.0, 10.0]], dtype=torch.float64),
                                  torch.tensor([[40.0, 25.0, 30.0], [30.0, 20.0, 15.0]], dtype=torch.float64),
                                  rot)[None]
    g = torch.randn(1, 2, 24, 32, generator=torch.Generator().manual_seed(10), dtype=torch.float64)
    for tau in (0.0, 0.05):
        grads = []
        for torch_path in (False, True):
            q = Q.clone().requires_grad_()
            calls = _spy(monkeypatch, "field_vjp")
            with backend.torch_only() if torch_path else _nothing():
                (tc.render_dual_quadrics(q, cams, tau=tau, edge_width=0.2) * g).sum().backward()
            assert calls == (["vjp"] if torch_path else ["field_vjp"])
            monkeypatch.undo()
            grads.append(q.grad)
        assert grads[1].abs().max() > 0
        assert torch.allclose(grads[0], grads[1], rtol=1e-9, atol=1e-9 * grads[1].abs().max().item())


@pytest.mark.parametrize("tau,edge", [(0.0, 0.3), (0.1, 0.0)], ids=["hard-edge", "soft"])
def test_gradcheck_of_the_kernel_raster(monkeypatch, tau, edge):
    """float64 gradcheck of the conic render whose backward is the kernel's VJP (reverse mode only)."""
    from torchconic.raster import rasterize_culled

    gen = torch.Generator().manual_seed(11)
    center = torch.tensor([[[[10.3, 9.1], [15.2, 12.7], [22.6, 8.4]]]], dtype=torch.float64)
    axes = torch.tensor([[6.0, 4.0], [5.0, 7.0], [4.5, 3.5]], dtype=torch.float64)
    angle = torch.rand(3, generator=gen, dtype=torch.float64) * 3
    rot = torch.stack([angle.cos(), -angle.sin(), angle.sin(), angle.cos()], -1).view(3, 2, 2)
    precision = torch.linalg.inv(rot @ torch.diag_embed(axes ** 2) @ rot.transpose(-1, -2))[None, None]
    valid = torch.ones(1, 1, 3, dtype=torch.bool)
    settings = RenderSettings(tau=tau, edge_width=edge)

    def f(c, p):
        return rasterize_culled(c, 0.5 * (p + p.transpose(-1, -2)), valid, (20, 30), settings)

    calls = _spy(monkeypatch, "field_vjp")
    assert torch.autograd.gradcheck(f, (center.clone().requires_grad_(), precision.clone().requires_grad_()),
                                    eps=1e-6, atol=1e-6, rtol=1e-4)
    assert "field_vjp" in calls


def test_kernel_differentiates_reverse_mode_of_the_main_input_only():
    x = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    assert backend.kernel_differentiates(x) and not backend.kernel_applies(x)
    assert not backend.kernel_differentiates(x, torch.zeros(2, requires_grad=True))  # another wants a gradient
    assert not backend.kernel_differentiates(x.to("meta")) and not backend.kernel_differentiates(x.half())
    with backend.torch_only():
        assert not backend.kernel_differentiates(x)
    import torch.autograd.forward_ad as fwAD
    with fwAD.dual_level():
        assert not backend.kernel_differentiates(fwAD.make_dual(x.detach(), torch.ones_like(x)))
    seen = []
    torch.func.grad(lambda y: seen.append(backend.kernel_differentiates(y)) or y.sum())(x.detach())
    assert seen == [False]  # torch.func transforms: the torch path's rules


def test_field_vjp_refuses_a_raster_of_the_other_mode(hand):
    args = _problem(hand)["hard_raster"]
    soft = cpu_kernel.field_raster(*args.values(), (H, W), RenderSettings(tau=0.05))
    hard = cpu_kernel.field_raster(*args.values(), (H, W), RenderSettings())
    grad = torch.ones_like(hard.image)
    with pytest.raises(TorchconicError, match="raster: a soft render"):
        cpu_kernel.field_vjp(*args.values(), (H, W), RenderSettings(), soft, grad)
    with pytest.raises(TorchconicError, match="raster.top"):
        cpu_kernel.field_vjp(*args.values(), (H, W), RenderSettings(tau=0.05), hard, grad)
    with pytest.raises(ShapeError, match="grad_image"):
        cpu_kernel.field_vjp(*args.values(), (H, W), RenderSettings(), hard, grad[:, :1])


# --------------------------------------------------------------------------- checked boundary

def _problem(hand, dtype=torch.float64):
    """Valid arguments of every entry point for a (1, 3, H, W) problem, by entry point and name."""
    cams, x, target = _scene(hand, dtype, batch=1)
    centers, shapes, _ = cpu_kernel.hand_twists(hand, x)
    K, R, t = _cameras_like(cams, x)
    conics = cpu_kernel.project_twists(centers, shapes, K, R, t)
    raster = dict(center=conics.center, precision=conics.precision, valid=conics.valid)
    return {
        "hard_raster": raster,
        "field_raster": raster,
        "hard_moments": dict(raster, target=target),
        "silhouette_overlap": dict(raster, target=target),
        "project_twists": dict(centers=centers, shapes=shapes, K=K, R=R, t=t),
        "hand_twists": dict(x=x),
    }


def _call(hand, entry, args):
    fn = getattr(cpu_kernel, entry)
    if entry == "hand_twists":
        return fn(hand, **args)
    if entry == "field_raster":  # soft: image, top and den
        return tuple(t for t in fn(args["center"], args["precision"], args["valid"], (H, W),
                                   RenderSettings(tau=0.05)) if t is not None)
    if entry == "silhouette_overlap":
        return fn(args["center"], args["precision"], args["valid"], (H, W), RenderSettings(), args["target"], 0.5, 0.25)
    if entry.startswith("hard_"):
        return fn(args["center"], args["precision"], args["valid"], (H, W), RenderSettings(),
                  *([args["target"]] if "target" in args else []))
    return fn(**args)


_ARGUMENTS = [(entry, name) for entry, names in [
    ("hard_raster", ["center", "precision", "valid"]),
    ("field_raster", ["center", "precision", "valid"]),
    ("hard_moments", ["center", "precision", "valid", "target"]),
    ("silhouette_overlap", ["center", "precision", "valid", "target"]),
    ("project_twists", ["centers", "shapes", "K", "R", "t"]),
    ("hand_twists", ["x"])] for name in names]
_SHOWN = {"x": "state"}  # how an argument is called in the messages


@pytest.mark.parametrize("entry,name", _ARGUMENTS)
def test_a_wrongly_shaped_tensor_is_refused_naming_it(hand, entry, name):
    args = _problem(hand)[entry]
    bad = dict(args, **{name: args[name][..., :1]})  # the last dimension cut to 1
    with pytest.raises(ShapeError, match=_SHOWN.get(name, name)):
        _call(hand, entry, bad)
    bad = dict(args, **{name: args[name][None]})  # one dimension too many
    with pytest.raises(ShapeError, match=_SHOWN.get(name, name)):
        _call(hand, entry, bad)


def test_a_target_of_another_size_is_refused(hand):
    """The reported defect: a (1, 2, 5, 5) target for a (1, 3, 60, 80) problem was read out of bounds."""
    args = _problem(hand)["hard_moments"]
    with pytest.raises(ShapeError, match="target"):
        cpu_kernel.hard_moments(args["center"], args["precision"], args["valid"], (H, W), RenderSettings(),
                                torch.zeros(1, 2, 5, 5, dtype=torch.float64))
    with pytest.raises(ShapeError, match="target"):  # sizes agree across arguments: B from center
        cpu_kernel.hard_moments(args["center"], args["precision"], args["valid"], (H, W), RenderSettings(),
                                torch.zeros(2, 3, H, W, dtype=torch.float64))


@pytest.mark.parametrize("entry,name", _ARGUMENTS)
def test_a_tensor_of_another_dtype_is_refused_naming_it(hand, entry, name):
    args = _problem(hand)[entry]
    other = torch.float32 if args[name].dtype != torch.float32 else torch.float64
    if entry == "hand_twists":
        other = torch.int64  # the state decides the dtype; it must be a float one
    with pytest.raises(TorchconicError, match=_SHOWN.get(name, name)):
        _call(hand, entry, dict(args, **{name: args[name].to(other)}))


@pytest.mark.parametrize("entry,name", _ARGUMENTS)
def test_a_tensor_not_on_the_cpu_is_refused_naming_it(hand, entry, name):
    args = _problem(hand)[entry]
    with pytest.raises(TorchconicError, match=f"{_SHOWN.get(name, name)}: .*CPU"):
        _call(hand, entry, dict(args, **{name: args[name].to("meta")}))


@pytest.mark.parametrize("entry,name", _ARGUMENTS)
def test_non_contiguous_tensors_are_copied(hand, entry, name):
    args = _problem(hand)[entry]
    strided = torch.stack([args[name], args[name]], -1)[..., 0]  # the same values, every other element
    assert not strided.is_contiguous()
    want, got = _call(hand, entry, args), _call(hand, entry, dict(args, **{name: strided}))
    for a, b in zip(want if isinstance(want, tuple) else (want,), got if isinstance(got, tuple) else (got,)):
        assert torch.equal(a, b)


def test_the_hand_buffers_are_checked(hand):
    x = hand.rest_state(1, dtype=torch.float64)
    other = tc.HandModel.default()
    other.lengths = other.lengths[:-1]
    with pytest.raises(ShapeError, match="hand.lengths"):
        cpu_kernel.hand_twists(other, x)
    other = tc.HandModel.default()
    other.ellipsoid_bone = other.ellipsoid_bone.to(torch.int32)
    with pytest.raises(TorchconicError, match="hand.ellipsoid_bone"):
        cpu_kernel.hand_twists(other, x)
    other = tc.HandModel.default()
    other.ellipsoid_bone = other.ellipsoid_bone + other.num_bones  # would index past the bones
    with pytest.raises(TorchconicError, match="hand.ellipsoid_bone"):
        cpu_kernel.hand_twists(other, x)
    other = tc.HandModel.default()
    cpu_kernel.hand_twists(other, x)  # checked and remembered ...
    other.parents[3] = 7  # ... until a buffer is written: a parent after its child
    with pytest.raises(TorchconicError, match="hand.parents"):
        cpu_kernel.hand_twists(other, x)


def test_bad_settings_and_image_sizes_are_refused(hand):
    args = _problem(hand)["hard_raster"]
    with pytest.raises(TorchconicError, match="tau"):
        cpu_kernel.hard_raster(*args.values(), (H, W), RenderSettings(tau=0.1))
    with pytest.raises(TorchconicError, match="settings"):
        cpu_kernel.hard_raster(*args.values(), (H, W), None)
    for size in [(H, 0), (H,), (H, 2.5), "ab"]:
        with pytest.raises(TorchconicError, match="image_size"):
            cpu_kernel.hard_raster(*args.values(), size, RenderSettings())


# --------------------------------------------------------------------------- build and cache

def _fresh(monkeypatch, tmp_path):
    monkeypatch.setattr(cpu_kernel, "_library", None)
    monkeypatch.setattr(cpu_kernel, "_failed", None)
    monkeypatch.setattr(cpu_kernel, "_LAYOUT", None)
    monkeypatch.setenv("TORCHCONIC_CACHE", str(tmp_path))


def test_disabling_the_kernel_is_logged_without_a_warning(monkeypatch, tmp_path, caplog):
    _fresh(monkeypatch, tmp_path)
    monkeypatch.setenv("TORCHCONIC_CPU_KERNEL", "0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with caplog.at_level(logging.INFO, logger="torchconic.cpu_kernel"):
            assert cpu_kernel.available() is False
    assert "TORCHCONIC_CPU_KERNEL=0" in caplog.text


def test_a_missing_compiler_warns_once_and_falls_back(monkeypatch, tmp_path, hand):
    _fresh(monkeypatch, tmp_path)
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    with pytest.warns(RuntimeWarning, match="torch path.*6x slower.*install a C compiler such as gcc.*CC"):
        assert cpu_kernel.available() is False
    assert "no-such-compiler" in cpu_kernel._failed
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per process: the failure is remembered
        assert cpu_kernel.available() is False
        x = hand.rest_state(1, dtype=torch.float64)
        assert not backend.kernel_applies(x)
        with pytest.raises(RuntimeError, match="not available"):
            cpu_kernel.hard_raster(torch.zeros(1, 1, 1, 2), torch.eye(2).expand(1, 1, 1, 2, 2),
                                   torch.ones(1, 1, 1, dtype=torch.bool), (4, 4), RenderSettings())
        cams, x, target = _scene(hand, torch.float64, batch=1)
        assert tc.SilhouetteRenderer(hand, cams).normal_equations(x, target)[0].shape == (1, 26, 26)  # torch path


def test_a_failing_build_warns(monkeypatch, tmp_path):
    _fresh(monkeypatch, tmp_path)
    fake = tmp_path / "fakecc"
    fake.write_text("#!/bin/sh\nif [ \"$1\" = --version ]; then echo 'fakecc 1.0'; exit 0; fi\n"
                    "echo 'error: broken' >&2\nexit 1\n")
    fake.chmod(0o700)
    monkeypatch.setenv("CC", str(fake))
    with pytest.warns(RuntimeWarning, match="broken"):
        assert cpu_kernel.available() is False


def test_the_cache_key_names_source_flags_platform_and_compiler(monkeypatch):
    compiler = cpu_kernel._compiler()
    sources = {"hard_raster.c": b"int f;"}
    base = cpu_kernel._library_name(sources, compiler)
    assert cpu_kernel._library_name(sources, compiler) == base
    assert cpu_kernel._library_name({"hard_raster.c": b"int g;"}, compiler) != base
    monkeypatch.setitem(cpu_kernel._versions, compiler, "cc (Other) 99.1")
    assert cpu_kernel._library_name(sources, compiler) != base
    monkeypatch.undo()
    monkeypatch.setattr(cpu_kernel.platform, "machine", lambda: "other-arch")
    assert cpu_kernel._library_name(sources, compiler) != base
    monkeypatch.undo()
    monkeypatch.setattr(cpu_kernel.sys, "platform", "other-os")
    assert cpu_kernel._library_name(sources, compiler) != base
    monkeypatch.undo()
    monkeypatch.setattr(cpu_kernel, "_FLAGS", cpu_kernel._FLAGS + ["-g"])
    assert cpu_kernel._library_name(sources, compiler) != base


def test_the_compiler_version_is_asked_once_per_process(monkeypatch):
    compiler = cpu_kernel._compiler()
    monkeypatch.setattr(cpu_kernel, "_versions", {})
    runs = []
    real = cpu_kernel.subprocess.run
    monkeypatch.setattr(cpu_kernel.subprocess, "run", lambda *a, **k: runs.append(a) or real(*a, **k))
    first = cpu_kernel._compiler_version(compiler)
    assert first and cpu_kernel._compiler_version(compiler) == first and len(runs) == 1


def test_build_is_cached_by_its_key(monkeypatch, tmp_path):
    _fresh(monkeypatch, tmp_path)
    assert cpu_kernel.available() is True
    built = list(tmp_path.glob("hard_raster_*.so"))
    assert len(built) == 1
    stamp = built[0].stat().st_mtime_ns
    monkeypatch.setattr(cpu_kernel, "_library", None)
    assert cpu_kernel.available() is True and built[0].stat().st_mtime_ns == stamp  # loaded, not rebuilt


def test_threads_asking_at_once_build_it_once(monkeypatch, tmp_path):
    # The tracker's read-ahead thread and the main thread both ask on a fresh machine: without the
    # lock both built and staged under the same process id, and one lost its file to the other.
    _fresh(monkeypatch, tmp_path)
    builds, real = [], cpu_kernel._build
    monkeypatch.setattr(cpu_kernel, "_build", lambda: builds.append(1) or real())
    start, answers = threading.Barrier(4), []

    def ask():
        start.wait()
        answers.append(cpu_kernel.available())

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        workers = [threading.Thread(target=ask) for _ in range(4)]
        for w in workers:
            w.start()
        for w in workers:
            w.join()
    assert answers == [True] * 4 and builds == [1] and len(list(tmp_path.glob("hard_raster_*.so"))) == 1


def test_a_cache_others_can_write_is_not_used(monkeypatch, tmp_path):
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    _fresh(monkeypatch, shared)
    assert cpu_kernel.available() is True  # built in the next private folder instead
    assert not list(shared.glob("*.so"))


def test_the_work_buffer_size_comes_from_the_c(hand):
    lib = cpu_kernel._lib()
    assert lib.hand_twists_work_size(hand.num_bones, hand.num_dof) > 0
    x = hand.rest_state(1, dtype=torch.float64)
    out = cpu_kernel.HandTwists(*(torch.empty(1, *s, dtype=torch.float64) for s in
                                  [(hand.num_ellipsoids, 3), (hand.num_ellipsoids, 3, 3),
                                   (hand.num_ellipsoids, 6, hand.num_dof)]))
    work = torch.empty(lib.hand_twists_work_size(hand.num_bones, hand.num_dof) - 1, dtype=torch.float64)
    series = torch.ones(1, 3, dtype=torch.float64)
    fn = lib.hand_twists_f64
    z = x.data_ptr()  # any readable pointer: a too-small buffer is refused before anything is read
    assert fn(1, hand.num_bones, hand.num_dof, hand.num_ellipsoids, *([z] * 9), 0.0, series.data_ptr(), 1,
              *(t.data_ptr() for t in out), work.data_ptr(), work.numel()) == 1


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_moment_equations_are_the_torch_reduction(hand, dtype):
    """The normal equations from hard_moments' sums, in C (double), against moments_from_sums and
    reduced_normal_equations (the torch reference) computed in float64 from the same inputs: equal to
    double rounding, exactly symmetric; an ellipsoid that no parameter moves adds nothing."""
    cams, x, target = _scene(hand, dtype)
    renderer = tc.SilhouetteRenderer(hand, cams, saturation=0.5)
    centers, shapes, twists = cpu_kernel.hand_twists(hand, x)
    center, precision, valid, w = cpu_kernel.project_twists(centers, shapes, *renderer._cameras_like(x))
    _, sums, _ = cpu_kernel.hard_moments(center, precision, valid, (H, W), renderer.settings, target)
    JtJ, Jtr = cpu_kernel.moment_equations(sums, w, twists)
    moments, g = _jac.moments_from_sums(sums)
    ref_JtJ, ref_Jtr = _jac.reduced_normal_equations(w.flatten(0, 2).double(), twists.double(), moments, g)
    assert JtJ.dtype == Jtr.dtype == torch.float64 and JtJ.shape == (2, 26, 26) and Jtr.shape == (2, 26)
    assert ref_JtJ.abs().max() > 0 and ref_Jtr.abs().max() > 0
    assert (JtJ - ref_JtJ).abs().max() <= 1e-12 * ref_JtJ.abs().max()
    assert (Jtr - ref_Jtr).abs().max() <= 1e-12 * ref_Jtr.abs().max()
    assert torch.equal(JtJ, JtJ.transpose(1, 2))
    still = twists.clone()
    still[:, 0] = 0  # ellipsoid 0 moved by nothing: its moments drop out of both
    JtJ0, Jtr0 = cpu_kernel.moment_equations(sums, w, still)
    ref0, ref_r0 = _jac.reduced_normal_equations(w.flatten(0, 2).double(), still.double(), moments, g)
    assert (JtJ0 - ref0).abs().max() <= 1e-12 * ref0.abs().max() and not torch.equal(JtJ0, JtJ)
    assert (Jtr0 - ref_r0).abs().max() <= 1e-12 * ref_r0.abs().max()
    with pytest.raises(ShapeError, match="sums"):
        cpu_kernel.moment_equations(sums[:-1], w, twists)


def test_conic_count_limit_names_the_argument():
    # The kernel indexes conics (each pixel's winner) with int32; the limit cannot be allocated in a test.
    cpu_kernel._check_conic_count(2 ** 31 - 1, "center")
    for name in ("center", "state"):
        with pytest.raises(TorchconicError, match=f"^{name}: too many conics for the CPU kernel \\(2147483648\\)$"):
            cpu_kernel._check_conic_count(2 ** 31, name)
