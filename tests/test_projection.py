"""Projection of ellipsoids to normalised conics (eqs 15-17) and its tangents."""
import math

import pytest
import torch
from torch.func import jacfwd

import torchconic as tc
from torchconic.ellipsoids import ellipsoid_dual_quadric, ellipsoid_shape
from torchconic.projection import conic_matrix, dual_quadric_to_conic, project_ellipsoid_tangents, project_ellipsoids


def _random_rotation(n, gen, dtype=torch.float64):
    q = torch.randn(n, 4, generator=gen, dtype=dtype)
    return tc.quat_to_rotmat(q / q.norm(dim=-1, keepdim=True))


def _scene(B=2, E=5, seed=0, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    centers = torch.randn(B, E, 3, generator=gen, dtype=dtype) * 40
    radii = 5 + 25 * torch.rand(B, E, 3, generator=gen, dtype=dtype)
    rot = _random_rotation(B * E, gen, dtype).view(B, E, 3, 3)
    cams = tc.Cameras.around(distance=500, num_cameras=3, image_size=(120, 160)).to(dtype=dtype)
    return centers, ellipsoid_shape(radii, rot), cams


def _project(centers, shapes, cams, tangents=None):
    """Conics, or with ``(d_centers, d_shapes)`` the conics and their tangents."""
    if tangents is None:
        return project_ellipsoids(centers, shapes, cams.K, cams.R, cams.t)
    return project_ellipsoid_tangents(centers, shapes, cams.K, cams.R, cams.t, *tangents)


def test_conic_matches_reference_eqs_15_17():
    centers, shapes, cams = _scene()
    conics = _project(centers, shapes, cams)
    assert conics.valid.all()
    Q = ellipsoid_dual_quadric(centers, shape=shapes)[:, None]
    ref = dual_quadric_to_conic(Q, cams.projection_matrices()[None, :, None])
    ours = conic_matrix(conics.center, conics.precision)
    assert torch.allclose(ours, ref, rtol=1e-9, atol=1e-9 * ref.abs().max().item())


def test_normalisation_minus_one_at_centre_zero_on_contour():
    centers, shapes, cams = _scene()
    conics = _project(centers, shapes, cams)
    C = conic_matrix(conics.center, conics.precision)
    m0 = torch.cat([conics.center, torch.ones_like(conics.center[..., :1])], -1)
    at_centre = (m0[..., None, :] @ C @ m0[..., :, None])[..., 0, 0]
    assert torch.allclose(at_centre, -torch.ones_like(at_centre), atol=1e-10)
    # Points on the ellipse d^T Sigma^-1 d = 1: d = L [cos, sin] with Sigma = L L^T.
    L = torch.linalg.cholesky(conics.covariance)
    angle = torch.linspace(0, 2 * math.pi, 17, dtype=torch.float64)
    unit = torch.stack([angle.cos(), angle.sin()], -1)  # (17, 2)
    pts = conics.center[..., None, :] + (L[..., None, :, :] @ unit[..., None])[..., 0]
    m = torch.cat([pts, torch.ones_like(pts[..., :1])], -1)
    on_contour = (m[..., None, :] @ C[..., None, :, :] @ m[..., :, None])[..., 0, 0]
    assert on_contour.abs().max() < 1e-9


def test_contour_is_the_silhouette_of_the_ellipsoid():
    # The rim of the ellipsoid seen from the camera centre projects onto the conic's contour:
    # points X on the ellipsoid whose normal is perpendicular to the viewing ray.
    centers, shapes, cams = _scene(B=1, E=3, seed=3)
    conics = _project(centers, shapes, cams)
    C = conic_matrix(conics.center, conics.precision)[0]  # (C, E, 3, 3)
    P = cams.projection_matrices()
    o = cams.centers()
    for c in range(len(cams)):
        for e in range(3):
            S = shapes[0, e]
            Sinv = torch.linalg.inv(S)
            w = o[c] - centers[0, e]  # camera centre in ellipsoid coordinates
            # Rim: (X - c)^T Sinv (X - c) = 1 and (X - c)^T Sinv w = 1 (polar plane of the centre).
            n = Sinv @ w
            base = w / (w @ n)  # on the polar plane y^T n = 1
            u1 = torch.linalg.svd(n[None])[2][1:]  # two directions in the polar plane
            M = u1 @ Sinv @ u1.T
            k = 1 - base @ Sinv @ base
            Lm = torch.linalg.cholesky(M / k)
            t = torch.linspace(0, 2 * math.pi, 9, dtype=torch.float64)
            coeffs = torch.linalg.solve(Lm.T, torch.stack([t.cos(), t.sin()]))
            X = centers[0, e] + base + (u1.T @ coeffs).T
            assert torch.allclose(((X - centers[0, e]) @ Sinv * (X - centers[0, e])).sum(-1),
                                  torch.ones(9, dtype=torch.float64), atol=1e-9)
            m = (P[c] @ torch.cat([X, torch.ones(9, 1, dtype=torch.float64)], -1).T).T
            m = m / m[:, 2:]
            field = (m @ C[c, e] * m).sum(-1)
            assert field.abs().max() < 1e-7


@pytest.mark.parametrize("where", ["behind", "contains_camera", "straddles_principal_plane"])
def test_invalid_ellipsoids_are_detected(where):
    cams = tc.Cameras.look_at(torch.tensor([[0.0, 0.0, -500.0]]), torch.zeros(3), up=(0, -1, 0),
                              image_size=(120, 160)).to(dtype=torch.float64)
    center = {"behind": [0.0, 0.0, -800.0], "contains_camera": [0.0, 0.0, -490.0],
              "straddles_principal_plane": [60.0, 0.0, -500.0]}[where]
    centers = torch.tensor([[center, [0.0, 0.0, 0.0]]], dtype=torch.float64)
    radii = torch.tensor([[[80.0, 30.0, 30.0], [20.0, 20.0, 20.0]]], dtype=torch.float64)
    shapes = ellipsoid_shape(radii, torch.eye(3, dtype=torch.float64).expand(1, 2, 3, 3))
    conics = _project(centers, shapes, cams)
    assert conics.valid.tolist() == [[[False, True]]]
    for field in (conics.center, conics.covariance, conics.precision):
        assert torch.isfinite(field).all()
    # No NaN leaks into gradients through the excluded ellipsoid.
    c = centers.clone().requires_grad_()
    out = _project(c, shapes, cams)
    (out.center.sum() + out.precision.sum()).backward()
    assert torch.isfinite(c.grad).all()


def test_tangents_equal_jacfwd():
    hand = tc.HandModel.default()
    gen = torch.Generator().manual_seed(1)
    x = hand.rest_state(2, dtype=torch.float64) + 0.1 * torch.randn(2, 26, generator=gen, dtype=torch.float64)
    cams = tc.Cameras.around(distance=450, num_cameras=2, image_size=(120, 160), up=(0, 1, 0)).to(dtype=torch.float64)
    conics, d_m, d_a = _project(*hand.ellipsoid_tangents(x)[:2], cams, hand.ellipsoid_tangents(x)[2:])
    J = jacfwd(lambda xx: _project(*hand.ellipsoids(xx), cams)[:3])(x)
    Jm = J[0].diagonal(dim1=0, dim2=4).permute(4, 0, 1, 2, 3)  # (B, C, E, 2, D)
    JA = J[2].diagonal(dim1=0, dim2=5).permute(5, 0, 1, 2, 3, 4)  # (B, C, E, 2, 2, D)
    assert torch.allclose(Jm, d_m.transpose(-1, -2), atol=1e-10 * Jm.abs().max().item())
    assert torch.allclose(JA, d_a.permute(0, 1, 2, 4, 5, 3), atol=1e-10 * JA.abs().max().item())


def test_gradcheck_projection_and_normalisation():
    centers, shapes, cams = _scene(B=1, E=2, seed=5)
    radii_rot = torch.linalg.cholesky(shapes)

    def f(c, L):
        conics = _project(c, L @ L.transpose(-1, -2), cams)
        return conic_matrix(conics.center, conics.precision)

    assert torch.autograd.gradcheck(f, (centers.requires_grad_(), radii_rot.requires_grad_()))


def test_float32_keeps_digits_far_from_the_origin():
    centers, shapes, cams = _scene(B=1, E=4, seed=7)
    far = tc.Cameras(cams.K, cams.R, cams.t - (cams.R @ torch.tensor([2000.0, -1500.0, 3000.0],
                                                                          dtype=torch.float64)), cams.image_size)
    moved = centers + torch.tensor([2000.0, -1500.0, 3000.0], dtype=torch.float64)
    c64 = _project(moved, shapes, far)
    c32 = _project(moved.float(), shapes.float(), far.to(dtype=torch.float32))
    assert (c32.center.double() - c64.center).abs().max() < 2e-3
    rel = (c32.covariance.double() - c64.covariance).abs().max() / c64.covariance.abs().max()
    assert rel < 1e-5


def test_shape_errors():
    centers, shapes, cams = _scene()
    with pytest.raises(ValueError):
        project_ellipsoids(centers[..., :2], shapes, cams.K, cams.R, cams.t)
    with pytest.raises(ValueError):
        project_ellipsoids(centers, shapes, cams.K[:, :2], cams.R, cams.t)


def _twist_scene(seed=3):
    centers, shapes, cams = _scene(B=2, E=6, seed=seed)
    centers = centers.clone()
    centers[0, 0] = cams.R[0].T @ (torch.tensor([0.0, 0.0, -50.0], dtype=torch.float64) - cams.t[0])  # behind cam 0
    centers[1, 1] = -(cams.R[1].T @ cams.t[1])  # contains camera 1's centre
    return centers, shapes, cams


def test_twist_projection_equals_projection_with_rigid_motion_tangents():
    from torchconic.ellipsoids import rigid_motion_tangents
    from torchconic.projection import project_ellipsoid_twists

    centers, shapes, cams = _twist_scene()
    ref, ref_m, ref_a = _project(centers, shapes, cams, rigid_motion_tangents(centers, shapes))
    fast, d_m, d_a = project_ellipsoid_twists(centers, shapes, cams.K, cams.R, cams.t)
    assert not ref.valid.all() and torch.equal(fast.valid, ref.valid)
    for got, want in zip(fast, ref):
        if got.dtype != torch.bool:
            assert torch.allclose(got, want, atol=1e-10 * want.abs().max().item(), rtol=1e-10)
    assert d_m.shape == (2, 3, 6, 6, 2) and d_a.shape == (2, 3, 6, 6, 2, 2)
    assert torch.allclose(d_m, ref_m, atol=1e-10 * ref_m.abs().max().item())
    assert torch.allclose(d_a, ref_a, atol=1e-10 * ref_a.abs().max().item())
    assert (d_m[~fast.valid] == 0).all() and (d_a[~fast.valid] == 0).all()


def test_twist_projection_float32_matches_float64():
    from torchconic.projection import project_ellipsoid_twists

    centers, shapes, cams = _twist_scene()
    c32 = cams.to(dtype=torch.float32)
    f64, m64, a64 = project_ellipsoid_twists(centers, shapes, cams.K, cams.R, cams.t)
    f32, m32, a32 = project_ellipsoid_twists(centers.float(), shapes.float(), c32.K, c32.R, c32.t)
    ok = f64.valid
    assert (f32.center.double() - f64.center)[ok].abs().max() < 1e-3
    assert ((m32.double() - m64)[ok].abs().max() / m64.abs().max()) < 1e-5
    assert ((a32.double() - a64)[ok].abs().max() / a64.abs().max()) < 1e-4
