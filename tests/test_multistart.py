"""Tests for torchconic.multistart: the hypothesis search around the LM fit."""
import dataclasses

import pytest
import torch

import torchconic as tc
from torchconic.app.synth import recovery_trials
from torchconic.cameras import demo_cameras
from torchconic.errors import TorchconicError
from torchconic.multistart import (MultistartResult, StartSpread, _flexion, finger_groups, finger_levels,
                                   fit_multistart, make_starts, sweep_fingers)
from torchconic.solvers import FitResult

D = torch.float64


@pytest.fixture(scope="module")
def hand():
    return tc.HandModel.default()


@pytest.fixture(scope="module")
def renderer(hand):
    return tc.SilhouetteRenderer(hand, demo_cameras(3, (60, 80)).to(dtype=D))


@pytest.fixture(scope="module")
def wide(hand, renderer):
    """12 seeded problems at 10 deg / 10 mm start errors (the wide basin setting), small images."""
    truth, init = recovery_trials(hand, 12, 5, 10.0, 10.0)
    with torch.no_grad():
        target = renderer(truth)
    return truth, init, target


def staged(hand, renderer, target, init):
    return tc.fit_staged(renderer, target, init, [(hand.root_mask(), 10), (None, 40)])


def worst_joint(hand, state, truth):
    return (hand.joints(state) - hand.joints(truth)).norm(dim=-1).amax(-1)


def test_recovers_problems_plain_lm_loses(hand, renderer, wide):
    truth, init, target = wide
    single = staged(hand, renderer, target, init)
    multi = fit_multistart(renderer, target, init, hypotheses=32, keep=4, seed=0)
    single_ok = worst_joint(hand, single.state, truth) < 0.5
    multi_ok = worst_joint(hand, multi.state, truth) < 0.5
    # Measured (80x60 images, the anatomical hand): staged LM from the init 4 of 12, the search 8 of 12;
    # the rest keep a finger or the thumb's last phalanx folded the wrong way.
    assert single_ok.double().mean() <= 0.5
    assert multi_ok.sum() >= single_ok.sum() + 3
    # Never worse than the init's own run (the init is always refined; batch sizes differ: rounding).
    assert bool((multi.cost <= single.cost * (1 + 1e-9) + 1e-9).all())
    # Where the search won with another start, it is recorded.
    assert bool((multi.start_index[multi_ok & ~single_ok] > 0).all())


def test_result_is_a_fit_result(hand, renderer, wide):
    truth, init, target = wide[0][:3], wide[1][:3], wide[2][:3]
    result = fit_multistart(renderer, target, init, hypotheses=6, keep=3)
    assert isinstance(result, MultistartResult) and isinstance(result, FitResult)
    B, n = init.shape
    assert result.state.shape == (B, n) and result.cost.shape == (B,) and result.history.shape[1] == B
    assert result.starts.shape == (6, B, n) and result.start_cost.shape == (6, B)
    assert result.refined.shape == (3, B) and bool((result.refined[0] == 0).all())
    assert torch.equal(result.starts[0], init)  # start 0 is the init itself
    # The refined starts are the init and the best screened others.
    others = result.start_cost[1:].argsort(0)[:2] + 1
    assert torch.equal(result.refined[1:].sort(0).values, others.sort(0).values)
    assert bool((result.refined[:, None] == result.start_index).any(0).all())
    assert torch.allclose(result.cost, renderer.cost(result.state, target))
    dataclasses.replace(result, state=result.state.clone())  # a plain dataclass


def test_single_hypothesis_is_fit_staged(hand, renderer, wide):
    truth, init, target = wide[0][:2], wide[1][:2], wide[2][:2]
    result = fit_multistart(renderer, target, init, hypotheses=1)
    reference = staged(hand, renderer, target, init)
    # The same iterations, to rounding (the batch is split between the workers).
    assert torch.allclose(result.state, reference.state, atol=1e-9)
    assert torch.allclose(result.cost, reference.cost, rtol=1e-9, atol=1e-9)
    assert bool((result.start_index == 0).all())


def test_finish_runs_fewer_starts_through_the_last_stage(hand, renderer, wide):
    truth, init, target = wide[0][:4], wide[1][:4], wide[2][:4]
    full = fit_multistart(renderer, target, init, hypotheses=8, keep=4)
    fast = fit_multistart(renderer, target, init, hypotheses=8, keep=4, finish=2)
    single = staged(hand, renderer, target, init)
    assert torch.equal(fast.refined, full.refined)  # the same screening
    assert bool((fast.refined == fast.start_index).any(0).all())
    assert bool((fast.cost <= single.cost * (1 + 1e-9) + 1e-9).all())  # the init still runs every stage
    assert torch.allclose(fast.cost, renderer.cost(fast.state, target))
    assert fast.history.shape[1] == 4 and bool((fast.iterations <= 50).all())
    with pytest.raises(TorchconicError, match="finish"):
        fit_multistart(renderer, target, init, hypotheses=8, keep=4, finish=5)


def test_same_seed_same_result_and_batch_equals_one_by_one(hand, renderer, wide):
    truth, init, target = wide[0][:3], wide[1][:3], wide[2][:3]
    options = dict(hypotheses=8, keep=2, seed=3)
    batch = fit_multistart(renderer, target, init, **options)
    again = fit_multistart(renderer, target, init, **options)
    assert torch.equal(batch.state, again.state) and torch.equal(batch.start_index, again.start_index)
    assert not torch.equal(make_starts(renderer, init, 8, seed=3), make_starts(renderer, init, 8, seed=4))
    for b in range(3):
        alone = fit_multistart(renderer, target[b:b + 1], init[b:b + 1], **options)
        assert torch.allclose(alone.state[0], batch.state[b], atol=1e-9)
        # Two starts may reach the same optimum; which of them "wins" is then decided by rounding
        # (torch's batched reductions depend on the batch size), so compare what was won, not the label.
        scale = target[b].double().square().sum()  # the problem's cost scale (the cost at zero alpha)
        assert (alone.cost[0] - batch.cost[b]).abs() <= 1e-9 * scale


def test_workers_do_not_change_the_result(hand, renderer, wide):
    truth, init, target = wide[0][:3], wide[1][:3], wide[2][:3]
    one = fit_multistart(renderer, target, init, hypotheses=8, keep=2, workers=1)
    two = fit_multistart(renderer, target, init, hypotheses=8, keep=2, workers=2)
    assert torch.allclose(one.state, two.state, atol=1e-9)
    # (The winning start's index is not compared: where two starts reach one optimum, rounding that
    # depends on how the batch is split decides between them; the state and cost are what matter.)
    scale = target.double().square().flatten(1).sum(-1)
    assert ((one.cost - two.cost).abs() <= 1e-9 * scale).all()
    assert torch.equal(one.start_cost, two.start_cost)


def test_screening_on_a_pyramid_level(hand, renderer, wide):
    from kornia.geometry.transform import pyrdown

    truth, init, target = wide[0][:2], wide[1][:2], wide[2][:2]
    coarse = tc.SilhouetteRenderer(hand, renderer.cameras.downsampled(2))
    small = pyrdown(target)
    result = fit_multistart(renderer, target, init, hypotheses=6, keep=2, screen=(coarse, small))
    screened = coarse.cost(result.starts.flatten(0, 1), small.repeat(6, 1, 1, 1)).view(6, 2)
    assert torch.allclose(result.start_cost, screened)
    assert torch.allclose(result.cost, renderer.cost(result.state, target))  # refined at full resolution
    with pytest.raises(TorchconicError, match="screen target"):
        fit_multistart(renderer, target, init, hypotheses=6, keep=2, screen=(coarse, small[:1]))


def test_finger_groups_from_the_bone_tree(hand):
    groups = finger_groups(hand)
    assert list(groups) == ["proximal_thumb", "proximal_index", "proximal_middle", "proximal_ring",
                            "proximal_little"]
    for name, mask in groups.items():
        assert mask.sum() == 4 and not bool((mask & hand.root_mask()).any())
        finger = name.split("_", 1)[1]
        assert all(finger in hand.dof_names[s] for s in mask.nonzero().flatten().tolist())


def test_spread_kinds(hand, renderer):
    init = hand.rest_state(2, dtype=D)
    init[1, 3:] += 0.1
    lower, upper = hand.joint_limits(dtype=D)
    spread = StartSpread(root_rotation_deg=8.0, root_position_mm=5.0, finger_share=0.4, uniform_share=0.2)
    starts = make_starts(renderer, init, 11, seed=1, spread=spread)  # 4 root, 4 finger, 2 uniform
    root = hand.root_mask()
    delta = starts - init
    assert torch.equal(delta[0], torch.zeros_like(delta[0]))
    # Root starts: only the root moves, within the documented ranges.
    assert bool((delta[1:5][..., ~root] == 0).all())
    assert delta[1:5][..., :3].abs().max() <= 5.0 and delta[1:5][..., 3:6].abs().max() <= torch.deg2rad(
        torch.tensor(8.0 / 2))
    # Finger re-seeds: one finger's flexion entries at a level of its range, the rest held.
    thumb_flexion = torch.tensor([6, 8, 9])
    level0 = starts[5]
    assert torch.allclose(level0[:, thumb_flexion], lower[thumb_flexion].expand(2, -1))
    changed = (delta[5] != 0).any(0)
    assert set(changed.nonzero().flatten().tolist()) <= set(thumb_flexion.tolist())
    # Uniform starts: within the limits, the root held; shared by both problems.
    uniform = starts[-2:]
    assert bool(((uniform[..., ~root] >= lower[~root]) & (uniform[..., ~root] <= upper[~root])).all())
    assert torch.equal(uniform[..., root], init[:, root].expand(2, -1, -1))
    assert torch.equal(uniform[:, 0, ~root], uniform[:, 1, ~root])


class Wavy:
    """A model without a hand: r = target - (sin(3 x), 0.5 x) per parameter, many local minima."""

    def _residual(self, x, target):
        return target - torch.cat([torch.sin(3 * x), 0.5 * x], -1)

    def normal_equations(self, x, target):
        r = self._residual(x, target)
        J = torch.cat([torch.diag_embed(3 * torch.cos(3 * x)), 0.5 * torch.eye(x.shape[1]).expand(x.shape[0], -1, -1)],
                      1)
        return J.mT @ J, (J.mT @ r[..., None])[..., 0], (r * r).sum(-1)

    def cost(self, x, target):
        r = self._residual(x, target)
        return (r * r).sum(-1)


def test_model_without_a_hand_gets_generic_starts():
    truth = torch.tensor([[0.4, -0.3], [0.2, 0.5]], dtype=D)
    target = torch.cat([torch.sin(3 * truth), 0.5 * truth], -1)
    init = truth + 2.1  # two periods away in the sine: plain LM stops in a wrong minimum
    single = tc.fit(Wavy(), target, init, max_iters=50)
    spread = StartSpread(generic_scale=3.0)
    multi = fit_multistart(Wavy(), target, init, hypotheses=64, keep=8, spread=spread)
    assert multi.starts.shape == (64, 2, 2)
    assert bool((multi.cost <= single.cost + 1e-12).all())
    assert multi.cost.max() < 1e-12 < single.cost.min()


@pytest.mark.parametrize("bad, match", [
    (dict(hypotheses=0), "hypotheses"),
    (dict(hypotheses=2.5), "hypotheses"),
    (dict(hypotheses=4, keep=5), "keep"),
    (dict(keep=0), "keep"),
    (dict(workers=0), "workers"),
    (dict(spread=dict(root_rotation_deg=5)), "spread"),
    (dict(lower=torch.zeros(3)), "lower"),
    (dict(target_rows=2), "target"),
    (dict(init_shape=(26,)), "init"),
])
def test_bad_arguments_raise(renderer, hand, bad, match):
    init = hand.rest_state(3, dtype=D)
    with torch.no_grad():
        target = renderer(init)
    if "target_rows" in bad:
        target = target[:bad.pop("target_rows")]
    if "init_shape" in bad:
        init = init[0]
        bad.pop("init_shape")
    with pytest.raises(TorchconicError, match=match):
        fit_multistart(renderer, target, init, **bad)


@pytest.mark.parametrize("bad", [dict(root_rotation_deg=-1.0), dict(finger_share=0.7, uniform_share=0.5),
                                 dict(finger_levels=()), dict(finger_levels=(1.5,)),
                                 dict(root_position_mm=float("nan"))])
def test_bad_spread_raises(bad):
    with pytest.raises(TorchconicError, match="StartSpread"):
        StartSpread(**bad)


def _with_fingers(hand, x, values):
    """``x`` (B, D) with the named entries set."""
    x = x.clone()
    for name, value in values.items():
        x[:, hand.dof_names.index(name)] = value
    return x


@pytest.fixture(scope="module")
def mixed(hand, renderer):
    """A truth with every finger bent, and two sources that each have two fingers wrong (elsewhere right)."""
    bent = {f"{p}_{f}.rx": 0.35 for f in ("thumb", "index", "middle", "ring", "little")
            for p in ("proximal", "intermediate", "distal") if f"{p}_{f}.rx" in hand.dof_names}
    truth = _with_fingers(hand, hand.rest_state(2, dtype=D), bent)
    truth[1, :3] += torch.tensor([5.0, -3.0, 2.0], dtype=D)
    wrong = lambda fingers: {k: 0.0 for k in bent if k.split(".")[0].split("_")[1] in fingers}  # noqa: E731
    sources = torch.stack([_with_fingers(hand, truth, wrong(("index", "middle"))),
                           _with_fingers(hand, truth, wrong(("thumb", "ring")))])
    with torch.no_grad():
        target = renderer(truth)
    return truth, sources, target


def test_sweep_mixes_the_sources_finger_by_finger(renderer, mixed):
    truth, sources, target = mixed
    state, cost = sweep_fingers(renderer, target, sources, levels=())
    with torch.no_grad():
        source_cost = renderer.cost(sources.flatten(0, 1), target.repeat(2, 1, 1, 1)).view(2, 2)
    assert bool((source_cost.min(0).values > 1.0).all())  # neither source is right, so the test can fail
    # Each finger's right values are in one of the sources: the greedy mix is the truth itself.
    assert torch.equal(state, truth)
    assert torch.allclose(cost, renderer.cost(truth, target)) and bool((cost < 1e-9).all())
    # Begun at either source (not only the cheaper one), the same mix.
    for begin in (0, 1):
        assert torch.equal(sweep_fingers(renderer, target, sources, levels=(), begin=begin)[0], truth)


def test_sweep_levels_re_seed_a_finger_and_never_cost_more(hand, renderer, mixed):
    truth, sources, target = mixed
    lower, upper = hand.joint_limits(dtype=D)
    index = [hand.dof_names.index(f"{p}_index.rx") for p in ("proximal", "intermediate", "distal")]
    half = _with_fingers(hand, truth, {hand.dof_names[i]: float(lower[i] + 0.5 * (upper[i] - lower[i]))
                                       for i in index})
    with torch.no_grad():
        target = renderer(half)
    only = _with_fingers(hand, half, {hand.dof_names[i]: 0.0 for i in index})[None]  # the index straight
    state, cost = sweep_fingers(renderer, target, only, levels=(0.0, 0.5, 1.0), lower=lower, upper=upper)
    assert torch.allclose(state, half, atol=1e-12) and bool((cost < 1e-9).all())
    # Never above the best source, whatever the levels: a source stays unless a candidate costs less.
    state, cost = sweep_fingers(renderer, mixed[2], sources, levels=(1.0,), passes=2)
    with torch.no_grad():
        source_cost = renderer.cost(sources.flatten(0, 1), mixed[2].repeat(2, 1, 1, 1)).view(2, 2)
    assert bool((cost <= source_cost.min(0).values).all())
    assert torch.allclose(cost, renderer.cost(state, mixed[2]))


def test_sweep_entries_set_one_joint_of_a_finger(hand, renderer, mixed):
    """One wrong joint in an otherwise right finger: the finger's levels move all its joints, its
    single entries at each level reach that one alone."""
    truth = mixed[0]
    lower, upper = hand.joint_limits(dtype=D)
    distal = hand.dof_names.index("distal_middle.rx")
    bent = _with_fingers(hand, truth, {"distal_middle.rx": float(lower[distal] + 0.75 * (upper[distal] - lower[distal]))})
    with torch.no_grad():
        target = renderer(bent)
    source = truth[None]  # the distal joint at 0.35 instead
    levels = (0.0, 0.25, 0.5, 0.75, 1.0)
    whole, whole_cost = sweep_fingers(renderer, target, source, levels=levels, lower=lower, upper=upper)
    single, single_cost = sweep_fingers(renderer, target, source, levels=levels, lower=lower, upper=upper,
                                        entries=True)
    assert bool((whole_cost > 1e-3).all())  # the test can fail
    assert torch.allclose(single, bent, atol=1e-12) and bool((single_cost < 1e-9).all())


def test_sweep_batch_equals_one_by_one_and_ignores_workers(renderer, mixed):
    truth, sources, target = mixed
    both, cost = sweep_fingers(renderer, target, sources + 0.05, passes=2)
    split, _ = sweep_fingers(renderer, target, sources + 0.05, passes=2, workers=2)
    assert torch.equal(both, split)
    for b in range(2):
        one, one_cost = sweep_fingers(renderer, target[b:b + 1], sources[:, b:b + 1] + 0.05, passes=2)
        assert torch.allclose(one, both[b:b + 1], atol=1e-12) and torch.allclose(one_cost, cost[b:b + 1])


@pytest.mark.parametrize("bad, match", [
    (dict(model="wavy"), "no hand"),
    (dict(sources_shape=(2, 26)), "sources"),
    (dict(sources_shape=(2, 2, 25)), "sources"),
    (dict(target_rows=1), "target"),
    (dict(levels=(1.5,)), "levels"),
    (dict(passes=0), "passes"),
    (dict(workers=0), "workers"),
    (dict(lower=torch.zeros(3)), "lower"),
    (dict(begin=2), "begin"),
])
def test_sweep_bad_arguments_raise(renderer, mixed, bad, match):
    truth, sources, target = mixed
    model = Wavy() if bad.pop("model", None) else renderer
    if "sources_shape" in bad:
        sources = torch.zeros(bad.pop("sources_shape"), dtype=D)
    if "target_rows" in bad:
        target = target[:bad.pop("target_rows")]
    with pytest.raises(TorchconicError, match=match):
        sweep_fingers(model, target, sources, **bad)


def test_sweep_rest_sets_a_level_with_the_spread_at_rest(hand, renderer, mixed):
    """A finger bent and turned sideways on a wrong branch: its levels keep the wrong spread and
    its single entries move one entry at a time, while a level with the finger's other entries at
    the rest pose reaches the truth (the flexion at half its range, the spread at rest)."""
    truth = mixed[0]
    lower, upper = hand.joint_limits(dtype=D)
    rest = hand.rest_state(1, dtype=D)[0]
    names = [f"{p}_index.rx" for p in ("proximal", "intermediate", "distal")]
    index = [hand.dof_names.index(n) for n in names]
    half = {n: float(lower[i] + 0.5 * (upper[i] - lower[i])) for n, i in zip(names, index)}
    spread = hand.dof_names.index("proximal_index.rz")
    right = _with_fingers(hand, truth, {**half, "proximal_index.rz": float(rest[spread])})
    wrong = _with_fingers(hand, truth, {**{n: 0.0 for n in names}, "proximal_index.rz": float(rest[spread]) + 0.25})
    with torch.no_grad():
        target = renderer(right)
    levels = (0.0, 0.5, 1.0)
    for entries in (False, True):
        state, cost = sweep_fingers(renderer, target, wrong[None], levels=levels, lower=lower, upper=upper,
                                    entries=entries)
        assert bool((cost > 1e-3).all()), entries  # without rest, the test can fail
    state, cost = sweep_fingers(renderer, target, wrong[None], levels=levels, lower=lower, upper=upper, rest=True)
    assert torch.allclose(state, right, atol=1e-12) and bool((cost < 1e-9).all())


def test_finger_levels_re_seed_one_finger_at_a_time(hand):
    lower, upper = hand.joint_limits(dtype=D)
    x = hand.rest_state(1, dtype=D)
    x[0, 6:] = 0.5 * (lower[6:] + upper[6:]) + 0.01  # every finger somewhere, none at a level
    x[0, :6] = torch.tensor([1.0, 2.0, 3.0, 0.1, 0.2, 0.3], dtype=D)
    levels = (0.0, 0.5, 1.0)
    rest = hand.rest_state(1, dtype=D)[0]
    groups = list(finger_groups(hand).values())
    for with_rest in (False, True):
        starts = finger_levels(hand, x, levels, lower=lower, upper=upper, rest=with_rest)
        per_level = 1 + with_rest
        assert starts.shape == (len(groups) * len(levels) * per_level, hand.num_dof) and starts.dtype == D
        for f, group in enumerate(groups):
            flexion = _flexion(hand, group)
            for k, level in enumerate(levels):
                for r in range(per_level):
                    start = starts[(f * len(levels) + k) * per_level + r]
                    assert torch.equal(start[~group], x[0, ~group])  # the root and the other fingers stay
                    assert torch.allclose(start[flexion], (lower + level * (upper - lower))[flexion])
                    assert torch.equal(start[group & ~flexion], (rest if r else x[0])[group & ~flexion])
    # Clamped into narrower bounds; on the state's device and dtype.
    narrow = upper.clone()
    narrow[6:] = lower[6:] + 0.1
    starts = finger_levels(hand, x.float(), (1.0,), lower=lower, upper=narrow)
    assert starts.dtype == torch.float32 and bool((starts[:, 6:] <= narrow[6:].float() + 1e-6).all())
    with pytest.raises(TorchconicError, match="levels"):
        finger_levels(hand, x, (2.0,))
    with pytest.raises(TorchconicError, match="x"):
        finger_levels(hand, x[0])
