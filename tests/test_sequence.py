"""The whole-sequence refinement (torchconic.sequence): its linear algebra, its minimiser, and on renders."""
import pytest
import torch

import torchconic as tc
from torchconic.cameras import demo_cameras
from torchconic.errors import TorchconicError
from torchconic.sequence import (default_weights, fit_sequence, prior_cost, second_difference_gram, solve_banded,
                                 solve_dense)

D = 5


class Quadratic:
    """A model whose frame t costs ``|A_t x_t - b_t|^2`` (target = b): exact normal equations."""

    def __init__(self, A):
        self.A = A  # (F, M, D)

    def normal_equations(self, x, target):
        r = target - (self.A @ x[..., None])[..., 0]
        At = self.A.transpose(1, 2)
        return At @ self.A, (At @ r[..., None])[..., 0], r.square().sum(-1)


def _second_differences(n):
    Dm = torch.zeros(n - 2, n, dtype=torch.float64)
    for i in range(n - 2):
        Dm[i, i:i + 3] = torch.tensor([1.0, -2.0, 1.0], dtype=torch.float64)
    return Dm


@pytest.mark.parametrize("frames", [3, 4, 9])
@pytest.mark.parametrize("fixed", [0, 1, 2])
def test_gram_and_prior_cost_are_the_second_differences(frames, fixed):
    n = frames + fixed
    Dm = _second_differences(n)
    assert torch.equal(second_difference_gram(frames, fixed), Dm.T @ Dm)
    X = torch.randn(n, D, dtype=torch.float64, generator=torch.Generator().manual_seed(n))
    w = torch.rand(D, dtype=torch.float64) + 0.5
    assert float(prior_cost(X, w, 3.0)) == pytest.approx(float(9.0 * ((Dm @ X) * w).square().sum()), rel=1e-12)


def test_short_windows_have_no_prior():
    assert torch.equal(second_difference_gram(2), torch.zeros(2, 2, dtype=torch.float64))
    assert float(prior_cost(torch.ones(2, D, dtype=torch.float64), torch.ones(D, dtype=torch.float64), 5.0)) == 0


@pytest.mark.parametrize("frames", [1, 2, 3, 6, 20])
@pytest.mark.parametrize("fixed", [0, 1, 2])
def test_banded_solve_matches_the_dense_reference(frames, fixed):
    g = torch.Generator().manual_seed(frames * 3 + fixed)
    J = torch.randn(frames, D, D + 2, dtype=torch.float64, generator=g)
    blocks = J @ J.transpose(1, 2)
    blocks[:, 0, :] = blocks[:, :, 0] = 0  # an entry no frame sees: only the prior and damping reach it
    w = default_weights(D)
    rhs = torch.randn(frames, D, dtype=torch.float64, generator=g)
    gram = second_difference_gram(frames, fixed)[fixed:, fixed:]
    for damping in (1e-3, 1.0):
        dense = solve_dense(blocks, gram, w, 30.0, rhs, damping)
        banded = solve_banded(blocks, gram, w, 30.0, rhs, damping)
        # Both solve one SPD system in float64; its condition number here is below 1e10.
        assert torch.allclose(banded, dense, rtol=1e-6, atol=1e-6 * float(dense.abs().max()))


def _joint_minimiser(A, b, s, w, fixed, after):
    """The exact minimiser of sum |A_t x_t - b_t|^2 + s^2 |W Dm [fixed; X; after]|^2 (a dense linear solve)."""
    F, K, L = A.shape[0], fixed.shape[0], after.shape[0]
    Dm = _second_differences(K + F + L)
    P = s * torch.kron(Dm, torch.diag(w))  # (.., (K + F + L) D)
    G = P.T @ P
    free = slice(K * D, (K + F) * D)
    held = torch.cat([fixed, after]).reshape(-1)
    coupling = torch.cat([G[free, :K * D], G[free, (K + F) * D:]], 1)
    H = torch.block_diag(*(A.transpose(1, 2) @ A)) + G[free, free]
    g = (A.transpose(1, 2) @ b[..., None])[..., 0].reshape(-1) - coupling @ held
    return torch.linalg.solve(H, g).reshape(F, D)


@pytest.mark.parametrize("fixed, after", [(0, 0), (2, 0), (0, 1), (1, 2)])
@pytest.mark.parametrize("solver", ["banded", "dense"])
def test_fit_sequence_reaches_the_joint_minimiser(fixed, after, solver):
    g = torch.Generator().manual_seed(7)
    F = 8
    A = torch.randn(F, 3, D, dtype=torch.float64, generator=g)  # 3 rows: no frame alone pins its 5 entries
    b = torch.randn(F, 3, dtype=torch.float64, generator=g)
    before = torch.randn(fixed, D, dtype=torch.float64, generator=g)
    later = torch.randn(after, D, dtype=torch.float64, generator=g)
    w = default_weights(D)
    expected = _joint_minimiser(A, b, 2.0, w, before, later)
    result = fit_sequence(Quadratic(A), b, torch.zeros(F, D, dtype=torch.float64), 2.0, w, fixed=before,
                          after=later, iterations=50, ftol=1e-15, solver=solver)
    # A quadratic: LM's damped steps converge geometrically onto the linear solve's answer.
    assert torch.allclose(result.state, expected, atol=1e-7)
    assert result.converged and result.iterations < 50
    energy = result.cost.sum() + result.prior
    assert result.energy == pytest.approx(float(energy), rel=1e-12)  # SequenceFit.energy: the same sum
    assert float(energy) <= float(Quadratic(A).normal_equations(expected, b)[2].sum()
                                  + prior_cost(torch.cat([before, expected, later]), w, 2.0)) * (1 + 1e-9)


def test_an_entry_no_frame_sees_runs_straight_between_the_frames_that_pin_it():
    F = 9
    A = torch.eye(D, dtype=torch.float64).expand(F, D, D).clone() * 10.0
    A[2:7, :, 4] = 0  # entry 4 hidden on frames 2-6
    truth = torch.zeros(F, D, dtype=torch.float64)
    truth[:, 4] = torch.linspace(0.0, 0.8, F, dtype=torch.float64)  # a steady turn
    b = (A @ truth[..., None])[..., 0]
    init = truth.clone()
    init[2:7, 4] = truth[1, 4]  # the frame-by-frame fit: held at its last seen value
    result = fit_sequence(Quadratic(A), b, init, 10.0, iterations=30, ftol=1e-15)
    assert torch.allclose(result.state[:, 4], truth[:, 4], atol=1e-3)  # 0.06 rad per frame: found to 1e-3


def test_a_step_that_moves_no_frame_ends_the_fit_converged():
    """``settle``: frames whose step is below it keep their poses; once no frame moves, the fit ends
    there, converged (LM would only reject the unchanged trial and damp further), its poses the
    last accepted ones; with a settle no step reaches, the start itself."""
    g = torch.Generator().manual_seed(3)
    F = 6
    A = torch.randn(F, 3, D, dtype=torch.float64, generator=g)
    b = torch.randn(F, 3, dtype=torch.float64, generator=g)
    targets = torch.cat([b, torch.arange(F, dtype=torch.float64)[:, None]], 1)  # each frame's index last

    class Indexed(Quadratic):
        """Quadratic for any run of frames: a target's last entry names its frame."""

        def normal_equations(self, x, target):
            return Quadratic(self.A[target[:, -1].long()]).normal_equations(x, target[:, :-1])

    start = torch.zeros(F, D, dtype=torch.float64)
    still = fit_sequence(Indexed(A), targets, start, 2.0, iterations=30, settle=1e9, ftol=0.0)
    assert still.iterations == 1 and still.converged and torch.equal(still.state, start)
    plain = fit_sequence(Indexed(A), targets, start, 2.0, iterations=30, ftol=0.0)
    settled = fit_sequence(Indexed(A), targets, start, 2.0, iterations=30, settle=1e-6, ftol=0.0)
    assert settled.converged and settled.iterations < 30
    # Stopped once every weighted step is below 1e-6 (a root position's below 5e-5 mm), near the minimum.
    assert torch.allclose(settled.state, plain.state, atol=1e-3)


@pytest.mark.parametrize("solver", ["banded", "dense"])
def test_a_system_that_is_not_positive_definite_is_a_rejected_step(solver):
    """A frame's ``J^T J`` slightly indefinite on an entry nothing pins (float32 rounding): the solves
    give None, and LM damps more, as after a rejected step, instead of failing; two frames have no
    prior. At the first damping the entry's floor (1e-3 of 1e-6 of the largest diagonal) is below the
    dent; once damped four times more it is above it, and LM goes on to the data's minimiser."""
    g = torch.Generator().manual_seed(5)
    F = 2
    A = torch.randn(F, 8, D, dtype=torch.float64, generator=g)
    A[:, :, -1] = 0.0  # the last entry: no frame sees it
    b = torch.randn(F, 8, dtype=torch.float64, generator=g)

    class Dented(Quadratic):
        def normal_equations(self, x, target):
            JtJ, Jtr, cost = super().normal_equations(x, target)
            JtJ = JtJ.clone()
            JtJ[:, -1, -1] = -2e-9 * JtJ.diagonal(dim1=-2, dim2=-1).amax()
            return JtJ, Jtr, cost

    model = Dented(A)
    JtJ = model.normal_equations(torch.zeros(F, D, dtype=torch.float64), b)[0]
    solve = solve_banded if solver == "banded" else solve_dense
    gram = second_difference_gram(F)
    rhs = torch.ones(F, D, dtype=torch.float64)
    assert solve(JtJ, gram, default_weights(D), 1.0, rhs, 1e-3) is None
    assert solve(JtJ, gram, default_weights(D), 1.0, rhs, 4e-3) is not None
    result = fit_sequence(model, b, torch.zeros(F, D, dtype=torch.float64), 1.0, iterations=40, ftol=1e-15,
                          solver=solver)
    expected = torch.linalg.lstsq(A[:, :, :-1], b[..., None]).solution[..., 0]  # the seen entries
    assert torch.allclose(result.state[:, :-1], expected, atol=1e-6)
    assert torch.equal(result.state[:, -1], torch.zeros(F, dtype=torch.float64))


def test_fit_sequence_keeps_the_bounds():
    F = 5
    A = torch.eye(D, dtype=torch.float64).expand(F, D, D).clone()
    b = torch.full((F, D), 2.0, dtype=torch.float64)
    upper = torch.ones(D, dtype=torch.float64)
    result = fit_sequence(Quadratic(A), b, torch.zeros(F, D, dtype=torch.float64), 1.0, upper=upper,
                          lower=-upper, iterations=20)
    assert float(result.state.max()) <= 1.0 and torch.allclose(result.state, torch.ones(F, D, dtype=torch.float64))


def test_fit_sequence_refuses_bad_input():
    A = torch.eye(D, dtype=torch.float64).expand(3, D, D).clone()
    model, b, x = Quadratic(A), torch.zeros(3, D, dtype=torch.float64), torch.zeros(3, D, dtype=torch.float64)
    with pytest.raises(TorchconicError, match="smoothness must be > 0"):
        fit_sequence(model, b, x, 0.0)
    with pytest.raises(TorchconicError, match=r"expected init \(F, D\)"):
        fit_sequence(model, b[:2], x, 1.0)
    with pytest.raises(TorchconicError, match="solver must be"):
        fit_sequence(model, b, x, 1.0, solver="sparse")
    with pytest.raises(TorchconicError, match="fixed must be"):
        fit_sequence(model, b, x, 1.0, fixed=torch.zeros(3, D, dtype=torch.float64))
    with pytest.raises(TorchconicError, match="after must be"):
        fit_sequence(model, b, x, 1.0, after=torch.zeros(1, D + 1, dtype=torch.float64))


def test_fit_sequence_on_renders_lowers_the_energy_and_the_error():
    hand = tc.HandModel.default()
    cams = demo_cameras(2, (60, 80))
    truth = hand.rest_state(4, dtype=torch.float64)
    truth[:, 3] = torch.linspace(0.0, 0.15, 4, dtype=torch.float64)  # the root turns steadily
    renderer = tc.SilhouetteRenderer(hand, cams, saturation=0.2)
    with torch.no_grad():
        targets = (tc.SilhouetteRenderer(hand, cams)(truth) > 0).double()
    init = truth.clone()
    init[1:3, 3] += 0.05  # two frames off the steady turn
    before = float(renderer.cost(init, targets).sum()) + float(prior_cost(init, default_weights(26), 30.0))
    result = fit_sequence(renderer, targets, init, 30.0, iterations=10)
    after = float(result.cost.sum()) + result.prior
    assert after < before
    assert float((result.state[1:3, 3] - truth[1:3, 3]).abs().max()) < 0.025  # half the frames' offset
