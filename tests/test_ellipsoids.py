import pytest
import torch
from torch.autograd import gradcheck

from torchconic.check import ShapeError
from torchconic.ellipsoids import (
    dual_quadric_to_ellipsoid,
    ellipsoid_dual_quadric,
    ellipsoid_shape,
)
from torchconic.errors import TorchconicError
from torchconic.rotations import rotvec_to_rotmat

F64 = torch.float64


def from_shape(center, shape):
    """The dual quadric from centre and shape matrix (the shape= form)."""
    return ellipsoid_dual_quadric(center, shape=shape)


def tol(dtype):
    return {"atol": 1e-4, "rtol": 1e-4} if dtype == torch.float32 else {"atol": 1e-10, "rtol": 1e-10}


def random_ellipsoids(*shape, seed=0, dtype=F64, device="cpu", spread=3.0):
    g = torch.Generator().manual_seed(seed)
    center = torch.randn(*shape, 3, generator=g, dtype=F64) * spread
    radii = torch.rand(*shape, 3, generator=g, dtype=F64) * 2 + 0.5
    rotation = rotvec_to_rotmat(torch.randn(*shape, 3, generator=g, dtype=F64))
    return tuple(t.to(device=device, dtype=dtype) for t in (center, radii, rotation))


def literal_dual_quadric(center, radii, rotation):
    """The paper's route: Q = diag(1/r^2, -1), Q' = T^-T Q T^-1 (eq. 12), Q*' = inv(Q') (eq. 16)."""
    batch = center.shape[:-1]
    Q = torch.diag_embed(torch.cat([1 / radii**2, -torch.ones(*batch, 1, dtype=center.dtype)], dim=-1))
    T = torch.zeros(*batch, 4, 4, dtype=center.dtype)
    T[..., :3, :3] = rotation
    T[..., :3, 3] = center
    T[..., 3, 3] = 1
    T_inv = torch.linalg.inv(T)
    Q_prime = T_inv.transpose(-1, -2) @ Q @ T_inv
    Q_star = torch.linalg.inv(Q_prime)
    return Q_star / -Q_star[..., 3:, 3:]  # the scale that makes [3, 3] = -1


def test_unit_sphere_at_origin():
    Q = ellipsoid_dual_quadric(torch.zeros(3, dtype=F64), torch.ones(3, dtype=F64), torch.eye(3, dtype=F64))
    assert torch.equal(Q, torch.diag(torch.tensor([1.0, 1.0, 1.0, -1.0], dtype=F64)))


def test_dual_quadric_equals_literal_route():
    c, r, R = random_ellipsoids(20, seed=0, spread=30.0)
    torch.testing.assert_close(ellipsoid_dual_quadric(c, r, R), literal_dual_quadric(c, r, R), atol=1e-8, rtol=1e-10)


def test_dual_quadric_properties(device, dtype):
    c, r, R = random_ellipsoids(2, 5, seed=1, dtype=dtype, device=device)
    Q = ellipsoid_dual_quadric(c, r, R)
    assert Q.shape == (2, 5, 4, 4) and Q.dtype == dtype and Q.device == c.device
    torch.testing.assert_close(Q, Q.transpose(-1, -2), **tol(dtype))
    assert (Q[..., 3, 3] == -1).all()
    torch.testing.assert_close(Q[..., :3, 3], -c, atol=0, rtol=0)


def test_dual_quadric_matches_literal_in_both_dtypes(device, dtype):
    c, r, R = random_ellipsoids(10, seed=2)
    expected = literal_dual_quadric(c, r, R)
    Q = ellipsoid_dual_quadric(*(t.to(device=device, dtype=dtype) for t in (c, r, R)))
    torch.testing.assert_close(Q.cpu().double(), expected, **tol(dtype))


def test_surface_points_satisfy_quadric(device, dtype):
    c, r, R = random_ellipsoids(8, seed=3, dtype=F64)
    g = torch.Generator().manual_seed(4)
    n = torch.randn(8, 50, 3, generator=g, dtype=F64)
    n = n / n.norm(dim=-1, keepdim=True)
    X = c[:, None] + ((R * r[:, None, :])[:, None] @ n[..., None])[..., 0]  # c + R diag(r) n
    M = torch.cat([X, torch.ones(8, 50, 1, dtype=F64)], dim=-1)
    Q = ellipsoid_dual_quadric(*(t.to(device=device, dtype=dtype) for t in (c, r, R)))
    Qi = torch.linalg.inv(Q.cpu().double())[:, None]
    val = (M[..., None, :] @ Qi @ M[..., :, None])[..., 0, 0]
    torch.testing.assert_close(val, torch.zeros_like(val), atol=1e-4 if dtype == torch.float32 else 1e-10, rtol=0)
    # the centre is inside: negative
    Mc = torch.cat([c, torch.ones(8, 1, dtype=F64)], -1)
    assert ((Mc[:, None, :] @ Qi[:, 0] @ Mc[:, :, None]) < 0).all()


@pytest.mark.parametrize("scale", [1.0, -3.7, 1e-3])
def test_dual_quadric_to_ellipsoid_inverts(scale, device, dtype):
    c, r, R = random_ellipsoids(3, 4, seed=5, dtype=dtype, device=device)
    Q = ellipsoid_dual_quadric(c, r, R) * scale
    center, shape = dual_quadric_to_ellipsoid(Q)
    assert center.shape == (3, 4, 3) and shape.shape == (3, 4, 3, 3)
    torch.testing.assert_close(center, c, **tol(dtype))
    torch.testing.assert_close(shape, ellipsoid_shape(r, R), **tol(dtype))


def test_to_dual_quadric_and_back_from_center_and_shape():
    c, r, R = random_ellipsoids(6, seed=6, spread=100.0)
    S = ellipsoid_shape(r, R)
    center, shape = dual_quadric_to_ellipsoid(ellipsoid_dual_quadric(c, shape=S))
    torch.testing.assert_close(center, c, atol=0, rtol=0)
    torch.testing.assert_close(shape, S, atol=1e-10, rtol=0)


def test_degenerate_dual_quadric_gives_zero_shape():
    Q = torch.zeros(2, 4, 4, dtype=F64)
    Q[:, :3, :3] = torch.eye(3)
    center, shape = dual_quadric_to_ellipsoid(Q)
    assert torch.isfinite(center).all()
    assert torch.equal(shape, torch.zeros(2, 3, 3, dtype=F64))


def test_ellipsoid_shape_symmetric_positive_definite(device, dtype):
    _, r, R = random_ellipsoids(30, seed=7, dtype=dtype, device=device)
    S = ellipsoid_shape(r, R)
    assert S.shape == (30, 3, 3)
    torch.testing.assert_close(S, S.transpose(-1, -2), **tol(dtype))
    eig = torch.linalg.eigvalsh(S.double())
    assert (eig > 0).all()
    torch.testing.assert_close(eig, (r.double() ** 2).sort(dim=-1).values, **tol(dtype))


def test_ellipsoid_shape_axes_are_rotation_columns():
    _, r, R = random_ellipsoids(5, seed=8)
    S = ellipsoid_shape(r, R)
    for i in range(3):
        torch.testing.assert_close(S @ R[..., :, i:i + 1], (r[..., i:i + 1] ** 2)[..., None] * R[..., :, i:i + 1])


@pytest.mark.parametrize(
    "fn, args, name",
    [
        (ellipsoid_shape, ((2,), (3, 3)), "radii"),
        (ellipsoid_shape, ((3,), (3, 4)), "rotation"),
        (from_shape, ((4,), (3, 3)), "center"),
        (from_shape, ((3,), (3,)), "shape"),
        (ellipsoid_dual_quadric, ((3,), (5, 3), (2, 3)), "rotation"),
        (ellipsoid_dual_quadric, ((3,), (3, 1), (3, 3)), "radii"),
        (dual_quadric_to_ellipsoid, ((4, 3),), "dual_quadric"),
        (dual_quadric_to_ellipsoid, ((3, 3),), "dual_quadric"),
    ],
)
def test_shape_errors(fn, args, name):
    with pytest.raises(ShapeError, match=name):
        fn(*(torch.zeros(shape) for shape in args))


def test_gradcheck_ellipsoid_dual_quadric():
    c, r, R = random_ellipsoids(3, seed=9)
    inputs = tuple(t.clone().requires_grad_(True) for t in (c, r, R))
    assert gradcheck(ellipsoid_dual_quadric, inputs)


@pytest.mark.parametrize("radii, rotation, shape", [(False, False, False), (True, False, False), (False, True, False),
                                                    (True, True, True), (False, True, True)])
def test_dual_quadric_needs_axes_or_shape_not_both(radii, rotation, shape):
    c, r, R = random_ellipsoids(2, seed=3)
    args = dict(radii=r if radii else None, rotation=R if rotation else None, shape=ellipsoid_shape(r, R) if shape else None)
    with pytest.raises(TorchconicError, match="radii and rotation, or shape"):
        ellipsoid_dual_quadric(c, **args)


def test_gradcheck_from_shape():
    c, r, R = random_ellipsoids(3, seed=10)
    inputs = (c.clone().requires_grad_(True), ellipsoid_shape(r, R).clone().requires_grad_(True))
    assert gradcheck(from_shape, inputs)


def test_gradcheck_dual_quadric_to_ellipsoid():
    c, r, R = random_ellipsoids(3, seed=11)
    Q = (ellipsoid_dual_quadric(c, r, R) * -2.5).requires_grad_(True)
    assert gradcheck(dual_quadric_to_ellipsoid, (Q,))


def test_rigid_motion_tangents_equal_jacfwd_of_a_rigid_motion():
    from torchconic.ellipsoids import rigid_motion_tangents
    from torchconic.rotations import rotvec_to_rotmat

    gen = torch.Generator().manual_seed(4)
    center = torch.randn(5, 3, generator=gen, dtype=torch.float64) * 30
    radii = 5 + 10 * torch.rand(5, 3, generator=gen, dtype=torch.float64)
    shape = ellipsoid_shape(radii, rotvec_to_rotmat(torch.randn(5, 3, generator=gen, dtype=torch.float64)))

    def moved(twist):  # rotate by omega (angle |omega|) about the origin, then translate by v
        R = rotvec_to_rotmat(twist[:3] / 2)  # half-angle convention
        return center @ R.T + twist[3:], R @ shape @ R.T

    Jc, Js = torch.func.jacfwd(moved)(torch.zeros(6, dtype=torch.float64))
    d_center, d_shape = rigid_motion_tangents(center, shape)
    assert torch.allclose(d_center, Jc.permute(0, 2, 1), atol=1e-12)
    assert torch.allclose(d_shape, Js.permute(0, 3, 1, 2), atol=1e-12)
