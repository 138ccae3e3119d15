import json
import os

import numpy as np
import pytest
import torch

import torchconic as tc
from torchconic.app.gestures import gesture_states
from torchconic.app.poses import POSE_KEYS, read_records
from torchconic.app.smoothing import (SMOOTHERS, SmoothingError, one_euro, savitzky_golay, smooth_records,
                                      smoothed_poses_path, write_smoothed_poses)

FPS = 25.0


@pytest.fixture(scope="module")
def hand():
    return tc.HandModel.default()


def _rms(a, b):
    return float(np.sqrt(((np.asarray(a) - np.asarray(b)) ** 2).mean()))


def _step(num=150):
    """A reach: still, a cosine-eased move of 1 over 2 s, still again; (num, 2) with two scales."""
    t = np.arange(num) / FPS
    s = np.clip((t - 1.5) / 2.0, 0, 1)
    return (0.5 - 0.5 * np.cos(np.pi * s))[:, None] * np.array([1.0, 10.0])


# ------------------------------------------------------------------------------------ one-euro
def test_one_euro_brings_a_noisy_reach_closer_to_the_truth():
    truth = _step()
    noisy = truth + np.random.default_rng(0).normal(0, 1, truth.shape) * np.array([0.05, 0.5])
    smoothed = one_euro(noisy, FPS, min_cutoff=1.0, beta=np.array([2.0, 0.2]))  # beta is per unit
    fixed = one_euro(noisy, FPS, min_cutoff=1.0, beta=0.0)  # a plain 1 Hz low-pass: lags the move
    for k in range(2):
        assert _rms(smoothed[:, k], truth[:, k]) < 0.75 * _rms(noisy[:, k], truth[:, k])
        assert _rms(smoothed[:, k], truth[:, k]) < 0.75 * _rms(fixed[:, k], truth[:, k])


def test_one_euro_keeps_a_constant_exactly_and_is_causal():
    constant = np.full((30, 2, 3), -7.25)
    assert np.array_equal(one_euro(constant, FPS, 0.5, 3.0), constant)
    noisy = np.random.default_rng(1).normal(size=(40, 3))
    changed = noisy.copy()
    changed[25:] += 5.0
    a, b = one_euro(noisy, FPS, 1.0, 0.7), one_euro(changed, FPS, 1.0, 0.7)
    assert np.array_equal(a[:25], b[:25]) and not np.allclose(a[25:], b[25:])
    assert np.array_equal(a[0], noisy[0])


def test_one_euro_is_the_casiez_recursion():
    x = np.random.default_rng(2).normal(size=12)
    te, mc, beta, dc = 1 / FPS, 1.3, 0.4, 0.9

    def alpha(fc):
        return 1 / (1 + 1 / (2 * np.pi * fc * te))

    xh, dxh, expected = x[0], 0.0, [x[0]]
    for v in x[1:]:
        dxh = alpha(dc) * (v - xh) / te + (1 - alpha(dc)) * dxh
        a = alpha(mc + beta * abs(dxh))
        xh = a * v + (1 - a) * xh
        expected.append(xh)
    np.testing.assert_allclose(one_euro(x, FPS, mc, beta, dc), expected, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("kwargs", [dict(fps=0), dict(min_cutoff=-1), dict(beta=-0.1), dict(d_cutoff=float("nan"))])
def test_one_euro_refuses_bad_parameters(kwargs):
    args = {**dict(fps=FPS, min_cutoff=1.0, beta=0.0, d_cutoff=1.0), **kwargs}
    with pytest.raises(SmoothingError, match="one-euro"):
        one_euro(np.zeros((5, 2)), **args)


# ------------------------------------------------------------------------------------ savgol
def test_savgol_brings_a_noisy_signal_closer_to_the_truth():
    t = np.arange(200) / FPS
    truth = np.stack([np.sin(2 * np.pi * 0.4 * t), 30 * np.cos(2 * np.pi * 0.2 * t)], -1)
    noisy = truth + np.random.default_rng(3).normal(0, 1, truth.shape) * np.array([0.05, 1.5])
    smoothed = savitzky_golay(noisy, window=11, order=2)
    for k in range(2):
        assert _rms(smoothed[:, k], truth[:, k]) < 0.6 * _rms(noisy[:, k], truth[:, k])


@pytest.mark.parametrize("order", [1, 2, 3])
def test_savgol_keeps_polynomials_up_to_its_order_exactly_ends_included(order):
    t = np.arange(23.0)
    for degree in range(order + 1):  # a constant, a ramp, ...: kept, up to rounding
        poly = np.polynomial.polynomial.polyval(t, [3.5, -0.25, 0.01, -0.001][:degree + 1])[:, None] * [1.0, -40.0]
        out = savitzky_golay(poly, window=7, order=order)
        assert np.abs(out - poly).max() <= 1e-12 * np.abs(poly).max()


def test_savgol_matches_a_least_squares_fit_per_window():
    x = np.random.default_rng(4).normal(size=(20, 2))
    out = savitzky_golay(x, window=7, order=2)
    for i in (0, 2, 3, 10, 16, 19):  # ends from the first / last window's polynomial
        lo = min(max(i - 3, 0), 20 - 7)
        for k in range(2):
            coef = np.polyfit(np.arange(lo, lo + 7), x[lo:lo + 7, k], 2)
            assert abs(np.polyval(coef, i) - out[i, k]) < 1e-12


@pytest.mark.parametrize("window, order", [(4, 1), (1, 0), (7, 7), (7, -1), (7.0, 2)])
def test_savgol_refuses_bad_parameters(window, order):
    with pytest.raises(SmoothingError, match="savgol"):
        savitzky_golay(np.zeros((20, 1)), window, order)


def test_savgol_refuses_fewer_frames_than_the_window():
    with pytest.raises(SmoothingError, match="window"):
        savitzky_golay(np.zeros((6, 2)), 7, 2)


# ------------------------------------------------------------------------------------ records
def _records(hand, states, tracked=None):
    joints = hand.joints(torch.as_tensor(states, dtype=torch.float64))
    tracked = [True] * len(states) if tracked is None else tracked
    return [{"frame": f"{i:06d}", "state": states[i].tolist(), "joints": joints[i].tolist(), "cost": 0.5,
             "iterations": 3, "converged": True, "tracked": tracked[i]} for i in range(len(states))]


def _noisy_gesture(hand, name, num, seed):
    truth = gesture_states(hand, name, num).numpy()
    rng = np.random.default_rng(seed)
    noisy = truth.copy()
    noisy[:, :3] += rng.normal(0, 2.0, (num, 3))  # mm
    noisy[:, 3:] += rng.normal(0, 0.03, (num, truth.shape[1] - 3))  # half-angle radians
    return truth, noisy


@pytest.mark.parametrize("method", SMOOTHERS)
def test_smooth_records_brings_noisy_joints_closer_and_keeps_them_on_the_skeleton(hand, method):
    truth, noisy = _noisy_gesture(hand, "pinch", 60, seed=5)
    true_joints = hand.joints(torch.as_tensor(truth)).numpy()
    records = _records(hand, noisy)
    before = json.dumps(records)
    smoothed = smooth_records(records, method, hand)
    assert json.dumps(records) == before  # the input is not modified
    joints = np.array([r["joints"] for r in smoothed])
    raw_error = np.linalg.norm(np.array([r["joints"] for r in records]) - true_joints, axis=-1).mean()
    assert np.linalg.norm(joints - true_joints, axis=-1).mean() < 0.75 * raw_error
    # The joints are the hand's joints of the smoothed states (so bone lengths are kept).
    states = torch.tensor([r["state"] for r in smoothed], dtype=torch.float64)
    np.testing.assert_allclose(joints, hand.joints(states).numpy(), rtol=0, atol=1e-9)
    assert all(s["cost"] == r["cost"] and s["frame"] == r["frame"] for s, r in zip(smoothed, records))


@pytest.mark.parametrize("method", SMOOTHERS)
def test_untracked_frames_are_kept_and_do_not_leak_into_their_neighbours(hand, method):
    _, noisy = _noisy_gesture(hand, "fist", 40, seed=6)
    tracked = [True] * 40
    tracked[17] = tracked[18] = False
    carried = noisy.copy()
    carried[17:19] = noisy[16] + 50.0  # a wild carried pose: would drag its neighbours if it leaked
    records = _records(hand, carried, tracked)
    smoothed = smooth_records(records, method, hand)
    assert smoothed[17] == records[17] and smoothed[18] == records[18]
    first, second = smooth_records(records[:17], method, hand), smooth_records(records[19:], method, hand)
    assert smoothed[:17] == first and smoothed[19:] == second  # each tracked run smoothed on its own


def test_savgol_leaves_a_run_too_short_to_fit_and_shrinks_the_window_for_short_ones(hand):
    _, noisy = _noisy_gesture(hand, "fist", 9, seed=7)
    tracked = [True, True, True, False, True, True, True, True, True]
    records = _records(hand, noisy, tracked)
    smoothed = smooth_records(records, "savgol", hand, window=11, order=2)
    assert smoothed[:3] == records[:3]  # 3 frames: window 3 = order + 1, nothing to smooth
    np.testing.assert_allclose([r["state"] for r in smoothed[4:]],
                               savitzky_golay(noisy[4:], window=5, order=2), rtol=0, atol=1e-12)


def test_smooth_records_refuses_unknown_methods_and_parameters(hand):
    records = _records(hand, hand.rest_state(3, dtype=torch.float64).numpy())
    with pytest.raises(SmoothingError, match="unknown smoothing method 'kalman'"):
        smooth_records(records, "kalman", hand)
    with pytest.raises(SmoothingError, match="unknown parameter"):
        smooth_records(records, "savgol", hand, beta=1.0)
    with pytest.raises(SmoothingError, match="window"):
        smooth_records(records, "savgol", hand, window=4)
    with pytest.raises(SmoothingError, match="26 values"):
        smooth_records([dict(records[0], state=[0.0] * 5)], "one-euro", hand)


# ------------------------------------------------------------------------------------ files
def _write_run(out, records):
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "poses.jsonl"), "w") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")
    with open(os.path.join(out, "run.json"), "w") as f:
        json.dump({"format": "torchconic-run", "version": 1, "data": out, "hand": None}, f)


@pytest.mark.parametrize("method", SMOOTHERS)
def test_write_smoothed_poses_writes_beside_and_never_changes_poses(hand, tmp_path, method):
    out = str(tmp_path / "run")
    _, noisy = _noisy_gesture(hand, "wave", 30, seed=8)
    records = _records(hand, noisy)
    _write_run(out, records)
    poses = os.path.join(out, "poses.jsonl")
    with open(poses, "ab") as f:
        f.write(b'{"frame": "0000')  # a fit still running: the partial last line is left out
    with open(poses, "rb") as f:
        raw = f.read()
    path = write_smoothed_poses(out, method)
    assert path == smoothed_poses_path(out, method) == os.path.join(out, f"poses_smoothed.{method}.jsonl")
    with open(poses, "rb") as f:
        assert f.read() == raw
    read, dropped = read_records(path, POSE_KEYS)
    assert not dropped and read == smooth_records(records, method, hand)
    assert write_smoothed_poses(out, method, hand, **({"window": 5} if method == "savgol" else {"beta": 0.0}))
    assert read_records(path, POSE_KEYS)[0] != read  # replaced with the new parameters


def test_write_smoothed_poses_errors_name_the_file(tmp_path):
    out = str(tmp_path / "run")
    os.makedirs(out)
    with pytest.raises(SmoothingError, match=r"poses\.jsonl: no such file"):
        write_smoothed_poses(out, "savgol")
    open(os.path.join(out, "poses.jsonl"), "w").close()
    with pytest.raises(SmoothingError, match=r"poses\.jsonl: no poses to smooth"):
        write_smoothed_poses(out, "savgol")
    with pytest.raises(SmoothingError, match="unknown smoothing method"):
        write_smoothed_poses(out, "median")
    assert not os.path.exists(smoothed_poses_path(out, "savgol"))
