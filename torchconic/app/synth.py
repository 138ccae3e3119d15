"""Synthetic tracking sequences (the paper's simulated experiments, section 5) written as a data folder.

:func:`synthesize` renders a gesture (:mod:`torchconic.app.gestures`) of the hand from N cameras
placed around it (:func:`~torchconic.cameras.demo_cameras`, palm view first) and writes the data
layout of :mod:`torchconic.app.dataset`, plus ``ground_truth.jsonl`` and ``synth.json``:

* without ``binary``: the model's alpha field, ``round(255 * alpha)`` (the paper's "purely
  simulated" data, which the model can explain exactly);
* with ``binary``: masks, 255 where ``alpha > 0`` (the paper's "semi-realistic" data).

``noise = sigma`` adds zero-mean Gaussian noise of standard deviation ``sigma`` (intensity units,
1 = white) to every pixel, clipped to [0, 1]; binary images are then thresholded at 1/2 again, so
each pixel flips with probability ``Phi(-1 / (2 sigma))`` (0.6% for sigma = 0.2).
``seed`` seeds the noise and the hand's placement: the whole sequence is moved by a random offset
of up to 15 mm per axis and the wrist turned by up to 0.04 (half-angle radians, about 4.6 degrees)
per axis, so that the tracker's automatic first-frame placement is exercised.
"""
from __future__ import annotations

import json
import math
import os
import shutil
from typing import Any, Dict, Optional, Tuple

import numpy as np
import torch

from ..cameras import demo_cameras
from ..errors import TorchconicError
from ..jsonfile import shown
from ..renderer import SilhouetteRenderer
from ..rotations import rotvec_to_quat
from .dataset import DataError, read_synth_info, write_image
from .gestures import gesture_states
from .poses import append_record

__all__ = ["kept_apart", "random_trajectory", "recovery_trials", "synthesize"]

MAX_OFFSET_MM = 15.0
MAX_TURN = 0.04


def _prepare_folder(out: str, overwrite: bool) -> None:
    """Refuse a non-empty ``out`` unless ``overwrite`` and it holds a previous synthetic sequence."""
    if not os.path.exists(out):
        return
    if not os.path.isdir(out):
        raise DataError(f"{out}: exists and is not a folder")
    if not os.listdir(out):
        return
    info_path = os.path.join(out, "synth.json")
    if not os.path.exists(info_path):
        raise DataError(f"{out}: folder is not empty and holds no synthetic sequence (no synth.json); "
                        "choose another output folder")
    if not overwrite:
        raise DataError(f"{out}: already holds a synthetic sequence; use --overwrite to replace it")
    cameras = read_synth_info(out).get("cameras", [])
    # These folders are deleted: only plain names inside out, never "..", "/x" or "a/b".
    if not (isinstance(cameras, list) and all(isinstance(name, str) and name not in ("", ".", "..")
                                              and os.path.basename(name) == name for name in cameras)):
        raise DataError(f"{info_path}: cameras: expected a list of camera folder names, got {shown(cameras)}")
    for name in cameras:
        if os.path.isdir(os.path.join(out, name)):
            shutil.rmtree(os.path.join(out, name))
    for name in ("cameras.json", "ground_truth.jsonl", "synth.json"):
        if os.path.exists(os.path.join(out, name)):
            os.remove(os.path.join(out, name))


def _place(states: torch.Tensor, hand, rng: np.random.Generator) -> torch.Tensor:
    """Move the whole sequence by one random root offset and wrist turn."""
    root = hand.root_mask().nonzero().flatten()
    offset = torch.zeros(hand.num_dof, dtype=states.dtype)
    offset[root[:3]] = torch.as_tensor(rng.uniform(-MAX_OFFSET_MM, MAX_OFFSET_MM, 3), dtype=states.dtype)
    offset[root[3:]] = torch.as_tensor(rng.uniform(-MAX_TURN, MAX_TURN, len(root) - 3), dtype=states.dtype)
    return states + offset


def synthesize(out: str, hand, gesture: str, num_cameras: int, num_frames: int, image_size: Tuple[int, int],
               binary: bool = False, noise: float = 0.0, seed: int = 0, hand_file: Optional[str] = None,
               overwrite: bool = False, batch_size: int = 8) -> Dict[str, Any]:
    """Render a gesture and write it as a data folder.

    Args:
        out: the data folder to write (created; an existing one is refused unless ``overwrite``
            and it was written by this function).
        hand: the :class:`~torchconic.hand.HandModel`.
        gesture: a name of :func:`~torchconic.app.gestures.gesture_names`.
        num_cameras, num_frames: >= 1.
        image_size: (H, W).
        binary, noise, seed: see the module docstring.
        hand_file: recorded in ``synth.json`` (None: the built-in hand).

    Returns:
        the ``synth.json`` entries.
    """
    if num_cameras < 1 or num_frames < 1:
        raise TorchconicError(f"need at least one camera and one frame, got {num_cameras} and {num_frames}")
    if not noise >= 0:
        raise TorchconicError(f"noise must be >= 0, got {noise}")
    states = gesture_states(hand, gesture, num_frames)
    _prepare_folder(out, overwrite)
    rng = np.random.default_rng(seed)
    states = _place(states, hand, rng)
    cameras = demo_cameras(num_cameras, image_size)
    renderer = SilhouetteRenderer(hand, cameras)
    frames = [f"{k:06d}" for k in range(num_frames)]
    for name in cameras.names:
        os.makedirs(os.path.join(out, name), exist_ok=True)
    cameras.save(os.path.join(out, "cameras.json"))
    with open(os.path.join(out, "ground_truth.jsonl"), "w", encoding="utf-8") as truth:
        for start in range(0, num_frames, batch_size):
            x = states[start:start + batch_size]
            with torch.no_grad():
                images = renderer(x).numpy()  # (b, C, H, W)
            joints = hand.joints(x)
            for k in range(x.shape[0]):
                frame = frames[start + k]
                for c, name in enumerate(cameras.names):
                    image = (images[k, c] > 0).astype(np.float64) if binary else images[k, c]
                    if noise > 0:
                        image = np.clip(image + rng.normal(0.0, noise, image.shape), 0.0, 1.0)
                        if binary:
                            image = (image > 0.5).astype(np.float64)
                    write_image(os.path.join(out, name, f"{frame}.png"), np.rint(image * 255).astype(np.uint8))
                append_record(truth, {"frame": frame, "state": x[k].tolist(), "joints": joints[k].tolist()})
    info = {"format": "torchconic-synth", "version": 1, "images": "mask" if binary else "field",
            "gesture": gesture, "frames": num_frames, "cameras": cameras.names,
            "width": image_size[1], "height": image_size[0], "noise": noise, "seed": seed,
            "hand": None if hand_file is None else os.path.abspath(hand_file)}
    with open(os.path.join(out, "synth.json"), "w", encoding="utf-8") as f:
        json.dump(info, f, indent=1)
        f.write("\n")
    return info


def recovery_trials(hand, num: int, seed: int, rot_deg: float = 4.0, pos_mm: float = 4.0,
                    dtype: torch.dtype = torch.float64) -> Tuple[torch.Tensor, torch.Tensor]:
    """Random true poses and perturbed starts, for recovery tests and basin studies.

    True poses: every rotation parameter uniform in [-0.3, 0.3] (half-angle units, up to
    +-34 degrees per axis), the root within +-10 mm of the rest position. Starts: up to
    ``rot_deg`` degrees of rotation angle per rotation parameter (``|dx| <= rot_deg / 2``,
    the angle being ``2|x|``) and ``pos_mm`` mm per position coordinate.

    Returns:
        truth (num, D) and init (num, D).
    """
    gen = torch.Generator().manual_seed(seed)
    D = hand.num_dof
    truth = hand.rest_state(num, dtype=dtype)
    truth[:, 3:] = torch.rand(num, D - 3, generator=gen, dtype=dtype) * 0.6 - 0.3
    truth[:, :3] += torch.rand(num, 3, generator=gen, dtype=dtype) * 20 - 10
    init = truth.clone()
    init[:, 3:] += (torch.rand(num, D - 3, generator=gen, dtype=dtype) * 2 - 1) * math.radians(rot_deg) / 2
    init[:, :3] += (torch.rand(num, 3, generator=gen, dtype=dtype) * 2 - 1) * pos_mm
    return truth, init


def _phases(num: int, frames: int, rng: np.random.Generator, rate=1.0, scale: float = 1.0) -> np.ndarray:
    """(frames, num) smooth random phases ``phi0 + rate (s + sin(w s + psi) / (2 w))`` at ``s = scale * frame``:
    each phase advances at between 0.5 and 1.5 times ``rate`` (per unit of ``s``; ``rate`` a scalar or
    (num,)), and ``scale`` runs the same motion faster or slower."""
    s = scale * np.arange(frames, dtype=np.float64)[:, None]
    phi0, psi = rng.uniform(0, 2 * math.pi, (2, num))
    w = rng.uniform(0.05, 0.2, num)
    return phi0 + rate * (s + np.sin(w * s + psi) / (2 * w))


def _rescaled(values, speed_of, target: float) -> np.ndarray:
    """Run ``values(k)`` (a sequence at time scale ``k``) with the ``k`` that makes its mean speed ``target``:
    the speed of ``values(k)`` is ``k`` times that of ``values(1)``, the motion's shape the same."""
    measured = speed_of(values(1.0))
    return values(target / measured if measured > 0 else 0.0)


def random_trajectory(hand, num_frames: int, wrist_deg: float = 5.0, seed: int = 0,
                      dtype: torch.dtype = torch.float64, penetration_mm: Optional[float] = None) -> torch.Tensor:
    """Random smooth motion of the whole hand within its joint limits (for robustness measurements).

    * the root turns by ``wrist_deg`` degrees per frame on average (each rotation entry swings
      smoothly through +-0.5 half-angle radians, +-57 degrees, around a random orientation of up
      to +-0.3 per entry) and moves ``1.2 * wrist_deg`` mm per frame on average (within +-40 mm
      per axis of the rest position); "on average" approximately: the motion's time scale is
      set from its mean speed at unit scale, which is not exactly proportional to the scale
      (measured over 30 frames: 2.2-2.7 degrees per frame for 2, 4.8-5.1 for 5, 9.5-9.9 for 10);
    * every finger entry with finite limits sweeps smoothly between them, at up to ``1.6 * wrist_deg``
      degrees of joint angle per frame (so ``wrist_deg = 5``: the issue's "brisk" motion, about
      5 deg/frame of wrist turn, 6 mm/frame and 8 deg/frame per finger joint).

    Every entry's phase advances at a rate that varies smoothly between half and 1.5 times its
    mean, so motion speeds up and slows down; ``seed`` fixes everything.

    The fingers sweep their limits independently, so they pass through each other and the thumb
    through the palm (measured with :class:`~torchconic.priors.Interpenetration`: over 5 mm of
    overlap on half the frames at 5 deg/frame, up to 22 mm), poses no hand takes, in which a hidden
    finger is explained by many poses. With ``penetration_mm`` a finger stops where it would touch
    another part instead (:func:`kept_apart`): no pair of the prior's proxy spheres then overlaps by
    more than ``penetration_mm`` (to within 0.02 mm) beyond the rest pose's own overlaps.

    Returns:
        (num_frames, D) states.
    """
    if num_frames < 1 or not wrist_deg >= 0:
        raise TorchconicError(f"need num_frames >= 1 and wrist_deg >= 0, got {num_frames} and {wrist_deg}")
    if penetration_mm is not None and not (math.isfinite(penetration_mm) and penetration_mm >= 0):
        raise TorchconicError(f"penetration_mm must be None or a finite number >= 0, got {penetration_mm!r}")
    rng = np.random.default_rng(seed)
    root = hand.root_mask().numpy()
    lower, upper = (v.numpy() for v in hand.joint_limits(torch.float64, "cpu"))
    x = np.repeat(hand.rest_state(1, dtype=torch.float64).numpy(), num_frames, 0)
    position, rotation = np.flatnonzero(root)[:3], np.flatnonzero(root)[3:]
    fingers = np.flatnonzero(~root & np.isfinite(lower) & np.isfinite(upper))

    base = x[0, rotation] + rng.uniform(-0.3, 0.3, len(rotation))
    turn_phase = rng.integers(1 << 31)

    def turns(k: float) -> np.ndarray:
        return base + 0.5 * np.sin(_phases(len(rotation), num_frames, np.random.default_rng(turn_phase), 0.1, k))

    def angle_per_frame(r: np.ndarray) -> float:
        if len(r) < 2:
            return 0.0
        full = np.zeros((len(r), 3))
        full[:, :r.shape[1]] = r  # a root with fewer than 3 rotation entries: the rest stay 0
        q = rotvec_to_quat(torch.as_tensor(full)).numpy()
        return float(np.degrees(2 * np.arccos(np.clip(np.abs((q[1:] * q[:-1]).sum(-1)), 0, 1))).mean())

    x[:, rotation] = _rescaled(turns, angle_per_frame, wrist_deg)
    shift_phase = rng.integers(1 << 31)

    def shifts(k: float) -> np.ndarray:
        return x[0, position] + 40.0 * np.sin(_phases(3, num_frames, np.random.default_rng(shift_phase), 0.1, k))

    x[:, position] = _rescaled(shifts, lambda p: float(np.linalg.norm(np.diff(p, axis=0), axis=1).mean())
                               if len(p) > 1 else 0.0, 1.2 * wrist_deg)
    # Finger entries: lower + (upper - lower)(1 - cos phase) / 2 moves at most (upper - lower) / 2 per
    # radian of phase, and the phase at most 1.5 times its mean rate; the joint angle is twice the entry.
    span = upper[fingers] - lower[fingers]
    rate = np.radians(1.6 * wrist_deg) / 2 / (np.maximum(span, 1e-9) / 2 * 1.5)
    x[:, fingers] = lower[fingers] + span * (1 - np.cos(_phases(len(fingers), num_frames, rng, rate))) / 2
    x = torch.as_tensor(x, dtype=torch.float64)
    if penetration_mm is not None:
        x = kept_apart(hand, x, penetration_mm)
    return x.to(dtype)


@torch.no_grad()
def kept_apart(hand, states: torch.Tensor, penetration_mm: float = 1.0, max_halvings: int = 8) -> torch.Tensor:
    """A sequence whose fingers stop where they would pass into another part of the hand.

    Each frame moves every finger from the previous frame's pose towards its pose in ``states``
    by at most the largest step any frame of ``states`` takes in that entry (so no entry moves
    faster than in ``states``, and a finger held back catches up at that speed once free). A
    finger whose proxy spheres (:class:`~torchconic.priors.Interpenetration`, weight 1: mm) would
    then overlap those of another part (another finger, or the palm) by more than
    ``penetration_mm`` beyond the rest pose's own overlaps has its step halved, up to
    ``max_halvings`` times, and then stays where it was: a contact. The root follows ``states``
    exactly (the overlaps do not depend on it). The first frame is reached from the rest pose the
    same way (the rest pose has no such overlap). A frame gets ``max_halvings + 2`` rounds of
    halving; contacts still unresolved then (a chain of fingers pushing each other) keep their
    overlap, and the following frames start from it: measured over seeds 0-11 of
    :func:`random_trajectory` at 2, 5 and 10 deg/frame (40 frames), six sequences exceed
    ``penetration_mm = 1`` by at most 0.02 mm.

    Args:
        hand: the :class:`~torchconic.hand.HandModel`.
        states: (F, D) float64 states (e.g. of :func:`random_trajectory`).
        penetration_mm: the overlap allowed between parts, mm.
        max_halvings: halvings of a finger's step before it stays.

    Returns:
        (F, D) float64 states: the root entries those of ``states``, the fingers held apart.
    """
    from ..multistart import finger_groups
    from ..priors import Interpenetration, part_of_bones

    if not (math.isfinite(penetration_mm) and penetration_mm >= 0) or max_halvings < 0:
        raise TorchconicError(f"kept_apart: need a finite penetration_mm >= 0 and max_halvings >= 0, got "
                              f"{penetration_mm!r} and {max_halvings!r}")
    x = states.to(torch.float64).cpu()
    prior = Interpenetration(hand)
    groups = finger_groups(hand)
    if not groups or len(x) == 0:  # nothing that could touch
        return x
    masks = torch.stack(list(groups.values())).to(torch.float64)  # (G, D)
    first_bones = [hand.bone_names.index(name) for name in groups]
    sphere_part = torch.tensor(part_of_bones(hand))[prior.sphere_bone]
    # (P, 2) the finger of each pair's two spheres, -1 for the palm (which never moves)
    part_finger = {bone: g for g, bone in enumerate(first_bones)}
    pair_finger = torch.tensor([[part_finger.get(int(sphere_part[s]), -1) for s in pair] for pair in prior.pairs.tolist()],
                               dtype=torch.long).reshape(-1, 2)
    fingers = masks.sum(0) > 0  # (D,)
    previous = hand.rest_state(1, dtype=torch.float64)[0].cpu()
    # a single frame is reached from the rest pose in one step
    cap = (x[1:] - x[:-1]).abs().amax(0) if len(x) > 1 else (x[0] - previous).abs()
    cap = torch.where(fingers, cap, torch.zeros_like(cap))

    def step(previous: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        move = torch.maximum(torch.minimum(target - previous, cap), -cap)
        scale = torch.ones(len(groups), dtype=torch.float64)
        for halving in range(max_halvings + 2):
            y = torch.where(fingers, previous + (scale @ masks).clamp_max(1) * move, target)
            bad = prior.residuals(y[None])[0] > penetration_mm
            involved = pair_finger[bad].flatten()
            involved = involved[involved >= 0].unique()
            if not len(involved):
                return y
            scale[involved] = 0.0 if halving >= max_halvings else scale[involved] * 0.5
        return y  # the rounds spent: the overlap left stays (an exact bound would change the measured sequences)

    out = torch.empty_like(x)
    # the first frame from the rest pose, in as many steps as its farthest entry needs (and the
    # first frame's own step below); an entry that never moves in ``states`` keeps its rest value
    moving = cap > 0
    gap = (x[0] - previous).abs()[moving] / cap[moving]
    for _ in range(int(min(1000, math.ceil(float(gap.max())))) if len(gap) else 0):
        previous = step(previous, x[0])
    for f in range(len(x)):
        previous = step(previous, x[f])
        out[f] = previous
    return out
