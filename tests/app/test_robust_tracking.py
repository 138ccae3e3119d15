"""The robust tracker's parts: loss test, recovery, motion prediction, temporal prior, sharp profile."""
import dataclasses

import pytest
import torch

import torchconic as tc
from torchconic.app.tracking import PAPER_TRACKER, FrameFit, TrackHistory, TrackOptions, Tracker, _drifting, track_sequence
from torchconic.cameras import demo_cameras
from torchconic.errors import TorchconicError
from torchconic.multistart import finger_groups
from torchconic.priors import TemporalPrior

from test_tracking import hand, one_thread  # noqa: F401 (fixtures: the default hand, one torch thread)

PAPER = PAPER_TRACKER


def _error(hand, state, truth):
    return float((hand.joints(state.double()) - hand.joints(truth.double())).norm(dim=-1).max())


@pytest.fixture(scope="module")
def cameras():
    return demo_cameras(3, (120, 160))


def _masks(hand, cameras, x):
    with torch.no_grad():
        return (tc.SilhouetteRenderer(hand, cameras)(x) > 0).float()


def test_a_drop_in_iou_below_the_recent_frames_is_suspect(hand, cameras):
    tracker = Tracker(hand, cameras, TrackOptions())
    fit = FrameFit(hand.rest_state(1), cost=100.0, iterations=1, converged=True, tracked=True,
                   iou=(0.95, 0.90, 0.93))
    drop = TrackOptions().suspect_iou_drop
    assert not tracker.suspect(fit, [100.0], [0.90 + drop / 2])  # within the drop of the recent median
    assert tracker.suspect(fit, [100.0], [0.90 + 2 * drop])  # a lost finger lowers one view's IoU
    assert not tracker.suspect(fit, [], [])  # no history: the absolute threshold only (0.8)


def test_iou_follows_its_target_when_remembered_data_is_stale(hand, cameras):
    """iou remembers the last target's silhouette: asked again it gives the same values, and a new
    target, or the same tensor written in place, gets its own."""
    tracker = Tracker(hand, cameras, TrackOptions())
    x = hand.rest_state(1).float()
    target = tracker.target(_masks(hand, cameras, x)[0])
    first = tracker.iou(target, x)
    assert first == tracker.iou(target, x) and min(first) > 0.99
    target[0, 1] = 0.0  # written in place: camera 1 now sees nothing
    changed = tracker.iou(target, x)
    assert changed[1] == 0.0 and changed[0] == first[0]
    other = tracker.target(_masks(hand, cameras, x)[0])
    assert tracker.iou(other, x) == first


def test_recovery_refinds_a_finger_that_plain_lm_loses(hand, cameras):
    names = hand.dof_names
    truth = hand.rest_state(1)
    for entry in ("proximal_index.rx", "intermediate_index.rx", "distal_index.rx"):
        truth[0, names.index(entry)] = 0.7  # a bent index finger; the start has it straight
    target = _masks(hand, cameras, truth)
    tracker = Tracker(hand, cameras, TrackOptions())
    start = hand.rest_state(1).float()
    fit = tracker.fit(target, start)
    assert _error(hand, fit.state, truth) > 30.0  # lost, so the test can fail
    recovered = tracker.recover(target, fit, start)
    swept = tracker.sweep(target, torch.cat([start, fit.state]))  # the finger sweep's starts (1 or 2)
    assert recovered.cost < fit.cost and recovered.starts == 1 + TrackOptions().recovery_keep + len(swept)
    assert _error(hand, recovered.state, truth) < 15.0
    assert min(recovered.iou) > min(fit.iou)


def test_the_finger_sweep_refinds_a_hand_whose_fingers_all_moved(hand, cameras):
    """A fist half closed in one frame (every finger moved): the recovery's generated starts re-seed
    one finger each, so each leaves the other fingers wrong; the finger sweep's mix gets them all."""
    lower, upper = hand.joint_limits()
    truth = hand.rest_state(1)
    for s, name in enumerate(hand.dof_names):
        if name.endswith(".rx") and not name.startswith("wrist"):
            truth[0, s] = lower[s] + 0.55 * (upper[s] - lower[s])  # between sweep levels
    target = _masks(hand, cameras, truth)
    start = hand.rest_state(1).float()
    errors = {}
    for sweep in (False, True):
        tracker = Tracker(hand, cameras, TrackOptions(finger_sweep=sweep))
        fit = tracker.fit(target, start)
        recovered = tracker.recover(target, fit, start)
        errors[sweep] = (_error(hand, fit.state, truth), _error(hand, recovered.state, truth))
    assert errors[True][0] > 30.0 and errors[False][1] > 15.0  # lost without the sweep: the test can fail
    assert errors[True][1] < 5.0


def test_the_finger_check_refinds_a_wrong_spread_that_lm_keeps(hand, cameras):
    """A little finger spread the wrong way (one entry, 23 degrees off): LM from there stays (the
    silhouettes barely change along the way back), the finger check's single-entry sweep finds it."""
    truth = hand.rest_state(1)
    entry = hand.dof_names.index("proximal_little.rz")
    truth[0, entry] = 0.1
    truth[0, hand.dof_names.index("proximal_index.rx")] = 0.3
    target = _masks(hand, cameras, truth)
    tracker = Tracker(hand, cameras, TrackOptions())
    start = truth.clone().float()
    start[0, entry] = -0.1
    fit = tracker.fit(target, start, anchor=start)
    assert _error(hand, fit.state, truth) > 20.0  # lost, so the test can fail
    checked = tracker.check(target, fit, start, anchor=start)
    assert checked.cost < fit.cost and _error(hand, checked.state, truth) < 2.0
    # The sweep's mix, and one re-seed per finger (TrackOptions.reseed)
    assert checked.starts == fit.starts + 1 + len(finger_groups(hand)) and checked.iterations > fit.iterations
    alone = Tracker(hand, cameras, TrackOptions(reseed=None)).check(target, fit, start, anchor=start)
    assert alone.starts == fit.starts + 1 and _error(hand, alone.state, truth) < 2.0


# Brisk 3-camera seed 14 of scripts/robustness.py, frame 34 (320x240): the true pose, and the
# frame's start (its prediction), whose little finger drifted onto a wrong branch over the frames
# before: bent at the knuckle (0.27 against 0.11) and spread the other way, at its limit.
SEED14_TRUTH = [-37.3397, -122.9344, -30.3108, -0.2284, -0.5833, 0.6177, 0.2249, -0.1062, 0.1517, -0.0102, -0.1003,
                -0.1514, 0.3648, 0.4994, 0.2364, 0.1405, -0.0412, 0.0433, 0.5561, -0.1297, 0.8813, -0.0456, 0.1082,
                0.017, 0.035, 0.0264]
SEED14_START = [-37.4584, -122.9344, -30.7038, -0.2297, -0.5821, 0.6194, 0.2306, -0.1036, 0.1427, -0.0065, -0.0998,
                -0.1745, 0.3622, 0.4884, 0.2552, 0.1687, -0.0436, 0.0173, 0.5515, -0.1277, 0.8891, -0.0527, 0.2747,
                -0.1658, -0.0351, 0.0928]


def test_the_finger_checks_reseeds_take_a_finger_off_a_wrong_branch(hand):
    """A finger on a wrong branch costs less than each of its sweep's candidates, so the sweep keeps it
    and so does LM; LM from the finger's re-seed of lowest cost (Tracker.reseeds) reaches the truth,
    at a silhouette cost far below the fit's (the prior towards the wrong start costs more)."""
    cameras = demo_cameras(3, (240, 320))
    truth, start = torch.tensor([SEED14_TRUTH], dtype=torch.float64), torch.tensor([SEED14_START])
    target = _masks(hand, cameras, truth)
    fits = {}
    for reseed in (None, 0.03):
        tracker = Tracker(hand, cameras, TrackOptions(reseed=reseed))
        fit = tracker.fit(target, start, anchor=start)
        fits[reseed] = (fit, tracker.check(target, fit, start, anchor=start))
    fit, alone = fits[None]
    assert _error(hand, fit.state, truth) > 30.0 and _error(hand, alone.state, truth) > 30.0  # lost: can fail
    fit, checked = fits[0.03]
    assert _error(hand, checked.state, truth) < 5.0 and checked.starts == fit.starts + 1 + len(finger_groups(hand))
    judge = Tracker(hand, cameras, TrackOptions()).judge
    data = [float(judge.cost(x, target)[0]) for x in (fit.state, checked.state)]
    assert data[1] < (1 - 0.03) * data[0]


def test_the_reseeds_are_each_fingers_cheapest(hand, cameras):
    """Tracker.reseeds: one row per finger, that finger's re-seed (finger_levels) of lowest screening
    cost, every other entry as the pose's."""
    tracker = Tracker(hand, cameras, TrackOptions())
    x = hand.rest_state(1).float()
    x[0, hand.dof_names.index("proximal_index.rx")] = 0.3
    target = tracker.target(_masks(hand, cameras, x)[0])
    reseeds = tracker.reseeds(target, x, 2)
    starts, cost = tracker._reseed_costs(target, x, 2)
    groups = list(finger_groups(hand).values())
    assert reseeds.shape == (len(groups), hand.num_dof)
    per = starts.shape[0] // len(groups)
    for f, group in enumerate(groups):
        rows = slice(f * per, (f + 1) * per)
        assert torch.equal(reseeds[f], starts[rows][cost[rows].argmin()])
        assert torch.equal(reseeds[f, ~group], x[0, ~group])


def test_the_finger_check_keeps_a_right_fit(hand, cameras):
    truth = hand.rest_state(1)
    truth[0, hand.dof_names.index("proximal_index.rx")] = 0.3
    target = _masks(hand, cameras, truth)
    tracker = Tracker(hand, cameras, TrackOptions())
    fit = tracker.fit(target, truth.float(), anchor=truth.float())
    checked = tracker.check(target, fit, truth.float(), anchor=truth.float())
    assert checked.cost <= fit.cost and _error(hand, checked.state, truth) < 2.0


def test_the_finger_check_runs_where_the_agreement_fell_a_little(hand):
    """_drifting: after a good frame, the lowest camera IoU more than finger_check below the recent
    good frames' median; never for the paper's tracker or after a suspect frame."""
    history = TrackHistory()
    for _ in range(4):
        history.update(FrameFit(hand.rest_state(1), 100.0, 1, True, True, iou=(0.95, 0.96, 0.97)))
    fell = FrameFit(hand.rest_state(1), 100.0, 1, True, True, iou=(0.935, 0.96, 0.97))
    held = FrameFit(hand.rest_state(1), 100.0, 1, True, True, iou=(0.945, 0.96, 0.97))
    options = TrackOptions()
    assert options.finger_check == 0.01
    assert _drifting(options, fell, history) and not _drifting(options, held, history)
    assert not _drifting(TrackOptions.paper(), fell, history)
    history.update(dataclasses.replace(fell, suspect=True))
    assert not _drifting(options, fell, history)  # after a suspect frame the recovery's rules apply


def test_track_sequence_checks_the_frames_that_drift(monkeypatch, hand, cameras):
    """The wiring: every frame after the first that passed the loss test and that _drifting picks goes
    through Tracker.check, whose result is the frame's."""
    import torchconic.app.tracking as tracking

    x = hand.rest_state(3)
    x[:, 0] += torch.arange(3) * 2.0
    targets = list(_masks(hand, cameras, x))
    picked = []
    monkeypatch.setattr(tracking, "_drifting", lambda o, fit, h: picked.append(fit.cost) or True)
    monkeypatch.setattr(Tracker, "check", lambda self, target, fit, start, anchor=None:
                        dataclasses.replace(fit, starts=fit.starts + 40))
    fits = list(track_sequence(Tracker(hand, cameras, TrackOptions()), targets, init=x[:1].float()))
    assert len(picked) == 2 and [f.starts for f in fits] == [1, 41, 41]


def test_recovery_keeps_the_fit_when_nothing_is_cheaper(hand, cameras):
    truth = hand.rest_state(1)
    target = _masks(hand, cameras, truth)
    tracker = Tracker(hand, cameras, TrackOptions())
    fit = tracker.fit(target, truth.float())
    recovered = tracker.recover(target, fit, truth.float())
    # 160x120 binary masks pin the pose to about a millimetre (the fit from the truth itself moves that far)
    assert _error(hand, fit.state, truth) < 2.0
    assert recovered.cost <= fit.cost and _error(hand, recovered.state, truth) < 2.0


def test_velocity_prediction_follows_a_brisk_turn_the_paper_tracker_loses(hand, cameras):
    x = hand.rest_state(8)
    x[:, 0] += torch.arange(8) * 20.0  # 20 mm and 9 degrees of wrist turn per frame
    x[:, 5] += torch.arange(8) * 0.08
    targets = list(_masks(hand, cameras, x))
    errors = {}
    for name, options in (("paper", PAPER), ("motion", {**PAPER, "motion": "velocity"})):
        tracker = Tracker(hand, cameras, TrackOptions(**options))
        fits = list(track_sequence(tracker, targets, init=x[:1].float()))
        errors[name] = max(_error(hand, f.state, x[k:k + 1]) for k, f in enumerate(fits))
    assert errors["motion"] < 5.0 and errors["motion"] < errors["paper"] / 2, errors


def test_prediction_carries_the_velocity_gain_of_the_last_step_within_the_limits(hand, cameras):
    a, b = hand.rest_state(1), hand.rest_state(1)
    b[0, :3] += torch.tensor([1.0, 2.0, 3.0])
    tracker = Tracker(hand, cameras, TrackOptions(velocity_gain=0.75))
    b[0, 10] = tracker.upper[10] - 0.01  # a joint near its limit keeps moving only up to it
    a[0, 10] = b[0, 10] - 0.1
    p = tracker.predict(b, a)
    torch.testing.assert_close(p[0, :3], b[0, :3] + 0.75 * (b[0, :3] - a[0, :3]))
    assert p[0, 10] == tracker.upper[10]
    # The default, gain 1, is the constant-velocity step of before, to the bit; gain 0 stays at the last pose.
    assert TrackOptions().velocity_gain == 1.0
    constant = Tracker(hand, cameras, TrackOptions()).predict(b, a)
    assert torch.equal(constant[0, :3], 2 * b[0, :3] - a[0, :3]) and constant[0, 10] == tracker.upper[10]
    assert torch.equal(Tracker(hand, cameras, TrackOptions(velocity_gain=0.0)).predict(b, a), b)


def test_the_prediction_damps_the_entries_the_silhouettes_do_not_see(hand, cameras):
    """unseen_gain: entry i carries velocity_gain * (u + (1 - u) seen[i]) of its last step; without
    shares, or with unseen_gain 1, the prediction is velocity_gain's."""
    a, b = hand.rest_state(1), hand.rest_state(1)
    b[0, :3] += torch.tensor([1.0, 2.0, 3.0])
    b[0, 12] = a[0, 12] + 0.1
    seen = [1.0] * hand.num_dof
    seen[12] = 0.0
    damped = Tracker(hand, cameras, TrackOptions(unseen_gain=0.25, velocity_gain=0.8)).predict(b, a, seen)
    torch.testing.assert_close(damped[0, :3], b[0, :3] + 0.8 * (b[0, :3] - a[0, :3]))
    torch.testing.assert_close(damped[0, 12], b[0, 12] + 0.8 * 0.25 * 0.1)
    seen[12] = 0.5
    half = Tracker(hand, cameras, TrackOptions(unseen_gain=0.5)).predict(b, a, seen)
    torch.testing.assert_close(half[0, 12], b[0, 12] + 0.75 * 0.1)
    constant = Tracker(hand, cameras, TrackOptions()).predict(b, a)
    assert torch.equal(Tracker(hand, cameras, TrackOptions(unseen_gain=1.0)).predict(b, a, seen), constant)
    assert torch.equal(Tracker(hand, cameras, TrackOptions(unseen_gain=0.5)).predict(b, a), constant)


def test_the_seen_shares_tell_an_entry_the_silhouettes_pin_from_one_they_cannot_see(hand):
    # One camera looking along the index finger's flexion axis (as below) sees no flexion, but it
    # sees the root move across its view and the fingers splay.
    cams = demo_cameras(1, (120, 160))
    truth = hand.rest_state(1)
    tracker = Tracker(hand, cams, TrackOptions(unseen_gain=0.5))
    seen = tracker.seen(tracker.target(_masks(hand, cams, truth)[0]), truth.float())
    assert len(seen) == hand.num_dof and all(0.0 <= s <= 1.0 for s in seen)
    assert max(seen[12], seen[13]) < 0.01, seen  # the index finger's flexions
    assert min(seen[0], seen[1], seen[15]) > 0.5, seen  # the root across the view, the middle finger's splay


def test_the_temporal_prior_holds_what_the_silhouettes_cannot_see(hand):
    # One camera looking along the index finger's flexion axis sees no flexion: the prior keeps it
    # at the prediction, where without it the fit is free to drift.
    cams = demo_cameras(1, (120, 160))
    truth = hand.rest_state(1)
    target = _masks(hand, cams, truth)
    start = truth.clone()
    start[0, 6:] += 0.05  # every finger entry a bit off, as a prediction would be
    fits = {}
    for weight in (0.0, 1e4):
        tracker = Tracker(hand, cams, TrackOptions(**{**PAPER, "temporal": weight}))
        fits[weight] = tracker.fit(target, start.float(), anchor=start.float())
    held = (fits[1e4].state[0, 6:].double() - start[0, 6:]).abs().max()
    free = (fits[0.0].state[0, 6:].double() - start[0, 6:]).abs().max()
    assert held < 0.01 < free, (held, free)


def test_the_sharp_profile_judges_binary_frames_only(hand, cameras):
    binary = Tracker(hand, cameras, TrackOptions())
    field = Tracker(hand, cameras, TrackOptions(), binary=False)
    paper = Tracker(hand, cameras, TrackOptions(**PAPER))
    assert len(binary.sharp) == 2 and binary.judge is binary.sharp[-1][0]
    assert field.sharp == [] and field.judge is field.model
    assert paper.sharp == [] and paper.judge is paper.renderer


def test_the_paper_options_fit_exactly_as_before(hand, cameras):
    """recovery=False, motion="none", no priors, no sharp profile: one staged LM from the previous pose."""
    x = hand.rest_state(3)
    x[:, 0] += torch.arange(3) * 3.0
    targets = list(_masks(hand, cameras, x))
    tracker = Tracker(hand, cameras, TrackOptions(**PAPER))
    fits = list(track_sequence(tracker, targets, init=x[:1].float()))
    state = x[:1].float()
    for k, fit in enumerate(fits):
        expected = tracker._refine(tracker.target(targets[k]), state, *(
            (tracker.options.first_root_iterations if k == 0 else tracker.options.root_iterations),
            tracker.options.iterations))
        torch.testing.assert_close(fit.state, expected.state)
        state = fit.state
        assert fit.starts == 1


@pytest.mark.parametrize("field, value", [("temporal", -1.0), ("interpenetration", float("nan")),
                                          ("finger_check", -0.01), ("finger_check", float("inf")),
                                          ("motion", "fast"), ("sharp_saturation", 0.0), ("recovery_keep", 99),
                                          ("sharp_iterations", -1), ("fine_saturation", 1.5), ("fine_iterations", -1),
                                          ("search_rotations", 0), ("reacquire_rotations", 0)])
def test_bad_robust_options_are_refused(field, value):
    with pytest.raises(TorchconicError, match=field):
        dataclasses.replace(TrackOptions(), **{field: value})


def test_a_hand_that_comes_back_elsewhere_after_a_gap_is_reacquired(hand, cameras):
    x = hand.rest_state(3)
    x[:, [10, 14]] = 0.3  # index and middle mildly bent: a flat hand's front and back look alike
    x[2, :3] += torch.tensor([50.0, -40.0, 30.0])  # after the gap: moved and turned far
    x[2, 5] += 0.45
    targets = _masks(hand, cameras, x)
    targets[1] = 0  # the hand left every view
    errors = {}
    for placement in ("search", "hull"):  # hull: no global search to re-acquire with
        tracker = Tracker(hand, cameras, TrackOptions(placement=placement))
        fits = list(track_sequence(tracker, list(targets), init=x[:1].float()))
        assert [f.tracked for f in fits] == [True, False, True]
        errors[placement] = _error(hand, fits[2].state, x[2:])
        if placement == "search":
            assert fits[2].starts > 1 + TrackOptions().recovery_keep and not fits[2].suspect
    assert errors["search"] < 5.0 < errors["hull"], errors


def test_reacquisition_screens_its_own_count_of_orientations(hand, cameras, monkeypatch):
    """The first frame's search screens ``search_rotations`` root orientations, re-acquisition's
    ``reacquire_rotations`` (the same gap as above: the hand leaves every view, then comes back)."""
    x = hand.rest_state(3)
    x[2, :3] += torch.tensor([50.0, -40.0, 30.0])
    targets = _masks(hand, cameras, x)
    targets[1] = 0
    screened = []
    candidates = Tracker.candidates

    def counted(self, rotations=None):
        x = candidates(self, rotations)
        screened.append(x.shape[0] // self._shapes().shape[0])
        return x

    monkeypatch.setattr(Tracker, "candidates", counted)
    tracker = Tracker(hand, cameras, TrackOptions(search_rotations=96, reacquire_rotations=40))
    fits = list(track_sequence(tracker, list(targets)))  # no init: the first frame is searched
    assert [f.tracked for f in fits] == [True, False, True]
    assert screened == [96, 40]
    assert TrackOptions().search_rotations == 1024 and TrackOptions().reacquire_rotations == 256


def test_the_fine_profile_refines_the_sharp_fit_and_judges_the_frame(hand, cameras):
    """The last annealing stage: LM on the sharp profile (0.2), then on the fine one (0.05), whose cost
    judges the frame; without it (fine_saturation=None) the sharp profile judges. On a bent index finger
    started near the truth, the fine stage ends closer to the truth (160x120 masks, 3 cameras)."""
    names = hand.dof_names
    truth = hand.rest_state(1)
    for entry, value in (("proximal_index.rx", 0.5), ("intermediate_index.rx", 0.6), ("proximal_thumb.rz", -0.1)):
        truth[0, names.index(entry)] = value
    target = _masks(hand, cameras, truth)
    start = truth.clone()
    start[0, 6:] += 0.06
    fine, sharp = Tracker(hand, cameras, TrackOptions()), Tracker(hand, cameras, TrackOptions(fine_saturation=None))
    assert [(m.saturation, n) for m, n in fine.sharp] == [(0.2, 10), (0.05, 20)]
    assert fine.judge is fine.sharp[-1][0] and sharp.judge is sharp.sharp[-1][0] and len(sharp.sharp) == 1
    fits = {name: t.fit(target, start.float()) for name, t in (("fine", fine), ("sharp", sharp))}
    errors = {name: _error(hand, f.state, truth) for name, f in fits.items()}
    assert errors["fine"] < errors["sharp"], errors
    # The frame's cost is the fine profile's (the 0.2 one differs by far more): the same float32 sum of
    # 3 x 160 x 120 squared residuals in another order, within the worst-case bound N u = 3.4e-3.
    judged = float(fine.judge.cost(fits["fine"].state, target))
    assert fits["fine"].cost == pytest.approx(judged, rel=3.5e-3)
    assert abs(float(sharp.judge.cost(fits["fine"].state, target)) - judged) > 0.05 * judged


def test_the_release_frees_a_joint_the_prior_holds_back(hand):
    """A joint that moved while the prediction lagged (the thumb's last joint, 0.3 half-angle radians
    behind): from the true pose LM with the prior towards the lagging prediction ends between the
    two; the release refits without the prior and keeps that fit, whose silhouette cost is at
    least ``release`` lower, with the prior's cost added as the frame's. Without an anchor, or where
    the cost would not fall that far, the fit is the one without the release."""
    cams = demo_cameras(3, (120, 160))
    truth = hand.rest_state(1)
    truth[0, 9] += 0.3
    tracker, before = Tracker(hand, cams, TrackOptions(release=0.03)), Tracker(hand, cams, TrackOptions())
    assert tracker.releases and not before.releases  # the default: no release
    assert not Tracker(hand, cams, TrackOptions.paper(release=0.03)).releases  # no prior, nothing to release
    two = Tracker(hand, demo_cameras(2, (120, 160)), TrackOptions(release=0.03))
    assert not two.releases  # two views: the prior holds
    target = tracker.target(_masks(hand, cams, truth)[0])
    lagging = truth.clone()
    lagging[0, 9] -= 0.3
    released = tracker.fit(target, truth.float(), anchor=lagging.float())
    held = before.fit(target, truth.float(), anchor=lagging.float())
    data = [float(tracker.judge.cost(f.state, target)[0]) for f in (released, held)]
    assert data[0] <= (1 - tracker.options.release) * data[1], data

    def error(fit):
        return float((hand.joints(fit.state.double()) - hand.joints(truth)).norm(dim=-1).max())

    assert error(released) < error(held), (error(released), error(held))
    prior = TemporalPrior(lagging.float(), tracker._temporal_weights).cost(released.state)
    torch.testing.assert_close(released.cost, data[0] + float(prior[0]), rtol=1e-5, atol=1e-3)
    free = tracker.fit(target, lagging.float())  # no anchor: no prior, nothing released
    assert torch.equal(free.state, before.fit(target, lagging.float()).state)
    assert Tracker(hand, cams, TrackOptions(release=0.5)).release(target, held.state, lagging.float()) is None
