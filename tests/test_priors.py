import math

import pytest
import torch

import torchconic as tc
from torchconic.errors import TorchconicError
from torchconic.priors import Interpenetration, PenalizedModel, TemporalPrior, part_of_bones
from torchconic.solvers import fit

F64 = torch.float64


@pytest.fixture(scope="module")
def hand():
    return tc.HandModel.default()


@pytest.fixture(scope="module")
def prior(hand):
    return Interpenetration(hand, weight=2.0)


def _crossed(hand, batch=1):
    """States where fingers pass through each other: the index bent sideways, the thumb into the curled middle."""
    x = hand.rest_state(batch, dtype=F64)
    names = hand.dof_names
    x[:, names.index("proximal_index.rz")] = -0.6  # beyond its limit on purpose: a penetrating pose
    x[:, names.index("proximal_index.rx")] = 0.3
    x[:, names.index("proximal_thumb.rx")] = 0.6
    x[:, names.index("intermediate_thumb.rx")] = 0.6
    x[:, names.index("proximal_thumb.rz")] = 0.3  # the thumb into the curled middle finger
    x[:, names.index("proximal_middle.rx")] = 0.8
    x[:, names.index("intermediate_middle.rx")] = 0.8
    x[:, names.index("distal_middle.rx")] = 0.6
    return x


def test_parts_are_fingers_and_the_palm(hand):
    parts = part_of_bones(hand)
    names = hand.bone_names
    assert parts[0] == -1 and parts[names.index("carpal_index")] == -1
    index = names.index("proximal_index")
    assert parts[names.index("distal_index")] == index == parts[index]
    assert len({p for p in parts if p >= 0}) == 5


def test_the_rest_pose_costs_nothing_and_a_crossed_finger_does(hand, prior):
    assert prior.cost(hand.rest_state(1, dtype=F64)).item() == 0.0
    assert prior.cost(_crossed(hand)).item() > 1.0


def test_jacobian_matches_autograd_and_finite_differences(hand, prior):
    torch.manual_seed(0)
    x = _crossed(hand) + 0.02 * torch.rand(1, hand.num_dof, dtype=F64)
    p, jac = prior.residuals_and_jacobian(x)
    assert (p > 0).sum() >= 3  # several active pairs, so the test can fail
    auto = torch.func.jacfwd(lambda s: prior.residuals(s[None])[0])(x[0])
    torch.testing.assert_close(jac[0], auto, rtol=0, atol=1e-10)
    # Central differences on pairs well inside their active (or inactive) side: the hinge is
    # smooth there. Truncation O(h^2) of mm-scale curvature plus rounding eps |p| / h: << 1e-6.
    h = 1e-6
    steps = torch.eye(hand.num_dof, dtype=F64) * h
    fd = (prior.residuals(x + steps) - prior.residuals(x - steps)).T / (2 * h)  # (P, D)
    clear = (p[0] > 1e-3) | (prior._overlap(prior._centres(x))[0] - prior.allowed < -1e-3)
    torch.testing.assert_close(jac[0][clear], fd[clear], rtol=0, atol=1e-6)


def test_normal_equations_are_those_of_the_residuals(hand, prior):
    x = torch.cat([_crossed(hand), hand.rest_state(1, dtype=F64)])
    p, jac = prior.residuals_and_jacobian(x)
    JtJ, Jtr, cost = prior.normal_equations(x)
    torch.testing.assert_close(JtJ, jac.transpose(-1, -2) @ jac)
    torch.testing.assert_close(Jtr, -(jac.transpose(-1, -2) @ p[..., None])[..., 0])
    torch.testing.assert_close(cost, p.square().sum(-1))
    assert cost[1] == 0 and JtJ[1].abs().max() == 0


def test_a_fit_of_the_prior_alone_removes_the_overlap(hand, prior):
    class Zero:  # a data term that sees nothing: only the prior moves the state
        def cost(self, x, target):
            return torch.zeros(x.shape[0], dtype=x.dtype)

        def normal_equations(self, x, target):
            n = x.shape[1]
            return (torch.zeros(x.shape[0], n, n, dtype=x.dtype), torch.zeros_like(x),
                    torch.zeros(x.shape[0], dtype=x.dtype))

    x = _crossed(hand)
    result = fit(PenalizedModel(Zero(), prior), None, x, method="lm", max_iters=50)
    assert prior.cost(x).item() > 1.0
    assert prior.cost(result.state).item() < 1e-3 * prior.cost(x).item()


def test_penalized_model_adds_costs_and_equations(hand, prior):
    cameras = tc.Cameras.around(distance=450.0, num_cameras=2, image_size=(30, 40))
    renderer = tc.SilhouetteRenderer(hand, cameras.to(dtype=F64))
    x = _crossed(hand)
    target = torch.zeros(1, 2, 30, 40, dtype=F64)
    model = PenalizedModel(renderer, prior)
    assert model.hand is hand
    torch.testing.assert_close(model.cost(x, target), renderer.cost(x, target) + prior.cost(x))
    A, g, c = model.normal_equations(x, target)
    A0, g0, c0 = renderer.normal_equations(x, target)
    A1, g1, c1 = prior.normal_equations(x)
    torch.testing.assert_close(A, A0 + A1)
    torch.testing.assert_close(g, g0 + g1)
    torch.testing.assert_close(c, c0 + c1)


def test_temporal_prior_pulls_towards_the_prediction():
    prediction = torch.tensor([[1.0, -2.0, 0.5]], dtype=F64)
    weights = torch.tensor([1.0, 3.0, 0.0], dtype=F64)
    prior = TemporalPrior(prediction, weights)
    x = torch.zeros(4, 3, dtype=F64)
    A, g, c = prior.normal_equations(x)
    jac = torch.diag(weights).expand(4, 3, 3)
    p = prior.residuals(x)
    torch.testing.assert_close(A, jac.transpose(-1, -2) @ jac)
    torch.testing.assert_close(g, -(jac.transpose(-1, -2) @ p[..., None])[..., 0])
    torch.testing.assert_close(c, torch.full((4,), 1.0 + 36.0, dtype=F64))
    # A Gauss-Newton step lands on the prediction where the weight is not 0 (solved on those entries:
    # least squares on the whole singular system failed once in six full-suite runs, a rank decision).
    step = torch.linalg.solve(A[0, :2, :2], g[0, :2])
    torch.testing.assert_close(step, prediction[0, :2])


def test_bad_weights_are_refused(hand):
    with pytest.raises(TorchconicError, match="weight"):
        Interpenetration(hand, weight=-1.0)
    with pytest.raises(TorchconicError, match="weight"):
        Interpenetration(hand, weight=math.nan)
    with pytest.raises(TorchconicError, match="prior"):
        PenalizedModel(object(), object())
