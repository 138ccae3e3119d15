"""End-to-end: batched LM recovers simulated hand poses (paper section 5, simulated data).

Trials: true poses with every rotation parameter uniform in [-0.3, 0.3] (half-angle
convention, so up to +-34 degrees per axis) and the root within +-10 mm of the rest
position; starts perturbed by up to 4 degrees of rotation angle per rotation parameter
(|dx| <= 2 degrees, the angle being 2|x|) and 4 mm per position coordinate: about one
frame of motion at 25 frames/s. Fitting is staged: the 6 root parameters first, then all 26.
"""

import pytest
import torch

import torchconic as tc
from torchconic.app.synth import demo_cameras, recovery_trials

DTYPE = torch.float64


@pytest.fixture(scope="module")
def hand():
    return tc.HandModel.default()


def _fit(hand, renderer, target, init):
    return tc.fit_staged(renderer, target, init, [(hand.root_mask(), 10), (None, 40)], method="lm")


def _joint_errors(hand, state, truth):
    return (hand.joints(state) - hand.joints(truth)).norm(dim=-1)  # (B, J) mm


def test_recovers_model_renders_with_two_cameras(hand):
    cams = demo_cameras(2, (120, 160)).to(dtype=DTYPE)
    renderer = tc.SilhouetteRenderer(hand, cams)
    truth, init = recovery_trials(hand, 50, seed=0)
    with torch.no_grad():
        target = renderer(truth)
    result = _fit(hand, renderer, target, init)
    worst = _joint_errors(hand, result.state, truth).amax(-1)
    rate = (worst < 0.5).double().mean().item()
    assert rate >= 0.9, f"only {rate:.0%} of trials recovered every joint within 0.5 mm"
    assert torch.isfinite(result.state).all()


@pytest.mark.parametrize("saturation,mean_mm,max_mm", [(1.0, 1.5, 8.0), (0.5, 0.9, 5.0)])
def test_binary_targets_with_six_cameras(hand, saturation, mean_mm, max_mm):
    """Binary silhouettes: the field cannot match them, so the optimum is biased.

    Measured (20 trials, seed 1, 6 cameras 160x120, float64): the paper's profile gives a mean
    joint error of 1.19 mm and a max of 5.2 mm; the flat-top profile (saturation 0.5) 0.71 mm
    and 2.9 mm. The bounds leave a margin for rounding differences across machines.
    """
    cams = demo_cameras(6, (120, 160)).to(dtype=DTYPE)
    truth, init = recovery_trials(hand, 20, seed=1)
    with torch.no_grad():
        target = (tc.SilhouetteRenderer(hand, cams)(truth) > 0).to(DTYPE)
    renderer = tc.SilhouetteRenderer(hand, cams, saturation=saturation)
    err = _joint_errors(hand, _fit(hand, renderer, target, init).state, truth)
    assert err.mean() < mean_mm and err.max() < max_mm, (err.mean().item(), err.max().item())
