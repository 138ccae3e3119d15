"""The silhouette renderer: batching, culled vs dense, precision, derivatives, soft and edge modes, errors."""
from __future__ import annotations

import math

import pytest
import torch

import torchconic as tc
from torchconic.ellipsoids import dual_quadric_to_ellipsoid

pytestmark = pytest.mark.usefixtures("backend")  # every test on the torch path and on the C kernel

F64 = torch.float64
METHODS = ["culled", "dense"]
# (tau, edge_width): hard, soft, soft edges, both
MODES = [(0.0, 0.0), (0.05, 0.0), (0.0, 0.2), (0.05, 0.2)]
MODE_IDS = ["hard", "soft", "edge", "soft-edge"]


@pytest.fixture(scope="module")
def hand():
    return tc.HandModel.default()


def hand_centre(hand, x=None):
    x = hand.rest_state(1, dtype=F64) if x is None else x
    return hand.ellipsoids(x)[0][0].mean(0)


def random_poses(hand, batch, seed=0, scale=0.2, dtype=F64):
    """The rest pose plus ``scale * randn`` on the rotation entries (not on the root position)."""
    g = torch.Generator().manual_seed(seed)
    x = hand.rest_state(batch, dtype=F64)
    x[:, 3:] += scale * torch.randn(batch, hand.num_dof - 3, generator=g, dtype=F64)
    return x.to(dtype)


def cameras_around(hand, num=3, size=(120, 160), distance=400.0, shift=None, fov_deg=50.0):
    target = hand_centre(hand) + (0 if shift is None else shift)
    return tc.Cameras.around(target=target, distance=distance, num_cameras=num, image_size=size,
                             fov_deg=fov_deg, start_deg=20.0)


def conic_values(conics: tc.Conics, image_size):
    """q = d^T A d of every conic at every pixel, (B, C, E, H, W); +inf for invalid conics (test-local)."""
    H, W = image_size
    v, u = torch.meshgrid(torch.arange(H, dtype=F64), torch.arange(W, dtype=F64), indexing="ij")
    c = conics.center.detach().to(F64)
    A = conics.precision.detach().to(F64)
    du = u - c[..., 0, None, None]
    dv = v - c[..., 1, None, None]
    q = A[..., 0, 0, None, None] * du ** 2 + 2 * A[..., 0, 1, None, None] * du * dv + A[..., 1, 1, None, None] * dv ** 2
    return torch.where(conics.valid[..., None, None], q, torch.full_like(q, math.inf))


def rel_err(a, b):
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-300))


# ---------------------------------------------------------------------------- batching, paths, devices
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("tau,edge_width", [MODES[0], MODES[3]], ids=["hard", "soft-edge"])
def test_batch_equals_single_renders(hand, method, tau, edge_width):
    cams = cameras_around(hand, num=2, size=(60, 80), distance=300.0)
    x = random_poses(hand, 3, seed=1)
    r = tc.SilhouetteRenderer(hand, cams, tau=tau, edge_width=edge_width, method=method)
    batch = r(x)
    assert batch.shape == (3, 2, 60, 80)
    assert (batch > 0).float().mean() > 0.02  # the hand is in view
    for b in range(3):
        single = r(x[b:b + 1])
        torch.testing.assert_close(batch[b:b + 1], single, rtol=0, atol=1e-12)
    assert not torch.equal(batch[0], batch[1])  # the poses differ


@pytest.mark.parametrize("tau,edge_width", MODES, ids=MODE_IDS)
def test_culled_equals_dense_forward(hand, tau, edge_width):
    cams = cameras_around(hand, size=(72, 96))
    x = random_poses(hand, 2, seed=2)
    culled = tc.SilhouetteRenderer(hand, cams, tau=tau, edge_width=edge_width, method="culled")(x)
    dense = tc.SilhouetteRenderer(hand, cams, tau=tau, edge_width=edge_width, method="dense")(x)
    assert (dense > 0).float().mean() > 0.02
    torch.testing.assert_close(culled, dense, rtol=0, atol=1e-12)


@pytest.mark.parametrize("tau,edge_width", MODES[:3], ids=MODE_IDS[:3])
def test_culled_equals_dense_derivatives(hand, tau, edge_width):
    """VJP (reverse mode) and jacfwd (forward mode) agree between the analytic culled path and autograd on dense."""
    cams = cameras_around(hand, num=2, size=(36, 48), distance=300.0)
    x = random_poses(hand, 1, seed=3)
    rc = tc.SilhouetteRenderer(hand, cams, tau=tau, edge_width=edge_width, method="culled")
    rd = tc.SilhouetteRenderer(hand, cams, tau=tau, edge_width=edge_width, method="dense")
    assert (rd(x) > 0).float().mean() > 0.05
    cot = torch.randn(1, 2, 36, 48, dtype=F64, generator=torch.Generator().manual_seed(4))
    xr = x.clone().requires_grad_(True)
    (gc,) = torch.autograd.grad((rc(xr) * cot).sum(), xr)
    (gd,) = torch.autograd.grad((rd(xr) * cot).sum(), xr)
    assert gd.abs().max() > 0
    assert rel_err(gc, gd) <= 1e-9
    Jc = torch.func.jacfwd(rc)(x)
    Jd = torch.func.jacfwd(rd)(x)
    assert Jc.shape == (1, 2, 36, 48, 1, hand.num_dof)
    assert rel_err(Jc, Jd) <= 1e-9
    # and forward and reverse mode agree with each other
    assert rel_err(torch.einsum("bchw,bchwkd->kd", cot, Jc), gd) <= 1e-9


@pytest.mark.parametrize("tau,edge_width", MODES, ids=MODE_IDS)
def test_dual_quadric_path_equals_renderer(hand, tau, edge_width):
    cams = cameras_around(hand, size=(60, 80), distance=300.0)
    x = random_poses(hand, 2, seed=5)
    for method in METHODS:
        r = tc.SilhouetteRenderer(hand, cams, tau=tau, edge_width=edge_width, method=method)
        direct = r(x)
        via_q = tc.render_dual_quadrics(hand.dual_quadrics(x), cams, tau=tau, edge_width=edge_width, method=method)
        assert (direct > 0).float().mean() > 0.02
        torch.testing.assert_close(via_q, direct, rtol=0, atol=1e-9)
        centers, shapes = hand.ellipsoids(x)
        via_e = tc.render_ellipsoids(centers, shapes, cams, tau=tau, edge_width=edge_width, method=method)
        torch.testing.assert_close(via_e, direct, rtol=0, atol=1e-12)


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DEVICES)
def device(request):
    return torch.device(request.param)


@pytest.mark.parametrize("method", METHODS)
def test_forward_on_device(hand, device, method):
    """The render follows the state's device and dtype and matches the float64 CPU render."""
    cams = cameras_around(hand, size=(60, 80), distance=300.0)
    x = random_poses(hand, 2, seed=6)
    ref = tc.SilhouetteRenderer(hand, cams, tau=0.05, edge_width=0.2, method=method)(x)
    hand_d = tc.HandModel.default().to(device)
    for dtype, tol in [(F64, 1e-9), (torch.float32, 1e-4)]:
        for cams_d in (cams, cams.to(device)):  # cameras elsewhere are moved to the state
            r = tc.SilhouetteRenderer(hand_d, cams_d, tau=0.05, edge_width=0.2, method=method)
            out = r(x.to(device=device, dtype=dtype))
            assert out.device.type == device.type and out.dtype == dtype
            torch.testing.assert_close(out.cpu().to(F64), ref, rtol=0, atol=tol)
            hard = tc.SilhouetteRenderer(hand_d, cams_d, method=method)(x.to(device=device, dtype=dtype))
            assert hard.device.type == device.type and hard.dtype == dtype


# ---------------------------------------------------------------------------- precision
@pytest.mark.parametrize("shift", [(0.0, 0.0, 0.0), (300.0, -200.0, 800.0)], ids=["origin", "far"])
@pytest.mark.parametrize("tau,edge_width", MODES, ids=MODE_IDS)
def test_float32_matches_float64_at_640x480(hand, shift, tau, edge_width):
    """Measured max |alpha32 - alpha64|: ~1.2e-5 near the origin, ~3e-5 for the hand 900 mm from it."""
    shift = torch.tensor(shift, dtype=F64)
    x = random_poses(hand, 2, seed=7)
    x[:, :3] += shift
    for distance in (400.0, 600.0):
        cams = cameras_around(hand, num=3, size=(480, 640), distance=distance, shift=shift)
        r = tc.SilhouetteRenderer(hand, cams, tau=tau, edge_width=edge_width, method="culled")
        a64 = r(x)
        a32 = r(x.float())
        assert a32.dtype == torch.float32
        assert (a64 > 0).float().mean() > 0.01
        assert float((a32.double() - a64).abs().max()) <= 1e-4


# ---------------------------------------------------------------------------- gradcheck
def close_camera(hand, size=(12, 16)):
    """One camera above the palm, fov 25 deg: the hand fills much of a tiny image."""
    target = hand_centre(hand)
    eye = (target + torch.tensor([0.0, 0.0, 400.0], dtype=F64))[None]
    return tc.Cameras.look_at(eye, target, up=(0.0, 1.0, 0.0), image_size=size, fov_deg=25.0)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("edge_width", [0.0, 0.2])
def test_gradcheck_state(hand, method, edge_width):
    """Full gradcheck of soft rendering (culled: also forward mode); with edge softness the fast (projected) one.

    Dense forward mode is checked against dense reverse mode through the culled jacfwd in
    test_culled_equals_dense_derivatives.
    """
    cams = close_camera(hand)
    x = random_poses(hand, 1, seed=8, scale=0.1)
    r = tc.SilhouetteRenderer(hand, cams, tau=0.05, edge_width=edge_width, method=method)
    img = r(x)
    assert (img > 0).float().mean() > 0.3
    assert torch.autograd.gradcheck(r, (x.clone().requires_grad_(True),), eps=1e-6, atol=1e-6, rtol=1e-4,
                                    check_forward_ad=method == "culled", fast_mode=edge_width > 0)


@pytest.mark.parametrize("method", METHODS)
def test_gradcheck_dual_quadrics(method):
    cams = tc.Cameras.look_at(torch.tensor([[0.0, 0.0, 300.0]], dtype=F64), torch.zeros(3, dtype=F64),
                              up=(0.0, 1.0, 0.0), image_size=(12, 16), fov_deg=20.0)
    rot = tc.rotvec_to_rotmat(torch.tensor([[0.3, -0.2, 0.5], [-0.4, 0.1, 0.2]], dtype=F64))
    Q = tc.ellipsoid_dual_quadric(torch.tensor([[5.0, 3.0, 0.0], [-20.0, -8.0, 10.0]], dtype=F64),
                                  torch.tensor([[40.0, 25.0, 30.0], [30.0, 20.0, 15.0]], dtype=F64), rot)[None]
    M = (Q / 2).clone().requires_grad_(True)

    def f(M):
        return tc.render_dual_quadrics(M + M.transpose(-1, -2), cams, tau=0.05, method=method)

    img = f(M)
    assert (img > 0).float().mean() > 0.3
    assert ((conic_values(tc.project_ellipsoids(*dual_quadric_to_ellipsoid(Q), cams.K, cams.R, cams.t),
                          (12, 16)) < 1).sum(2) >= 2).any()  # the two overlap
    assert torch.autograd.gradcheck(f, (M,), eps=1e-6, atol=1e-6, rtol=1e-4, check_forward_ad=True)


# ---------------------------------------------------------------------------- soft mode
def test_soft_mode_range_and_single_conic_pixels(hand):
    cams = cameras_around(hand, size=(60, 80), distance=300.0)
    x = random_poses(hand, 2, seed=9)
    r_hard = tc.SilhouetteRenderer(hand, cams)
    q = conic_values(r_hard.conics(x), cams.image_size)
    count = (q < 1).sum(2)  # conics covering each pixel
    assert (count == 1).sum() > 500 and (count >= 2).sum() > 100
    for method in METHODS:
        hard = tc.SilhouetteRenderer(hand, cams, method=method)(x)
        for tau in (0.5, 0.05, 0.005):
            soft = tc.SilhouetteRenderer(hand, cams, tau=tau, method=method)(x)
            assert soft.min() >= 0 and soft.max() <= 1
            single = count == 1
            torch.testing.assert_close(soft[single], hard[single], rtol=0, atol=1e-12)
            assert (soft[count == 0] == 0).all()
            assert (soft[count >= 2] > 0).all()


@pytest.mark.parametrize("edge_width", [0.0, 0.2])
def test_soft_converges_to_hard_linearly(hand, edge_width):
    """0 <= hard - soft <= (n - 1) tau / e per pixel, n the conics covering it, and the max error is O(tau).

    Bound: soft = sum_i a_i w_i / sum_i w_i with w_i = a_i^2 exp(a_i / tau), so with the max a_m and
    delta_i = a_m - a_i, hard - soft = sum_i w_i delta_i / sum_j w_j <= sum_{i != m} delta_i exp(-delta_i / tau)
    <= (n - 1) max_delta delta exp(-delta / tau) = (n - 1) tau / e.
    Measured on this scene (up to 15 conics on a pixel; the same with edge_width 0.2): max |hard - soft| / tau
    = 0.78, 0.77, 0.67, 0.58 at tau = 0.1, 0.05, 0.025, 0.0125, i.e. halving tau shrinks the max error by
    2.01, 2.31, 2.30 (asserted: 1.5 to 4, and max error <= 1.0 tau); the per-pixel bound is reached to 74%.
    """
    cams = cameras_around(hand)
    x = random_poses(hand, 3, seed=0)
    x[0] = hand.rest_state(1, dtype=F64)[0]
    hard = tc.SilhouetteRenderer(hand, cams, edge_width=edge_width)(x)
    reach = 1 + edge_width
    n = (conic_values(tc.SilhouetteRenderer(hand, cams).conics(x), cams.image_size) < reach).sum(2)
    errs = {}
    for tau in (0.1, 0.05, 0.025, 0.0125):
        soft = tc.SilhouetteRenderer(hand, cams, tau=tau, edge_width=edge_width)(x)
        diff = hard - soft
        assert diff.min() >= -1e-12
        assert (diff <= (n - 1).clamp(min=0) * tau / math.e + 1e-12).all()
        errs[tau] = float(diff.abs().max())
    for tau in (0.1, 0.05, 0.025):
        ratio = errs[tau] / errs[tau / 2]
        assert 1.5 <= ratio <= 4, (tau, errs)
        assert errs[tau] <= 1.0 * tau  # measured <= 0.78 tau; the rigorous bound (n - 1) / e is 5 tau here


# ---------------------------------------------------------------------------- edge width
def test_edge_width(hand):
    cams = cameras_around(hand, num=2, size=(48, 64), distance=300.0)
    x = random_poses(hand, 1, seed=10)
    conics = tc.SilhouetteRenderer(hand, cams).conics(x)
    qmin = conic_values(conics, cams.image_size).amin(2)  # (B, C, H, W)
    for method in METHODS:
        hard = tc.SilhouetteRenderer(hand, cams, method=method)(x)
        assert (hard[qmin >= 1] == 0).all()  # zero outside the contour when edge_width = 0
        assert (hard[qmin < 1 - 1e-9] > 0).all()
        r = tc.SilhouetteRenderer(hand, cams, edge_width=0.2, method=method)
        soft_edge = r(x)
        assert soft_edge.min() >= 0 and soft_edge.max() <= 1
        ring = (qmin > 1 + 1e-6) & (qmin < 1.2 - 1e-6)  # just outside the hard mask
        far = qmin > 1.2 + 1e-6
        assert ring.sum() > 50 and far.sum() > 1000
        assert (soft_edge[ring] > 0).all()
        assert (soft_edge[far] == 0).all()
        J = torch.func.jacfwd(r)(x)[..., 0, :]  # (B, C, H, W, D)
        grad_norm = J.abs().sum(-1)
        assert (grad_norm[ring] > 0).all()  # gradients reach pixels just outside the contour
        assert (grad_norm[far] == 0).all()
        assert (tc.SilhouetteRenderer(hand, cams, method=method).forward(x)[ring] == 0).all()
        # 1 at the centres: the pixel nearest to a centre is at most sqrt(0.5) px away, so there
        # alpha >= 1 - d^T A d >= 1 - 0.5 / b^2 (b the minor semi-axis; the edge profile is >= s);
        # i.e. >= 1 - 1e-3 for b >= 25 px, and a bound for every conic whose centre is in the image.
        checked = 0
        for k in range(2):
            for e in range(hand.num_ellipsoids):
                c = conics.center[0, k, e]
                minor2 = torch.linalg.eigvalsh(conics.covariance[0, k, e]).min()
                j, i = int(c[0].round()), int(c[1].round())
                if conics.valid[0, k, e] and 0 <= i < 48 and 0 <= j < 64:
                    assert soft_edge[0, k, i, j] >= 1 - 0.5 / minor2 - 1e-12
                    checked += 1
        assert checked >= 20


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("tau,edge_width", MODES, ids=MODE_IDS)
def test_one_at_the_centre_and_bounded(method, tau, edge_width):
    """Two overlapping conics centred on pixels, neither reaching the other's centre: alpha = 1 at both centres."""
    cov = torch.tensor([[[[[9.0, 2.0], [2.0, 4.0]], [[20.0, -3.0], [-3.0, 6.0]]]]], dtype=F64)
    conics = tc.Conics(center=torch.tensor([[[[4.0, 7.0], [10.0, 7.0]]]], dtype=F64), covariance=cov,
                       precision=torch.linalg.inv(cov), valid=torch.ones(1, 1, 2, dtype=torch.bool),
                       depth=torch.ones(1, 1, 2, dtype=F64))
    q = conic_values(conics, (14, 16))[0, 0]
    assert ((q < 1).sum(0) == 2).any()  # they overlap
    assert q[1, 7, 4] > 1.2 + 1e-6 and q[0, 7, 10] > 1.2 + 1e-6  # even the edge ramp misses the other centre
    img = tc.render_conics(conics, (14, 16), tau=tau, edge_width=edge_width, method=method)
    assert img.shape == (1, 1, 14, 16)
    assert float(img[0, 0, 7, 4]) == pytest.approx(1.0, abs=1e-12)
    assert float(img[0, 0, 7, 10]) == pytest.approx(1.0, abs=1e-12)
    assert img.min() >= 0 and img.max() <= 1


# ---------------------------------------------------------------------------- dtype, transforms, errors
def test_dtype_follows_state_and_function_transforms(hand):
    cams = cameras_around(hand, num=2, size=(24, 32), distance=300.0, fov_deg=40.0)  # float64 cameras
    x = random_poses(hand, 2, seed=11)
    for method in METHODS:
        r = tc.SilhouetteRenderer(hand, cams, tau=0.05, method=method)
        for dtype in (torch.float32, F64):
            xd = x.to(dtype)
            out = r(xd)
            assert out.dtype == dtype and out.device == xd.device
            conics = r.conics(xd)
            assert conics.center.dtype == dtype and conics.precision.dtype == dtype
            J = torch.func.jacfwd(r)(xd)
            assert J.shape == (2, 2, 24, 32, 2, hand.num_dof) and J.dtype == dtype
            assert torch.isfinite(J).all() and J.abs().sum() > 0
            xr = xd.clone().requires_grad_(True)
            (g,) = torch.autograd.grad(r(xr).sum(), xr)
            assert g.dtype == dtype and torch.isfinite(g).all() and g.abs().sum() > 0
            # batch b's image depends on state b only
            assert (J[0, :, :, :, 1] == 0).all() and (J[1, :, :, :, 0] == 0).all()
            torch.testing.assert_close(g, J.sum((1, 2, 3)).diagonal(dim1=0, dim2=1).T,
                                       rtol=1e-4 if dtype == torch.float32 else 1e-10, atol=1e-3)


def test_bad_arguments_raise_value_error(hand):
    cams = cameras_around(hand, num=1, size=(24, 32))
    x = hand.rest_state(1, dtype=F64)
    Q = hand.dual_quadrics(x)
    for kwargs in [dict(tau=-0.1), dict(tau=float("nan")), dict(edge_width=1.0), dict(edge_width=1.5),
                   dict(edge_width=-0.1), dict(method="fast"), dict(method="Dense")]:
        with pytest.raises(ValueError):
            tc.SilhouetteRenderer(hand, cams, **kwargs)
        with pytest.raises(ValueError):
            tc.render_dual_quadrics(Q, cams, **kwargs)
        centers, shapes = hand.ellipsoids(x)
        with pytest.raises(ValueError):
            tc.render_ellipsoids(centers, shapes, cams, **kwargs)
    r = tc.SilhouetteRenderer(hand, cams)
    for bad in [x[:, :25], x[0], torch.zeros(1, 27, dtype=F64), x[None]]:
        with pytest.raises(ValueError):
            r(bad)
    for bad in [Q[0], Q[..., :3, :3], Q[:, :, :3]]:
        with pytest.raises(ValueError):
            tc.render_dual_quadrics(bad, cams)
    tc.SilhouetteRenderer(hand, cams, tau=0.0, edge_width=0.999)(x)  # the limits themselves are fine


@pytest.mark.parametrize("bad", ["batch", "cameras", "size", "flat"])
def test_wrongly_shaped_target_names_target(hand, bad):
    """cost, normal_equations and tc.fit refuse a target of the wrong shape with a ValueError naming it
    (cost used to broadcast or fail inside torch, and the kernel read out of bounds)."""
    cams = cameras_around(hand, num=2, size=(24, 32))
    r = tc.SilhouetteRenderer(hand, cams)
    x = hand.rest_state(2, dtype=F64)
    target = {"batch": torch.zeros(1, 2, 24, 32), "cameras": torch.zeros(2, 3, 24, 32),
              "size": torch.zeros(2, 2, 32, 24), "flat": torch.zeros(2, 2 * 24 * 32)}[bad].to(F64)
    for call in (lambda: r.cost(x, target), lambda: r.normal_equations(x, target),
                 lambda: tc.fit(r, target, x, max_iters=2), lambda: r.overlap(x, target)):
        with pytest.raises(ValueError, match="target"):
            call()


@pytest.mark.parametrize("tau", [0.0, 0.05], ids=["hard", "soft"])
def test_overlap_counts_the_rendered_silhouettes_against_the_data(hand, tau):
    """overlap: per image the pixels in both silhouettes (render > 0, data > above) and the decided ones
    in either, on the path that renders (the kernel counts hard renders without the image)."""
    cams = cameras_around(hand, num=2, size=(48, 64))
    r = tc.SilhouetteRenderer(hand, cams, tau=tau, edge_width=0.2)
    x = random_poses(hand, 2, seed=3)
    data = (r(random_poses(hand, 2, seed=4)) > 0.3).to(F64)
    data[:, :, ::7] = 0.5  # undecided rows
    model = r(x) > 0
    for above, band in ((0.5, 0.25), (0.0, None)):
        got = r.overlap(x, data, above, band)
        inside = data > above
        decided = (data - 0.5).abs() > band if band is not None else torch.ones_like(inside)
        assert got.dtype == torch.int64 and got.shape == (2, 2, 2)
        assert torch.equal(got[..., 0], (model & inside).flatten(2).sum(-1))
        assert torch.equal(got[..., 1], ((model | inside) & decided).flatten(2).sum(-1))
        assert (got[..., 0] > 0).all() and (got[..., 0] < got[..., 1]).all()


def test_target_of_any_real_dtype_is_accepted(hand):
    cams = cameras_around(hand, num=1, size=(24, 32))
    r = tc.SilhouetteRenderer(hand, cams)
    x = hand.rest_state(1, dtype=F64)
    mask = r(x) > 0
    assert r.cost(x, mask).shape == (1,)
    torch.testing.assert_close(r.cost(x, mask.to(torch.uint8)), r.cost(x, mask.to(F64)))


def test_settings_object_or_loose_arguments(hand):
    cams = cameras_around(hand, num=1, size=(24, 32))
    settings = tc.RenderSettings(tau=0.05, saturation=0.5)
    r = tc.SilhouetteRenderer(hand, cams, settings=settings)
    assert r.settings is settings and (r.tau, r.saturation, r.method) == (0.05, 0.5, "culled")
    assert r.settings == tc.SilhouetteRenderer(hand, cams, tau=0.05, saturation=0.5).settings
    x = hand.rest_state(1, dtype=F64)
    torch.testing.assert_close(r(x), tc.render_ellipsoids(*hand.ellipsoids(x), cams, settings=settings))
    for make in (lambda: tc.SilhouetteRenderer(hand, cams, tau=0.1, settings=settings),
                 lambda: tc.render_dual_quadrics(hand.dual_quadrics(x), cams, method="dense", settings=settings),
                 lambda: tc.SilhouetteRenderer(hand, cams, settings=dict(tau=0.1))):
        with pytest.raises(tc.TorchconicError, match="settings"):
            make()


# ---------------------------------------------------------------------------- behind the camera
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("tau,edge_width", MODES, ids=MODE_IDS)
def test_camera_looking_away(hand, method, tau, edge_width):
    target = hand_centre(hand)
    eye = target + torch.tensor([0.0, 0.0, 300.0], dtype=F64)
    away = tc.Cameras.look_at(eye[None], eye + torch.tensor([0.0, 0.0, 100.0], dtype=F64),
                              up=(0.0, 1.0, 0.0), image_size=(24, 32), fov_deg=60.0)
    towards = tc.Cameras.look_at(eye[None], target, up=(0.0, 1.0, 0.0), image_size=(24, 32), fov_deg=60.0)
    x = random_poses(hand, 1, seed=12).requires_grad_(True)
    r_away = tc.SilhouetteRenderer(hand, away, tau=tau, edge_width=edge_width, method=method)
    img = r_away(x)
    assert (img == 0).all()
    assert not r_away.conics(x).valid.any()
    (g,) = torch.autograd.grad((img * torch.rand_like(img)).sum(), x)
    assert torch.isfinite(g).all() and (g == 0).all()
    J = torch.func.jacfwd(r_away)(x.detach())
    assert torch.isfinite(J).all() and (J == 0).all()
    # the same camera turned round sees the hand
    assert (tc.SilhouetteRenderer(hand, towards, tau=tau, edge_width=edge_width, method=method)(x) > 0).any()


@pytest.mark.parametrize("tau", [0.0, 0.05])
def test_autocast_renders_in_float32(hand, tau):
    """Under torch.autocast (CPU bfloat16 here; CUDA float16/bfloat16 alike) the renderer computes in
    float32: bfloat16 fields were 0.24 off in alpha. States in bfloat16 are taken as their float32 values."""
    cams = cameras_around(hand, num=2, size=(30, 40))
    r = tc.SilhouetteRenderer(hand, cams, tau=tau)
    x = random_poses(hand, 2, seed=4, dtype=torch.float32)
    target = (r(x.detach()) > 0).float()
    ref_image, ref_ne = r(x), r.normal_equations(x, target)
    ref_dual = tc.render_dual_quadrics(hand.dual_quadrics(x), cams, tau=tau)
    xg = x.clone().requires_grad_()
    (ref_grad,) = torch.autograd.grad(r(xg).square().sum(), xg)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        image, ne = r(x), r.normal_equations(x, target)
        (grad,) = torch.autograd.grad(r(xg).square().sum(), xg)
        dual = tc.render_dual_quadrics(hand.dual_quadrics(x), cams, tau=tau)
        half = r(x.bfloat16())
    assert image.dtype == torch.float32 and half.dtype == torch.float32
    torch.testing.assert_close(image, ref_image, atol=1e-5, rtol=0)
    torch.testing.assert_close(dual, ref_dual, atol=1e-5, rtol=0)
    torch.testing.assert_close(grad, ref_grad, atol=1e-5 * ref_grad.abs().max().item(), rtol=0)
    for got, want in zip(ne, ref_ne):
        torch.testing.assert_close(got, want, atol=1e-5 * want.abs().max().item(), rtol=0)
    torch.testing.assert_close(half, r(x.bfloat16().float()), atol=1e-5, rtol=0)
