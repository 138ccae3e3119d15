import math

import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, quaternion_to_rotation_matrix
from torch.autograd import gradcheck
from torch.func import jacfwd, vmap

from torchconic.check import ShapeError
from torchconic.rotations import (
    dq_quat_to_rotmat,
    dx_rotvec_to_quat,
    dx_rotvec_to_rotmat,
    quat_to_rotmat,
    rotvec_to_quat,
    rotvec_to_rotmat,
)

F64 = torch.float64
THRESHOLD_NORM = 0.1  # |x|^2 = 1e-2: where the series hands over to the closed form


def tol(dtype):
    return {"atol": 1e-6, "rtol": 1e-5} if dtype == torch.float32 else {"atol": 1e-12, "rtol": 1e-12}


def with_norm(norm, seed=0, dtype=F64):
    """A rotation vector of the given norm along a random direction."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(3, generator=g, dtype=F64)
    return (d / d.norm() * norm).to(dtype)


def random_rotvecs(*shape, seed=0, dtype=F64, device="cpu"):
    """Rotation vectors with half-angles spread over (0, pi)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(*shape, 3, generator=g, dtype=F64)
    norms = torch.rand(*shape, 1, generator=g, dtype=F64) * (math.pi - 0.2) + 0.15
    return (x / x.norm(dim=-1, keepdim=True) * norms).to(device=device, dtype=dtype)


# Named inputs at which derivatives are compared (float64).
POINTS = {
    "zero": torch.zeros(3, dtype=F64),
    "tiny": with_norm(1e-5, seed=1),
    "below_threshold": with_norm(0.0999, seed=2),
    "above_threshold": with_norm(0.1001, seed=3),
    "random_small": with_norm(0.6, seed=4),
    "random_large": with_norm(2.5, seed=5),
    "axis_aligned": torch.tensor([0.0, 0.0, 0.7], dtype=F64),
}


# ----------------------------------------------------------------- forward maps
def test_quat_is_unit(device, dtype):
    x = random_rotvecs(50, seed=0, dtype=dtype, device=device)
    x = torch.cat([x, torch.zeros(1, 3, dtype=dtype, device=device), 1e-4 * x[:5]])
    q = rotvec_to_quat(x)
    assert q.shape == (x.shape[0], 4) and q.dtype == dtype and q.device == x.device
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(x.shape[0], dtype=dtype, device=device), **tol(dtype))


def test_quat_is_half_angle(device, dtype):
    x = random_rotvecs(20, seed=1, dtype=dtype, device=device)
    q = rotvec_to_quat(x)
    n = x.norm(dim=-1)
    torch.testing.assert_close(q[:, 0], torch.cos(n), **tol(dtype))
    torch.testing.assert_close(q[:, 1:], torch.sin(n)[:, None] * x / n[:, None], **tol(dtype))


def test_rotmat_angle_is_twice_norm_vs_kornia(device, dtype):
    x = random_rotvecs(40, seed=2, dtype=dtype, device=device)
    x = torch.cat([x, 1e-3 * x[:5], torch.zeros(1, 3, dtype=dtype, device=device)])
    expected = axis_angle_to_rotation_matrix(2 * x)
    torch.testing.assert_close(rotvec_to_rotmat(x), expected, atol=1e-5 if dtype == torch.float32 else 1e-12, rtol=0)


def test_quat_to_rotmat_vs_kornia_on_unit_quaternions(device, dtype):
    g = torch.Generator().manual_seed(3)
    q = torch.randn(30, 4, generator=g, dtype=F64)
    q = (q / q.norm(dim=-1, keepdim=True)).to(device=device, dtype=dtype)
    expected = quaternion_to_rotation_matrix(q)
    torch.testing.assert_close(quat_to_rotmat(q), expected, atol=1e-6 if dtype == torch.float32 else 1e-14, rtol=0)


def test_rotmat_is_orthonormal_with_unit_det(device, dtype):
    x = random_rotvecs(60, seed=4, dtype=dtype, device=device)
    R = rotvec_to_rotmat(x)
    eye = torch.eye(3, dtype=dtype, device=device).expand_as(R)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye, **tol(dtype))
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(60, dtype=dtype, device=device), **tol(dtype))


def test_rotation_about_z_turns_x_to_y(device, dtype):
    # half-angle pi/4 about +z is a quarter turn: e1 -> e2
    x = torch.tensor([0.0, 0.0, math.pi / 4], dtype=dtype, device=device)
    R = rotvec_to_rotmat(x)
    e1 = torch.tensor([1.0, 0.0, 0.0], dtype=dtype, device=device)
    e2 = torch.tensor([0.0, 1.0, 0.0], dtype=dtype, device=device)
    torch.testing.assert_close(R @ e1, e2, atol=1e-6 if dtype == torch.float32 else 1e-15, rtol=0)


def test_exact_identity_at_zero(device, dtype):
    x = torch.zeros(2, 3, dtype=dtype, device=device)
    q = rotvec_to_quat(x)
    R = rotvec_to_rotmat(x)
    assert torch.equal(q, torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=dtype, device=device))
    assert torch.equal(R, torch.eye(3, dtype=dtype, device=device).expand(2, 3, 3))


@pytest.mark.parametrize("shape", [(), (1,), (4,), (2, 3), (2, 1, 5)])
def test_batching_over_leading_dims(shape, device, dtype):
    x = random_rotvecs(*shape, seed=5, dtype=dtype, device=device)
    q = rotvec_to_quat(x)
    R = rotvec_to_rotmat(x)
    assert q.shape == (*shape, 4)
    assert R.shape == (*shape, 3, 3)
    assert quat_to_rotmat(q).shape == (*shape, 3, 3)
    assert dx_rotvec_to_quat(x).shape == (*shape, 4, 3)
    assert dq_quat_to_rotmat(q).shape == (*shape, 3, 3, 4)
    assert dx_rotvec_to_rotmat(x).shape == (*shape, 3, 3, 3)
    # batched results equal element-wise results
    flat = x.reshape(-1, 3)
    for i in range(flat.shape[0]):
        torch.testing.assert_close(R.reshape(-1, 3, 3)[i], rotvec_to_rotmat(flat[i]))
        torch.testing.assert_close(dx_rotvec_to_rotmat(x).reshape(-1, 3, 3, 3)[i], dx_rotvec_to_rotmat(flat[i]))


# ------------------------------------------------------ gradients at the origin
def test_autograd_gradient_finite_at_zero(device, dtype):
    x = torch.zeros(3, dtype=dtype, device=device, requires_grad=True)
    (gq,) = torch.autograd.grad(rotvec_to_quat(x).sum(), x)
    (gR,) = torch.autograd.grad(rotvec_to_rotmat(x).sum(), x)
    assert torch.isfinite(gq).all() and torch.isfinite(gR).all()
    # d(q0 + q1 + q2 + q3)/dx = d q0/dx + sum_l d q_l/dx = 0 + [1, 1, 1] at x = 0
    torch.testing.assert_close(gq, torch.ones(3, dtype=dtype, device=device))


def test_jacfwd_at_zero_is_analytic_limit():
    x = torch.zeros(3, dtype=F64)
    J = jacfwd(rotvec_to_quat)(x)
    assert torch.isfinite(J).all()
    expected = torch.cat([torch.zeros(1, 3, dtype=F64), torch.eye(3, dtype=F64)])  # dq0/dx = 0, dqv/dx = I
    torch.testing.assert_close(J, expected, atol=0, rtol=0)
    torch.testing.assert_close(dx_rotvec_to_quat(x), expected, atol=0, rtol=0)
    JR = jacfwd(rotvec_to_rotmat)(x)
    assert torch.isfinite(JR).all()
    torch.testing.assert_close(dx_rotvec_to_rotmat(x), JR, atol=1e-15, rtol=0)


def test_rotmat_derivative_at_zero_is_cross_product_generator():
    # R(x) = I + 2 [x]_x + O(|x|^2): dR/dx_s = 2 [e_s]_x
    J = dx_rotvec_to_rotmat(torch.zeros(3, dtype=F64))
    for s in range(3):
        e = torch.zeros(3, dtype=F64)
        e[s] = 1.0
        skew = torch.tensor([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]], dtype=F64)
        torch.testing.assert_close(J[..., s], 2 * skew, atol=0, rtol=0)


# ----------------------------------------------------------------- gradcheck
@pytest.mark.parametrize("point", list(POINTS))
@pytest.mark.parametrize("fn", [rotvec_to_quat, rotvec_to_rotmat], ids=["quat", "rotmat"])
def test_gradcheck(fn, point):
    x = POINTS[point].clone().requires_grad_(True)
    # below_threshold / above_threshold put |x| = 0.0999 / 0.1001, on either side of |x|^2 = 1e-2
    assert gradcheck(fn, (x,), eps=1e-7, atol=1e-6, rtol=1e-5)


def test_gradcheck_batched_random():
    x = random_rotvecs(4, 2, seed=6).requires_grad_(True)
    assert gradcheck(rotvec_to_rotmat, (x,), eps=1e-6, atol=1e-6)
    q = torch.randn(3, 4, dtype=F64, requires_grad=True)
    assert gradcheck(quat_to_rotmat, (q,), eps=1e-6, atol=1e-6)


# ------------------------------------------------- analytic derivatives = jacfwd
@pytest.mark.parametrize("point", list(POINTS))
def test_dx_rotvec_to_quat_equals_jacfwd(point):
    x = POINTS[point]
    torch.testing.assert_close(dx_rotvec_to_quat(x), jacfwd(rotvec_to_quat)(x), atol=1e-12, rtol=0)


@pytest.mark.parametrize("point", list(POINTS))
def test_dq_quat_to_rotmat_equals_jacfwd(point):
    q = rotvec_to_quat(POINTS[point])
    torch.testing.assert_close(dq_quat_to_rotmat(q), jacfwd(quat_to_rotmat)(q), atol=1e-12, rtol=0)


def test_dq_quat_to_rotmat_equals_jacfwd_off_unit_sphere():
    q = torch.tensor([0.3, -1.2, 0.7, 2.0], dtype=F64)
    torch.testing.assert_close(dq_quat_to_rotmat(q), jacfwd(quat_to_rotmat)(q), atol=1e-12, rtol=0)


@pytest.mark.parametrize("point", list(POINTS))
def test_dx_rotvec_to_rotmat_equals_jacfwd(point):
    x = POINTS[point]
    torch.testing.assert_close(dx_rotvec_to_rotmat(x), jacfwd(rotvec_to_rotmat)(x), atol=1e-12, rtol=0)


def test_analytic_derivatives_equal_jacfwd_batched():
    x = random_rotvecs(16, seed=7)
    torch.testing.assert_close(dx_rotvec_to_quat(x), vmap(jacfwd(rotvec_to_quat))(x), atol=1e-12, rtol=0)
    torch.testing.assert_close(dx_rotvec_to_rotmat(x), vmap(jacfwd(rotvec_to_rotmat))(x), atol=1e-12, rtol=0)


def test_analytic_derivatives_float32_match_float64():
    x = torch.stack([v for v in POINTS.values()])
    J64 = dx_rotvec_to_rotmat(x)
    J32 = dx_rotvec_to_rotmat(x.float())
    assert J32.dtype == torch.float32
    torch.testing.assert_close(J32.double(), J64, atol=1e-5, rtol=0)


# ------------------------------------------------ continuity across the threshold
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_continuous_across_series_threshold(seed):
    below = with_norm(THRESHOLD_NORM - 1e-9, seed=seed)
    above = with_norm(THRESHOLD_NORM + 1e-9, seed=seed)
    assert (below * below).sum() < 1e-2 < (above * above).sum()
    for fn in [rotvec_to_quat, rotvec_to_rotmat, dx_rotvec_to_quat, dx_rotvec_to_rotmat]:
        torch.testing.assert_close(fn(below), fn(above), atol=1e-8, rtol=0)
    for fn in [rotvec_to_quat, rotvec_to_rotmat]:
        torch.testing.assert_close(jacfwd(fn)(below), jacfwd(fn)(above), atol=1e-8, rtol=0)


def test_series_matches_closed_form_near_threshold():
    # just below the threshold the series is used; compare with the closed form of eq. (5) in float64
    x = with_norm(0.0999, seed=8)
    n = x.norm()
    expected = torch.cat([torch.cos(n)[None], torch.sin(n) / n * x])
    torch.testing.assert_close(rotvec_to_quat(x), expected, atol=1e-15, rtol=0)


# ----------------------------------------------------------------- shape errors
@pytest.mark.parametrize(
    "fn, shape, name",
    [
        (rotvec_to_quat, (4,), "rotation vector"),
        (rotvec_to_quat, (2, 2), "rotation vector"),
        (dx_rotvec_to_quat, (5, 4), "rotation vector"),
        (rotvec_to_rotmat, (3, 3, 3, 2), "rotation vector"),
        (dx_rotvec_to_rotmat, (2,), "rotation vector"),
        (quat_to_rotmat, (3,), "quaternion"),
        (quat_to_rotmat, (2, 3, 3), "quaternion"),
        (dq_quat_to_rotmat, (5,), "quaternion"),
    ],
)
def test_shape_errors(fn, shape, name):
    with pytest.raises(ShapeError, match=name):
        fn(torch.zeros(shape))


@pytest.mark.parametrize("norm", [0.0, 1e-4, THRESHOLD_NORM * 0.999, THRESHOLD_NORM * 1.001, 0.7, 2.5])
def test_rotmat_with_rates_equals_rotmat_and_its_derivative(norm):
    from torchconic.rotations import rotvec_to_rotmat_with_rates

    x = with_norm(norm, seed=3)
    R, rates = rotvec_to_rotmat_with_rates(x)
    torch.testing.assert_close(R, rotvec_to_rotmat(x), atol=1e-14, rtol=0)
    dR = dx_rotvec_to_rotmat(x)  # (3, 3, 3): d R / d x_a in the last index
    for a in range(3):
        w = rates[:, a]
        skew = torch.tensor([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], dtype=F64)
        torch.testing.assert_close(dR[..., a], skew @ R, atol=1e-13, rtol=0)  # dR/dx_a = [w_a]_x R


def test_rotmat_with_rates_batched_and_float32():
    from torchconic.rotations import rotvec_to_rotmat_with_rates

    x = random_rotvecs(4, 5, seed=7)
    R64, w64 = rotvec_to_rotmat_with_rates(x)
    R32, w32 = rotvec_to_rotmat_with_rates(x.float())
    assert R64.shape == w64.shape == (4, 5, 3, 3) and R32.dtype == torch.float32
    torch.testing.assert_close(R32.double(), R64, atol=1e-6, rtol=0)
    torch.testing.assert_close(w32.double(), w64, atol=1e-5, rtol=0)
