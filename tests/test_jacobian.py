"""Analytic Jacobian (eqs 21-39) vs torch.func.jacfwd vs central finite differences, and normal equations."""
import pytest
import torch

import torchconic as tc
from torchconic.cameras import demo_cameras

pytestmark = pytest.mark.usefixtures("backend")  # every test on the torch path and on the C kernel

H, W = 36, 48
DTYPE = torch.float64


@pytest.fixture(scope="module")
def hand():
    return tc.HandModel.default()


@pytest.fixture(scope="module")
def cams():
    return demo_cameras(2, (H, W), distance=420.0).to(dtype=DTYPE)


def _poses(hand, kind):
    gen = torch.Generator().manual_seed(11)
    x = hand.rest_state(2, dtype=DTYPE)
    if kind == "random":
        x[:, 3:] += 0.25 * torch.randn(2, 23, generator=gen, dtype=DTYPE)
        x[:, :3] += 5 * torch.randn(2, 3, generator=gen, dtype=DTYPE)
    elif kind == "overlapping":  # fingers flexed and adducted onto each other and over the palm
        x[:, 3:] += 0.05 * torch.randn(2, 23, generator=gen, dtype=DTYPE)
        flex = [i for i, n in enumerate(hand.dof_names) if n.endswith(".rx") and "wrist" not in n]
        x[:, flex] += 0.5
    return x


def _winners(renderer, x):
    """Per pixel: index of the winning conic (eq. 23), -1 outside every conic. (B, C, H, W)."""
    conics = renderer.conics(x)
    u = torch.arange(W, dtype=DTYPE)
    v = torch.arange(H, dtype=DTYPE)[:, None]
    du = u - conics.center[..., 0, None, None]
    dv = v - conics.center[..., 1, None, None]
    A = conics.precision[..., None, None, :, :]
    s = 1 - (A[..., 0, 0] * du * du + 2 * A[..., 0, 1] * du * dv + A[..., 1, 1] * dv * dv)
    s = torch.where(conics.valid[..., None, None], s, torch.full_like(s, -1.0))
    best, idx = s.max(dim=2)
    return torch.where(best > 0, idx, torch.full_like(idx, -1))


def _finite_differences(renderer, x, h=1e-6):
    """Central differences (B, P, D) and a mask of entries whose pixel keeps its winner within +-h.

    A pixel whose winning conic changes (or that crosses a contour) between x - h e_k and x + h e_k
    has no derivative there (the hard field is not differentiable across contours), so it is
    excluded for parameter k.
    """
    B, D = x.shape
    cols, keep = [], []
    base = _winners(renderer, x)
    with torch.no_grad():
        for k in range(D):
            e = torch.zeros_like(x)
            e[:, k] = h
            plus, minus = renderer(x + e), renderer(x - e)
            cols.append(((plus - minus) / (2 * h)).reshape(B, -1))
            same = (_winners(renderer, x + e) == base) & (_winners(renderer, x - e) == base)
            keep.append(same.reshape(B, -1))
    return torch.stack(cols, -1), torch.stack(keep, -1)


@pytest.mark.parametrize("kind", ["rest", "random", "overlapping"])
@pytest.mark.parametrize("tau", [0.0, 0.05])
def test_analytic_equals_jacfwd_and_finite_differences(hand, cams, kind, tau):
    renderer = tc.SilhouetteRenderer(hand, cams, tau=tau)
    x = _poses(hand, kind)
    J = renderer.jacobian(x)
    assert J.shape == (2, 2 * H * W, 26)
    J_fwd = renderer.jacobian(x, method="jacfwd")
    scale = J.abs().max()
    assert scale > 1
    assert (J - J_fwd).abs().max() / scale < 1e-10
    J_fd, keep = _finite_differences(renderer, x)
    assert keep.float().mean() > 0.99  # only a thin set of contour pixels is excluded
    err = ((J - J_fd).abs() * keep).max() / J_fd.abs().max()
    assert err < 1e-6


def test_dense_reference_renderer_agrees(hand, cams):
    x = _poses(hand, "overlapping")
    fast = tc.SilhouetteRenderer(hand, cams, tau=0.05)
    dense = tc.SilhouetteRenderer(hand, cams, tau=0.05, method="dense")
    J_ref = torch.func.jacfwd(dense)(x).reshape(2, -1, 2, 26).diagonal(dim1=0, dim2=2).permute(2, 0, 1)
    assert (fast.jacobian(x) - J_ref).abs().max() / J_ref.abs().max() < 1e-10


@pytest.mark.parametrize("tau,edge,sat", [(0.0, 0.0, 1.0), (0.05, 0.0, 1.0), (0.0, 0.3, 1.0), (0.0, 0.0, 0.5)])
def test_normal_equations_equal_dense_products(hand, cams, tau, edge, sat):
    renderer = tc.SilhouetteRenderer(hand, cams, tau=tau, edge_width=edge, saturation=sat)
    x = _poses(hand, "overlapping")
    target = (renderer(_poses(hand, "random")) > 0.2).to(DTYPE)
    JtJ, Jtr, cost = renderer.normal_equations(x, target)
    J = renderer.jacobian(x)
    r = (target - renderer(x)).reshape(2, -1)
    assert torch.allclose(JtJ, J.transpose(1, 2) @ J, rtol=1e-10, atol=1e-10 * JtJ.abs().max().item())
    assert torch.allclose(Jtr, (J.transpose(1, 2) @ r[..., None])[..., 0], rtol=1e-10, atol=1e-9)
    assert torch.allclose(cost, (r * r).sum(-1))
    assert torch.allclose(renderer.cost(x, target), cost)


@pytest.mark.parametrize("tau,edge", [(0.0, 0.0), (0.05, 0.0), (0.0, 0.3)])
def test_undecided_pixels_add_nothing_to_the_normal_equations(hand, cams, tau, edge):
    """undecided: the pixels whose target is 1/2 leave the data term: the normal equations and the cost
    are the dense products over the other pixels' rows (and without undecided, 1/2 is data)."""
    renderer = tc.SilhouetteRenderer(hand, cams, tau=tau, edge_width=edge, undecided=0.5)
    x = _poses(hand, "overlapping")
    target = (renderer(_poses(hand, "random")) > 0.2).to(DTYPE)
    model = renderer(x)
    target[..., ::3] = torch.where(target[..., ::3] > 0, 0.5, 0.0)  # a band on every third column
    target[(model > 0) & (model < 1)] = 0.5  # and on some of the model's own edge
    decided = (target != 0.5).reshape(2, -1)
    assert (~decided).sum() > 50 and ((model.reshape(2, -1) > 0) & ~decided).sum() > 20  # not vacuous
    JtJ, Jtr, cost = renderer.normal_equations(x, target)
    J = renderer.jacobian(x) * decided[..., None]
    r = (target - model).reshape(2, -1) * decided
    assert torch.allclose(JtJ, J.transpose(1, 2) @ J, rtol=1e-10, atol=1e-10 * JtJ.abs().max().item())
    assert torch.allclose(Jtr, (J.transpose(1, 2) @ r[..., None])[..., 0], rtol=1e-10, atol=1e-9)
    assert torch.allclose(cost, (r * r).sum(-1)) and torch.allclose(renderer.cost(x, target), cost)
    counted = tc.SilhouetteRenderer(hand, cams, tau=tau, edge_width=edge)
    assert (counted.cost(x, target) > cost).all() and counted.undecided is None and renderer.undecided == 0.5


@pytest.mark.parametrize("tau", [0.0, 0.05])
def test_twist_reduced_normal_equations_equal_per_conic_ones(hand, cams, tau):
    from torchconic import jacobian as _jac

    renderer = tc.SilhouetteRenderer(hand, cams, tau=tau)
    x = _poses(hand, "random")
    target = (renderer(_poses(hand, "overlapping")) > 0.1).to(DTYPE)
    twist = renderer.linearize(x)
    assert twist.directions is not None and twist.direction_tangents.shape[1:] == (6, 5)
    paper = renderer.linearize(x, chain="paper")
    assert paper.directions is None
    for fast, ref in zip(_jac.normal_equations(twist, target, renderer.settings), _jac.normal_equations(paper, target, renderer.settings)):
        assert torch.allclose(fast, ref, rtol=1e-10, atol=1e-10 * ref.abs().max().item())


def test_autograd_and_jacfwd_use_the_analytic_derivative(hand, cams):
    x = _poses(hand, "random")
    renderer = tc.SilhouetteRenderer(hand, cams)
    g = torch.randn(2, 2, H, W, dtype=DTYPE, generator=torch.Generator().manual_seed(3))
    xr = x.clone().requires_grad_()
    out = renderer(xr)
    # the analytic derivative: the torch path's, or on the CPU the kernel's own VJP (issue 15)
    assert out.grad_fn is not None and type(out.grad_fn).__name__ in ("_AnalyticRenderBackward", "_KernelRenderBackward")
    (grad,) = torch.autograd.grad((out * g).sum(), xr)
    J = renderer.jacobian(x)
    assert torch.allclose(grad, (J.transpose(1, 2) @ g.reshape(2, -1, 1))[..., 0], atol=1e-9)
    J_fwd = torch.func.jacfwd(renderer)(x).reshape(2, -1, 2, 26).diagonal(dim1=0, dim2=2).permute(2, 0, 1)
    assert torch.allclose(J_fwd, J, atol=1e-10 * J.abs().max().item())


def test_gradcheck_custom_function_soft_mode(hand):
    cams = tc.Cameras.look_at(torch.tensor([[0.0, 10.0, 260.0]]), torch.tensor([0.0, 10.0, 0.0]), up=(0, 1, 0),
                              image_size=(10, 8), fov_deg=30).to(dtype=DTYPE)
    renderer = tc.SilhouetteRenderer(hand, cams, tau=0.1)
    x = _poses(hand, "overlapping")[:1].requires_grad_()
    assert (renderer(x) > 0).float().mean() > 0.3
    assert torch.autograd.gradcheck(renderer, (x,))
    assert torch.autograd.gradcheck(renderer, (x,), check_forward_ad=True, check_backward_ad=False,
                                    check_undefined_grad=False, check_batched_grad=False)


def test_gradcheck_dual_quadrics_soft_mode(hand):
    cams = tc.Cameras.look_at(torch.tensor([[0.0, 0.0, 200.0]]), torch.zeros(3), up=(0, 1, 0),
                              image_size=(9, 11), fov_deg=40).to(dtype=DTYPE)
    Q = tc.ellipsoid_dual_quadric(torch.tensor([[[0.0, 0.0, 0.0], [12.0, 5.0, 0.0]]], dtype=DTYPE),
                                  torch.tensor([[[30.0, 20.0, 15.0], [18.0, 25.0, 10.0]]], dtype=DTYPE),
                                  torch.eye(3, dtype=DTYPE).expand(1, 2, 3, 3))
    M = (0.5 * Q).requires_grad_()

    def f(m):
        return tc.render_dual_quadrics(m + m.transpose(-1, -2), cams, tau=0.1)

    assert torch.autograd.gradcheck(f, (M,))


def test_invisible_parameters_give_zero_rows(hand, cams):
    # A camera set that sees nothing: J = 0, JtJ = 0, and no NaN anywhere.
    away = tc.Cameras.look_at(torch.tensor([[0.0, 0.0, 500.0]]), torch.tensor([0.0, 0.0, 1000.0]), up=(0, 1, 0),
                              image_size=(H, W)).to(dtype=DTYPE)
    renderer = tc.SilhouetteRenderer(hand, away)
    x = _poses(hand, "rest")
    JtJ, Jtr, cost = renderer.normal_equations(x, torch.zeros(2, 1, H, W, dtype=DTYPE))
    assert (JtJ == 0).all() and (Jtr == 0).all() and (cost == 0).all()


def test_jacobian_bad_method(hand, cams):
    with pytest.raises(ValueError, match="method"):
        tc.SilhouetteRenderer(hand, cams).jacobian(_poses(hand, "rest"), method="numeric")


@pytest.mark.parametrize("kind", ["rest", "random", "overlapping"])
def test_twist_chain_equals_paper_chain(hand, cams, kind):
    renderer = tc.SilhouetteRenderer(hand, cams)
    x = _poses(hand, kind)
    fast, paper = renderer.linearize(x), renderer.linearize(x, chain="paper")
    assert (fast.image - paper.image).abs().max() < 1e-10
    assert (fast.tangents - paper.tangents).abs().max() < 1e-11 * paper.tangents.abs().max()
    with pytest.raises(ValueError, match="chain"):
        renderer.linearize(x, chain="euler")
