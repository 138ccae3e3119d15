"""Frame-by-frame tracking (paper section 5): silhouettes in, poses out.

:func:`track_sequence` is the tracking policy over any sequence of (C, H, W) silhouettes (a
list, a data folder, a live camera stream): a generator yielding one :class:`FrameFit` per
frame. :func:`track_folder` runs it over a data folder into a run folder (``poses.jsonl``).

Each frame is fitted by Levenberg-Marquardt in two stages (:func:`~torchconic.solvers.fit_staged`):
the 6 root parameters first (``root_iterations``), then all of them (``iterations``), within
the hand's joint limits (``hand.joint_limits()``, the hand file's ``limits``) unless
``limits=False``. The paper started each frame from the previous frame's estimate and stopped
there (:meth:`TrackOptions.paper`, ``torchconic fit --tracker paper``). The default tracker
adds four parts, each measured by ``scripts/robustness.py`` (README, "Robust tracking"):

* **motion model** (``motion="velocity"``): the frame starts from the constant-velocity
  prediction ``2 x[t-1] - x[t-2]`` when its cost (one render) is below the previous pose's;
* **temporal prior** (``temporal``): a residual pulling every entry towards that start, which
  holds what the silhouettes cannot see (:class:`~torchconic.priors.TemporalPrior`);
* **sharp profile** (``sharp_saturation``, then ``fine_saturation``): on binary silhouettes, LM
  on the wide profile (``saturation``, its wide basin) is followed by ``sharp_iterations`` on a
  sharper one and ``fine_iterations`` on a sharper one still, whose cost also judges the frame:
  on the wide profile alone, wrong poses cost less than the truth;
* **recovery** (``recovery``): a frame the loss test flags is fitted again from many starts
  (:meth:`Tracker.recover`: finger re-seeds, root perturbations, earlier good poses, screened
  by cost, the best few refined), which also re-acquires a hand after it was lost; a frame that
  passes the loss test while its agreement fell a little (``finger_check``) gets the cheaper
  finger check (:meth:`Tracker.check`), for a finger drifting away too slowly to be flagged.

Real silhouettes hold the forearm: before a frame is fitted the data beyond the wrist are cut at
the expected pose (``forearm="erase"``, :func:`~torchconic.app.forearm.erase_forearm`), and a good
frame whose data were cut is refined once more on the frame cut afresh at its own fit
(``polish``, :meth:`Tracker.polish`): the cut at the prediction leaves room for the hand's motion,
and the undecided rim it leaves at the wrist pulls the fit up the hand. A suspect frame is refitted
on the frame cut at its own fit (:func:`_recut`; a first frame at its given start), and, still
suspect where that cut erases an arm, with the arm in the model (``arm_refit``,
:meth:`Tracker.arm_refit`): no cut removes an arm seen end-on in front of the hand.

An optional interpenetration prior (``interpenetration``, :class:`~torchconic.priors.Interpenetration`)
keeps fingers out of each other; it is off by default (measured: the synthetic fist's own
thumb passes through the middle finger, so the prior moves it away from the truth).

**First frame.** From the given start (a data folder's ``init.json``) when there is one;
otherwise the rest pose is placed at the silhouettes' visual-hull centre: each camera's
silhouette centroid defines a ray through its centre, and the point nearest to all the rays
(least squares) is where the hand should be. The same construction on the rest pose's own
rendered silhouettes gives where it is, and the root moves by the difference (three rounds, as
perspective makes this slightly non-linear). With one camera the depth stays the rest pose's.
That is ``placement="hull"``: the orientation is the rest pose's (as in the paper, which set it by
hand). The default, ``placement="search"``, finds the orientation (:meth:`Tracker.search`): a
near-uniform set of root orientations (:func:`rotation_candidates`) times three hand shapes
(open, fist, pointing), each placed by the same visual-hull construction and screened by cost
at 1/8 resolution; the best 16 are improved by hill climbing over small turns at 1/4, the
better 8 fitted by LM at 1/2 (each also with open fingers) and the best ``search_starts`` by LM
at full resolution (with one camera it falls back to the hull placement). It is the default as
measured better on seeded turned hands (``scripts/placement.py``, README). The first frame gets
``first_root_iterations`` root iterations.

**Distrust.** Every frame records the starts LM refined (``starts``), the per-camera IoU of
model and data silhouettes (``iou``, one extra render) and the loss test's flag (``suspect``,
:meth:`Tracker.suspect`, after any recovery): a frame still suspect is the one to distrust.

**The whole-sequence refinement** (``smoothness``, :func:`refine_sequence`). The tracked frames
are refitted in windows of :data:`REFINE_WINDOW` at once (:func:`~torchconic.sequence.fit_sequence`:
the judging profile plus a prior on every entry's acceleration), so that frames that pin an entry
again pull it back in the frames before them that left it open. Where the refinement moves a frame
far from its own fit (``retrack``), the frames are tracked again backwards from the refined frame
after them and the window refitted from those fits, kept where its energy is lower
(:meth:`Tracker.retrack`). The tracking carries on from each frame's own fit; the refined poses
come out a window late.

**Empty silhouettes.** A frame where some camera sees no hand is not fitted: it is written
with ``"tracked": false``, the previous pose carried over (its cost is that pose's; before any
frame: the given start or the rest pose), and the next frame starts from it. Until a frame is
tracked, each frame starts as the first one.

**Run folder.** ``OUT/run.json`` records the data folder, the hand and every option that
changes the result; ``OUT/poses.jsonl`` gets one line per frame, flushed and synced as soon
as the frame is done (refined: as soon as its window is). ``resume=True`` continues a run that
stopped (any partial last line is dropped; with the refinement, the lines after the last whole
window too) from its last pose, giving the same poses as an uninterrupted run; an ``OUT`` that
holds a different run is refused unless ``overwrite``.
"""
from __future__ import annotations

import collections
import copy
import dataclasses
import hashlib
import itertools
import json
import logging
import math
import os
import statistics
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Deque, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from .. import cpu_kernel
from ..cameras import Cameras
from ..errors import TorchconicError
from ..jsonfile import read_json
from ..renderer import SilhouetteRenderer
from ..forearm import FOREARM_BONES, with_forearm
from ..hand import HandModel
from ..rotations import rotvec_to_quat
from ..multistart import StartSpread, finger_groups, finger_levels, fit_multistart, sweep_fingers
from ..priors import Interpenetration, PenalizedModel, TemporalPrior
from ..sequence import fit_sequence
from ..solvers import fit_staged
from .dataset import PREFETCH_FRAMES, DataError, Dataset
from .forearm import BAND, MARGIN_MM, erase_forearm, touches_border
from .gestures import gesture_states
from .poses import POSE_KEYS, append_record, read_records, write_records

__all__ = ["FrameFit", "KERNEL_THREADS", "PAPER_TRACKER", "RunError", "TrackHistory", "TrackOptions", "Tracker",
           "hull_centres", "idle_threads", "prepare_run", "read_run",
           "rotation_candidates", "run_description", "run_hand", "track_folder", "track_sequence", "visual_hull_centre"]

log = logging.getLogger(__name__)

BINARY_SATURATION = 0.5  # measured in tests/test_recovery.py: fits binary silhouettes better than 1.0
PLACEMENTS = ("search", "hull")
MOTIONS = ("none", "velocity")
FOREARMS = ("erase", "erase-plane", "erase-border", "none")
FIRST_CUT_SHARE = 0.01  # the first frame: a view is also cut where the cut takes 1% of the image (_erased)
# The fields that make TrackOptions the paper's single-start tracker (TrackOptions.paper).
PAPER_TRACKER = dict(recovery=False, motion="none", temporal=0.0, sharp_saturation=None, fine_saturation=None,
                     interpenetration=0.0, forearm="none", finger_sweep=False, finger_check=None, smoothness=None)
TRACKERS = ("robust", "paper")
RECOVERY_MEMORY = 3  # earlier good poses the recovery also starts from
# The recovery's generated starts: root turns and shifts of the size of a brisk frame's motion,
# and half of them one finger re-seeded to open / half / closed with the rest held (a lost
# finger is the commonest loss: fingers barely interact in the image).
RECOVERY_SPREAD = StartSpread(root_rotation_deg=10.0, root_position_mm=10.0, finger_share=0.5)
SEARCH_SHAPES = ("open", "fist", "point")  # hand shapes of the first-frame search (gestures' end poses)
SEARCH_KEEP = 16  # candidates kept after the search's coarsest screening (half of them after the next)
SEARCH_STEPS = (12.0, 6.0, 3.0)  # degrees: the hill climb's turns
SEARCH_LM = (20, 30)  # the search's LM at 1/2 resolution: root, then all iterations
SEARCH_CHUNK = 256  # candidates per screening render: bounds the memory of a batch of images
SEARCH_RESWEEPS = 3  # the most rounds of the search's last finger sweep (another only after one that helped)
SEARCH_RESWEEP_GAIN = 0.05  # helped: lowered the cost by this share (a finger fixed; not LM polishing the pose)
SEARCH_ALTERNATIVES = 4  # per round of that sweep, the finger re-seeds (finger_levels) refined by LM at 1/fine
# The most threads the search splits its batches over (each a contiguous share of the states; every
# state's result does not depend on its batch, so the result is the same for any count): the
# search is once per sequence, and a second core may be idle then (torch fits on one thread).
# _search_threads() takes fewer on a busy machine, where a split only adds its overhead.
SEARCH_THREADS = 2
# The tracker's LM batches (the search's, the alternative's, the recovery's starts) leave a start out
# of the model's calls once it stopped (FitOptions.compact): the same results, and the search's LM
# took a quarter of its renders for stopped starts (scripts/benchmark.py --search times both).
COMPACT_LM = True
# Tracker.seen: an entry counts as half seen where the data give it this many times the temporal
# prior's information (w^2). Entries the silhouettes pin down get 100-1000 times it at the fit, a
# finger folded over the palm in the closing fist falls below 0.01 times (measured, 3 cameras).
SEEN_INFORMATION = 10.0
# The release (Tracker.release) needs this many cameras. Two views leave poses that explain both
# silhouettes better than the truth (a thumb folded along both lines of sight), and there the prior
# is what holds the truth: measured with 2 cameras, brisk seed 8, the release took a thumb 8-27 mm
# off at a cost below the truth's (README, "The prior released").
RELEASE_CAMERAS = 3
# A suspect frame's refit on its data cut in every view at its fit (_recut) is also kept, still suspect,
# where its mean camera IoU is this much above the fit's. An arm seen end-on in front of the hand covers
# it in that view, no cut removes it and the refit stays suspect, while the cut of the other views' arms
# frees the fit from them (measured, scripts/forearm.py seed 13, 4 cameras: the fingertips 2.44 -> 1.40
# mm mean; README "The forearm").
RECUT_GAIN = 0.02
# Tracker.arm_refit: LM iterations of the modelled arm's two entries alone, from the arm straight on
# (zero: the hand's axis) with the hand held, before the whole fit. Starting them from zero on every
# refit gave the same poses as carrying the last refit's entries on (measured on a first version of
# the refit, scripts/forearm.py's 23 sequences: wrist / fingertips together 1.19 / 1.12 against 1.20 /
# 1.12 times the error without an arm), and keeps a frame's fit a function of its start and data
# alone (a resumed run's too).
ARM_ITERATIONS = 10
# ... and only where the cut at the fit erases at least this share of some view's pixels: an arm
# (which covers several percent of a view at 320x240), not speckle beyond the cut (0.2% of the
# image in scripts/robustness.py's masks) nor the hand's rim that the cut's band halves.
ARM_SHARE = 0.01
# The whole-sequence refinement (TrackOptions.smoothness, refine_sequence): frames fitted together,
# and of them the last REFINE_OVERLAP refitted again with the next window (emitted only then), so
# that every emitted frame had frames after it in its fit.
REFINE_WINDOW = 60
REFINE_OVERLAP = 10
# The refinement's LM stops on a relative fall of its energy below this (the frames' ftol, 1e-3, stopped
# it after about five iterations of ten, before it had moved the frames that needed it: measured,
# brisk 3-camera seeds 4 and 9, 82.5% and 97.5% of the frames within 10 mm against 87.5% and 100%).
SMOOTH_FTOL = 1e-6
# A frame the refinement's step moves by less than this (radians; 0.05 mm of root position) keeps its
# pose in that iteration and is not rendered again (fit_sequence's settle).
SMOOTH_SETTLE = 2e-3
# A backward chain (TrackOptions.retrack) ends at a frame the refinement left within this of its own
# fit (mm, every joint) whose backward fit lands within this of the refined pose: the two agree there.
RETRACK_AGREE_MM = 2.0


class RunError(TorchconicError):
    """The output folder cannot take this run; one line saying why."""


@dataclass(frozen=True)
class TrackOptions:
    """Options that change the tracker's result (all recorded in ``run.json``).

    Attributes:
        iterations: LM iterations of the all-parameter stage, per frame (at most).
        root_iterations: LM iterations of the root-only stage, per frame.
        first_root_iterations: the same for the first tracked frame (it starts further away).
        saturation: the renderer's flat-top profile; None: 0.5 for binary silhouettes (better
            there than the paper's 1.0, see tests/test_recovery.py), 1.0 for field images.
        dtype: ``"float32"`` or ``"float64"`` for the fit.
        silhouette, threshold: how images become silhouettes (:meth:`Dataset.choose_methods`).
        ftol: stop a frame's stage when an accepted step lowers the cost by less than this
            fraction (measured on a 15-frame 3-camera fist at 320x240: 1e-3 gives the same
            errors as 1e-6, 1.93 mm mean, at 2.8 instead of 2.0 frames/s).
        limits: keep the fit within the hand's joint limits (measured on a 40-frame 3-camera fist:
            mean joint error 2.1 mm instead of 2.6, max 26 mm instead of 39, same speed).
        placement: the first frame's start when no ``init.json`` (or ``init``) is given:
            ``"search"``, the global search over the root's orientation (:meth:`Tracker.search`),
            or ``"hull"``, the rest pose moved to the visual-hull centre (:meth:`Tracker.place`).
            Measured by ``scripts/placement.py`` (see the README).
        search_rotations: root orientations the first frame's search screens (times 3 hand
            shapes). With 1024 an orientation is 12 degrees from the nearest on average, at most
            21 (256: 19 and 35); measured
            (``scripts/placement.py --hands 30``, seeds 4242, 2026, 777, 11, 12345): 150 of 150
            turned hands placed with 3 cameras instead of 146 (256; 512: 150), 148 with 4
            instead of 147 (512: 146): with 256 the orientation nearest a hand's often ranked just
            below :data:`SEARCH_KEEP` after the coarse screening, or none was near enough for the
            hill climb to reach.
        reacquire_rotations: the same for re-acquisition's search (``reacquire_after``). Kept at
            256: re-acquisition keeps the pose it finds where that costs less than the frame's
            fit, and with 1024 it found more cheaper wrong poses (``scripts/robustness.py``,
            the robust tracker: seeds 0-7 87.1% -> 86.6% of the frames within 10 mm, brisk
            2-camera seed 1 65% -> 35%; seeds 8-11 the same shares, the worst frame of one
            sequence 128 -> 178 mm; the motions through each other 86.5% -> 86.1%).
        search_starts: hypotheses the search hands to the full-resolution LM.
        search_iterations: that LM's all-parameter iterations (instead of ``iterations``):
            measured on 30 turned hands (``scripts/placement.py --seed 4242``, 320x240), 80
            instead of 30 places 24 instead of 22 (3 cameras) and 22 instead of 20 (4 cameras)
            within 5 mm, in the same time (0.7 s and 0.9 s per first frame).
        suspect_iou, suspect_cost, suspect_window: the loss test (:meth:`Tracker.suspect`): a
            tracked frame is ``"suspect"`` when some camera's IoU is below ``suspect_iou`` or its
            cost exceeds ``suspect_cost`` times the median of the last ``suspect_window`` tracked
            frames that were not suspect; or when its lowest camera IoU is more than
            ``suspect_iou_drop`` below the median of theirs.
        recovery: refit a suspect frame from many starts (:meth:`Tracker.recover`); False is the
            paper's tracker, one start per frame (with ``motion="none"``).
        recovery_starts, recovery_keep: the recovery's screened starts (besides the previous
            and earlier good poses and the prediction) and how many of them LM refines.
        finger_sweep: the recovery also fits the finger sweep's mixes of its starts
            (:meth:`Tracker.sweep`, :func:`~torchconic.multistart.sweep_fingers`: each finger in turn
            from the start, the fit, the earlier good poses, or its flexion at a quarter step of its
            range, the rest held). Measured on 41-frame sequences of fast gestures (a fist in 5
            frames, up to 28 deg/frame per joint: ``scripts/calibration.py``'s motion, 4 cameras, the
            data hand itself): mean joint error 1.75 / 2.63 / 3.21 -> 0.35 / 0.55 / 0.64 mm (seeds
            10-12, where it was chosen); the README has the other figures. False: the recovery
            without it.
        finger_check: a good frame (after a good one) whose lowest camera IoU is more than this
            below the median of the recent good frames' (but not enough to be suspect) gets the
            finger check (:meth:`Tracker.check`): the finger sweep of its fit with single entries
            too, screened at 1/2 resolution, fitted as a frame is, kept where it costs less. A
            finger drifting away a few degrees a frame lowers the IoU too slowly for the loss test
            (measured, ``scripts/robustness.py``'s brisk 3-camera seed 4: the thumb's last joint
            93 degrees off over ten frames, the lowest IoU 0.96-0.97 -> 0.92, never 0.03 below the
            recent median; with the check, brisk 3 cameras over seeds 0-7 90.3% -> 94.7% of frames
            within 10 mm, README "Robust tracking"). None: no check (the paper's tracker, and the
            default before it).
        reseed: the finger check also fits, as one batch, each finger's re-seed of lowest cost
            (:meth:`Tracker.reseeds`: the finger at each flexion level of the sweep, its spread as
            it is and at rest, screened at 1/2 resolution) and keeps the best where its silhouette
            cost (without the temporal prior, which holds the start) is at least this share below
            that of what the check keeps otherwise. A finger on a wrong branch, its spread at the
            opposite limit, costs less than every re-seed of it, so the sweep (which keeps a lower
            cost only) and LM keep it, while LM from the re-seed nearest the truth reaches it
            (measured, brisk 3-camera seed 14: the little finger 45-91 mm off for 6 frames, found
            on the first of them). The share keeps the fit where a re-seed only trades one
            ambiguous pose for another (a thumb no view sees well: brisk 3-camera seed 4 lost 6
            frames in a row instead of 4 without it). None: no re-seeds (the default before them);
            idle without the finger check.
        reacquire_after: a frame still suspect after its recovery, following this many suspect
            frames in a row or a frame that was not tracked (the hand left the view), also gets
            the first frame's global search (with ``placement="search"``): re-acquisition.
        forearm: ``"erase"``: before each frame is fitted, the silhouettes beyond the hand along
            its forearm direction at the expected pose are erased (:func:`~torchconic.app.forearm.erase_forearm`:
            real silhouettes hold the arm): on binary silhouettes after a good frame, when some
            view's data leave the image outside the hand's grown ellipses (an arm, not the hand's
            own fingers), in every view, else (before any good frame, after a suspect one, field
            images) only in the views where the data beyond the cut reach the image border (on
            the first frame, at its given start, also where the cut takes 1% of the image; data on
            the border count when :data:`~torchconic.app.forearm.BORDER_DEPTH` pixels deep, not speckle);
            a first frame found by the search is refitted once erased at its pose. Each cut also
            takes the arm beside the hand beyond the wrist (``erase_forearm(beside=True)``; the
            fingers get twice the margin; a view that sees the axis edge-on gets only the 0 beyond
            the hand's grown ellipses, all around it), and a suspect frame is refitted once with
            every view cut at its own fit (a suspect first frame with a given start: at that start;
            kept when it then passes the loss test). Nothing is erased for a
            hand with its own forearm (:func:`~torchconic.forearm.with_forearm`).
            ``"erase-plane"``: the half-plane cut alone and no refit at the fit (the default until
            the cut beside the hand and the refit were measured better: ``scripts/forearm.py``,
            README). ``"erase-border"``: the half-plane and the border rule always (the default
            before that). ``"none"``: the data as it is.
        motion: where a frame's LM starts: ``"none"``, the previous frame's pose (the paper's
            rule), or ``"velocity"``, the constant-velocity prediction from the last two frames
            (within the joint limits), whichever of the two has the lower cost (one render), and
            only after a frame that was not suspect. Measured by ``scripts/robustness.py`` (README).
        velocity_gain: the share of the last frame's motion that ``"velocity"``'s prediction carries
            on: ``state + velocity_gain * (state - previous)`` (1, the default: constant velocity,
            the poses of before the option to the bit). The temporal prior pulls towards the chosen
            start, so a prediction that carries a finger's drift on in full feeds the drift.
            Measured against 1 on the same masks (``scripts/robustness.py``, README): 0.75 holds
            the 3-camera closing fist (worst joint 14.5 -> 3.7 mm) and keeps the random motions
            of fingers kept apart (seeds 0-7 87.7% -> 88.2% of the frames within 10 mm, seeds 8-11
            88.7% both) but loses where fingers move fastest (through each other: 87.5% -> 83.7%);
            0.9 loses on all three sets, 0.5 on both it was run on.
        unseen_gain: the gain of an entry the last frame's silhouettes do not see, relative to
            ``velocity_gain``: entry ``i`` carries ``velocity_gain * (u + (1 - u) s_i)`` of its last
            step on, ``s_i`` its share seen (:meth:`Tracker.seen`: the information the data give the
            entry at the last fit, against :data:`SEEN_INFORMATION` times the temporal prior's). A
            folded finger's extrapolated step is then damped, a finger the data pin down keeps its
            velocity. 1: every entry at ``velocity_gain`` (the tracker before 0.75 became the
            default). Binary silhouettes with the temporal prior only (without it nothing feeds a
            drift). Measured against 1 (``scripts/robustness.py``'s masks, README): 0.75 holds the
            3-camera closing fist (worst joint 14.5 -> 9.6 mm; 2 / 6 cameras 52.2 / 3.6 -> 60.6 /
            4.1), the demo (0.67 / 22.96 -> 0.36 / 3.79 mm mean / worst) and gains on random motions
            of fingers kept apart (seeds 0-7: 87.7% -> 89.2% of the frames within 10 mm) but loses
            fingers that pass through each other (87.5% -> 84.8%).
        release, release_iterations: each anchored fit (a tracked frame's) refined again for
            ``release_iterations`` of LM on the judging profile without the temporal prior, kept
            where its silhouette cost falls by at least the share ``release`` (:meth:`Tracker.release`):
            a joint that moved while hidden is held back by the prior once it shows again. None (the
            default): no release. Binary silhouettes with the sharp profiles and the temporal prior,
            from :data:`RELEASE_CAMERAS` (3) cameras or more, only. Measured with 0.03 against None
            (README, "The prior released"): brisk 3 cameras 97.5% -> 98.8% of the frames within 10 mm
            (seeds 0-7), seeds 12-15 92.0% against 91.9%, the same on seeds 8-11, for about 18% of the
            tracking rate (the release's 10 iterations run on every frame), so it is not the default.
        polish: with ``forearm="erase"`` on binary silhouettes and the sharp profiles, a frame that
            passed the loss test and whose data the cut at the prediction changed is refined once
            more, on the fine profile, on the frame cut afresh at its own fit with a margin of
            ``polish`` mm and every pixel within the fit's ellipses kept whole
            (:meth:`Tracker.polish`); kept where it passes the loss test too. Not a suspect frame's
            refit at its fit (:func:`_recut`), which was cut there already and judged on that
            cut. The cut at the prediction leaves room for the hand's motion, and so leaves the
            hand's rim near the arm undecided (1/2): there, at the wrist's end of the hand only,
            the profile loses its pull outwards, and the fit sits towards the fingers (measured,
            ``scripts/forearm.py`` seed 10 at its true poses: LM from the truth ends 0.10 mm up the
            hand's axis on data cut at the truth, 0.01 mm after the polish; over its 23 sequences
            the wrist 1.42 -> 1.24 times the error without an arm, README "The forearm"). The fit
            is a frame's own pose, within a fraction of a millimetre, so a small margin spares the
            hand. It costs about a fifth of the rate on frames with an arm. None: no polish (the
            tracker before it).
        arm_refit: with ``forearm="erase"`` on binary silhouettes, a frame still suspect after its
            refit at its own fit (:func:`_recut`), where the cut at its fit erases data (an arm), is
            refitted once with the arm in the model: the hand plus
            :func:`~torchconic.forearm.with_forearm`'s forearm (its defaults: 250 mm, 1.2 times the
            palm's widest radii; 2 more entries, wrist flexion and deviation), on the frame as
            given, from the prediction and the fit (:meth:`Tracker.arm_refit`); kept (the hand's 26
            entries) only where it passes the loss test. No cut removes an arm seen end-on in front
            of the hand, or the arm where the hand's grown ellipses cover it, and those data pull
            the fit onto the arm; modelled, the arm explains its own pixels (measured,
            ``scripts/forearm.py``'s 23 sequences, drawn with that very arm: frames flagged 65 -> 3,
            seed 13's fingertips 3.54 -> 1.12 times the error without an arm, the wrist and
            fingertips together 1.24 / 1.28 -> 1.19 / 1.12 times; README "The forearm"). A user's
            arm is not the model's: with a thinner, shorter or a wider, longer arm in the data it
            changes little (1.18 / 1.21 and 1.46 / 1.53 -> 1.46 / 1.52 times), and keeping it
            also still suspect where it explains the views better (:func:`_recut`'s rule) dragged
            the wider arm's hands (seed 22: the wrist 0.4-0.7 -> 1.2-3.2 mm on seven frames). Its
            cost and IoU are the modelled arm's on the frame as given. A hand
            :func:`~torchconic.forearm.with_forearm` refuses (fingers not along its root bone's +y)
            gets no refit. False: no such refit (the tracker before it).
        smoothness: on binary silhouettes with the sharp profiles, the whole-sequence refinement's
            strength ``s`` (:func:`~torchconic.sequence.fit_sequence`): each window of
            :data:`REFINE_WINDOW` consecutive tracked frames is refitted at once on the judging
            profile, the frames as the tracker cut them, with the prior ``s^2 |W (x_{t-1} - 2 x_t +
            x_{t+1})|^2`` on every entry's acceleration (:func:`refine_sequence`). Where the
            silhouettes leave an entry open, the frame-by-frame fit keeps the pose it reached first
            and the later frames, which pin the entry again, cannot move it back; fitted together,
            they can (measured, ``scripts/robustness.py`` seeds 0-15, brisk motion: 97.2% -> 98.9%
            of the frames within 10 mm with 3 cameras, 99.2% -> 100% with 4; 6 of 147 sequences
            lose, all at 10 deg/frame, whose own acceleration the prior holds back: README "The
            whole-sequence refinement"). The poses then come out up to :data:`REFINE_WINDOW` frames
            late, and cost about 5 ms a frame more. None: no refinement (the tracker before it).
        smooth_iterations: the refinement's LM iterations per window at most (each one batched
            linearisation of the window's frames); most windows stop on their own tolerance long
            before 40, and the hardest gain from the rest (brisk 3-camera seed 4: 87.5% of its frames
            within 10 mm at 10, 100% at 40).
        retrack: the refinement's backward chains (:meth:`Tracker.retrack`): where the refinement
            moves a frame by more than this (mm, some joint) from its own fit, the forward tracking
            kept a wrong pose there that the prior pulls only part of the way back; the frames are
            then tracked again backwards from the refined frame after them, the window refitted from
            those fits, and the refit kept where its energy is lower (measured, ``scripts/robustness.py``
            seeds 0-15, brisk motion, 3 cameras: 98.9% -> 99.8% of the frames within 10 mm, seed 9's
            first six frames 13-27 mm off refined alone; held-out seeds 16-31 99.8% -> 100%; 2
            cameras 89.5% -> 93.2%; 10 deg/frame with 4 cameras 96.1% -> 99.4%; none of the 147
            sequences loses; ``scripts/forearm.py`` seed 9, a thumb lost with the arm in the data,
            whole again: README "Backward chains"). 4 mm is above what the refinement moves frames
            the tracking had right (at most 3.5 mm on those brisk sequences). None: no chains (the
            tracker before them).
        ignore_undecided: where the forearm is erased from binary silhouettes, what refines a frame
            found already (the polish, the whole-sequence refinement: :attr:`Tracker.refiner`)
            leaves the pixels the cut left undecided (1/2) out of its data term
            (``SilhouetteRenderer(undecided=...)``); the IoU counts them for neither already. As data
            of value 1/2 they draw the model's edge onto them, and where the arm bends away from the
            hand's axis the wrist towards the arm (measured, ``scripts/forearm.py`` seed 13: the
            wrist's error along the palm's normal 0.33 mm rms, 0.15 without an arm). The forward
            fits count them: there a finger in the band (seed 9's thumb along the arm) is held by
            nothing else (README "The forearm"). False: counted everywhere (the tracker before).
        interpenetration: weight of the interpenetration prior (:class:`~torchconic.priors.Interpenetration`,
            per mm of overlap) added to the cost; 0 leaves it out.
        sharp_saturation, sharp_iterations: the annealed edge on binary silhouettes: after LM on
            ``saturation``'s wide profile (its wide basin), ``sharp_iterations`` more on the sharper
            ``sharp_saturation`` profile, whose cost also judges the frame (the loss test, the
            recovery, the motion prediction). Measured: at saturation 0.5 the tracker's wrong poses
            cost less than the truth on every lost frame of three seeded sequences, at 0.2 on none
            (``scripts/robustness.py``, README). None: the wide profile alone (the paper's way).
        fine_saturation, fine_iterations: a last annealing stage: ``fine_iterations`` more on the
            sharper still ``fine_saturation`` profile, which then judges the frame instead (after the
            sharp stage, or after the wide one when ``sharp_saturation`` is None). Measured on the
            anatomical hand's closing fist (3 cameras): on the frames the tracker lost at 0.2 every
            wrong pose costs less than the truth at 0.2 and 0.1, and more at 0.05; LM on 0.05 alone,
            without the 0.2 stage, loses other sequences (``scripts/robustness.py``, README).
            None: no such stage.
        temporal: weight of the temporal prior (:class:`~torchconic.priors.TemporalPrior`) towards
            the frame's start (the prediction, or the previous pose), per half-angle radian of a
            rotation entry and per 50 mm of root position, on binary silhouettes; 0 leaves it out.
            Measured and not taken: 60 holds the closing fist's hidden fingertip better (3 cameras:
            worst joint 12.6 -> 11.4 mm with ``scripts/robustness.py``'s masks, 14.4 -> 8.6 mm with
            other speckle) but loses fast motion (10 deg/frame, 4 cameras: 96% -> 61% of frames
            within 10 mm; 2 deg/frame, 4 cameras: 100% -> 96%); 120 loses brisk 2-camera sequences.
    """

    iterations: int = 30
    root_iterations: int = 5
    first_root_iterations: int = 20
    saturation: Optional[float] = None
    dtype: str = "float32"
    silhouette: str = "auto"
    threshold: Optional[float] = None
    limits: bool = True
    ftol: float = 1e-3
    placement: str = "search"
    search_rotations: int = 1024
    reacquire_rotations: int = 256
    search_starts: int = 4
    search_iterations: int = 80
    suspect_iou: float = 0.8
    suspect_cost: float = 3.0
    suspect_window: int = 10
    suspect_iou_drop: float = 0.03
    recovery: bool = True
    recovery_starts: int = 32
    recovery_keep: int = 4
    finger_sweep: bool = True
    finger_check: Optional[float] = 0.01
    reseed: Optional[float] = 0.03
    motion: str = "velocity"
    velocity_gain: float = 1.0
    unseen_gain: float = 0.75
    interpenetration: float = 0.0
    sharp_saturation: Optional[float] = 0.2
    sharp_iterations: int = 10
    fine_saturation: Optional[float] = 0.05
    fine_iterations: int = 20
    reacquire_after: int = 5
    forearm: str = "erase"
    temporal: float = 30.0
    release: Optional[float] = None
    release_iterations: int = 10
    polish: Optional[float] = 5.0
    arm_refit: bool = True
    smoothness: Optional[float] = 100.0
    smooth_iterations: int = 40
    retrack: Optional[float] = 4.0
    ignore_undecided: bool = True

    @classmethod
    def paper(cls, **options) -> "TrackOptions":
        """The paper's tracker (section 5): one LM start per frame from the previous pose, the wide
        profile alone, no motion model, priors or recovery (``torchconic fit --tracker paper``);
        ``options`` override fields as for the constructor."""
        return cls(**{**PAPER_TRACKER, **options})

    def __post_init__(self) -> None:
        """Raises :class:`~torchconic.errors.TorchconicError` for a negative iteration count, a saturation
        outside (0, 1], an unknown dtype or placement, or a search or loss test without candidates."""
        for name in ("iterations", "root_iterations", "first_root_iterations", "sharp_iterations", "fine_iterations"):
            if getattr(self, name) < 0:
                raise TorchconicError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("search_rotations", "reacquire_rotations", "search_starts", "search_iterations",
                     "suspect_window", "recovery_starts", "recovery_keep", "reacquire_after"):
            if getattr(self, name) < 1:
                raise TorchconicError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.recovery_keep > self.recovery_starts:
            raise TorchconicError(f"recovery_keep ({self.recovery_keep}) must be <= recovery_starts "
                                  f"({self.recovery_starts})")
        if self.finger_check is not None and not (math.isfinite(self.finger_check) and self.finger_check >= 0):
            raise TorchconicError(f"finger_check must be None or a finite IoU drop >= 0, got {self.finger_check}")
        if self.reseed is not None and not 0 < self.reseed < 1:  # NaN fails too
            raise TorchconicError(f"reseed must be None or a share in (0, 1), got {self.reseed}")
        if not (math.isfinite(self.velocity_gain) and self.velocity_gain >= 0):
            raise TorchconicError(f"velocity_gain must be a finite share >= 0, got {self.velocity_gain}")
        if not 0 <= self.unseen_gain <= 1:  # NaN fails too
            raise TorchconicError(f"unseen_gain must be a share in [0, 1], got {self.unseen_gain}")
        if self.release is not None and not 0 < self.release < 1:  # NaN fails too
            raise TorchconicError(f"release must be None or a share in (0, 1), got {self.release}")
        if self.polish is not None and not (math.isfinite(self.polish) and self.polish >= 0):
            raise TorchconicError(f"polish must be None or a finite margin >= 0 (mm), got {self.polish}")
        if not isinstance(self.arm_refit, bool):
            raise TorchconicError(f"arm_refit must be True or False, got {self.arm_refit!r}")
        if self.smoothness is not None and not (math.isfinite(self.smoothness) and self.smoothness > 0):
            raise TorchconicError(f"smoothness must be None or a finite weight > 0, got {self.smoothness}")
        if self.smooth_iterations < 1:
            raise TorchconicError(f"smooth_iterations must be >= 1, got {self.smooth_iterations}")
        if self.retrack is not None and not (math.isfinite(self.retrack) and self.retrack > 0):
            raise TorchconicError(f"retrack must be None or a finite distance > 0 (mm), got {self.retrack}")
        if self.release_iterations < 1:
            raise TorchconicError(f"release_iterations must be >= 1, got {self.release_iterations}")
        if not (math.isfinite(self.temporal) and self.temporal >= 0):
            raise TorchconicError(f"temporal must be a finite weight >= 0, got {self.temporal}")
        if not (math.isfinite(self.interpenetration) and self.interpenetration >= 0):
            raise TorchconicError(f"interpenetration must be a finite weight >= 0, got {self.interpenetration}")
        if self.forearm not in FOREARMS:
            raise TorchconicError(f"forearm must be one of {', '.join(FOREARMS)}, got {self.forearm!r}")
        if self.motion not in MOTIONS:
            raise TorchconicError(f"motion must be one of {', '.join(MOTIONS)}, got {self.motion!r}")
        if self.placement not in PLACEMENTS:
            raise TorchconicError(f"placement must be one of {', '.join(PLACEMENTS)}, got {self.placement!r}")
        for name in ("sharp_saturation", "fine_saturation"):
            value = getattr(self, name)
            if value is not None and not 0 < value <= 1:
                raise TorchconicError(f"{name} must be in (0, 1] or None, got {value}")
        if self.saturation is not None and not 0 < self.saturation <= 1:
            raise TorchconicError(f"saturation must be in (0, 1], got {self.saturation}")
        if self.dtype not in ("float32", "float64"):
            raise TorchconicError(f"dtype must be float32 or float64, got {self.dtype!r}")


@dataclass
class FrameFit:
    """One frame's outcome.

    Attributes:
        state: (1, D) the frame's pose, on the tracker's device and dtype.
        cost: the fit's final cost (an untracked frame: the carried pose's cost against its target).
        iterations: LM iterations (0 when not tracked).
        converged: whether the last stage converged.
        tracked: False for a frame not fitted because some camera's silhouette is empty.
        empty: the cameras (indices) whose silhouette is empty.
        starts: how many starts LM refined for the frame (1 from the previous pose, ``search_starts``
            plus the finger sweep's (or the recovery's) for a searched first frame, more after a
            recovery, 0 when not tracked).
        iou: per camera (C,), intersection over union of the model's silhouette (alpha > 0) at
            ``state`` and the data's (> 0.5); 1 where both are empty.
        suspect: the loss test (:meth:`Tracker.suspect`) flags the frame; False when not tracked.
        seen: per state entry (D,), the share of it the frame's silhouettes see at ``state``
            (:meth:`Tracker.seen`), which sets the next prediction's per-entry gain; () when the
            options do not weigh it (``unseen_gain`` 1, the default) or the frame was not tracked.
        tracked_state: (1, D) after the whole-sequence refinement (:func:`refine_sequence`), the
            frame's own fit, which the tracking carried on from (``state`` is then the refined
            pose, ``cost`` and ``iou`` its own); None for a frame not refined.
        seconds: the time the tracker spent on the frame (from the end of the frame before:
            waiting for its silhouettes and fitting it), plus its share of its window's refinement.
    """

    state: torch.Tensor
    cost: float
    iterations: int
    converged: bool
    tracked: bool
    empty: Tuple[int, ...] = ()
    starts: int = 1
    iou: Tuple[float, ...] = ()
    suspect: bool = False
    seen: Tuple[float, ...] = ()
    tracked_state: Optional[torch.Tensor] = None
    seconds: float = 0.0


def rotation_candidates(count: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """A deterministic near-uniform set of ``count`` rotations (a super-Fibonacci spiral, Alexa 2022).

    Returns:
        (count, 3) half-angle rotation vectors (the state's convention, norm <= pi/2): the
        quaternions ``q`` and ``-q`` are one rotation, so each is taken with ``q0 >= 0``.
    """
    phi, psi = math.sqrt(2.0), 1.533751168755204288118041
    s = torch.arange(count, dtype=torch.float64) + 0.5
    r, R = torch.sqrt(s / count), torch.sqrt(1.0 - s / count)
    alpha, beta = 2 * math.pi * s / phi, 2 * math.pi * s / psi
    q = torch.stack([r * torch.sin(alpha), r * torch.cos(alpha), R * torch.sin(beta), R * torch.cos(beta)], -1)
    q = q * torch.where(q[:, :1] < 0, -1.0, 1.0)
    v = q[:, 1:]
    norm = v.norm(dim=-1, keepdim=True)
    half = torch.atan2(norm, q[:, :1])  # in [0, pi/2]
    return (v * torch.where(norm > 0, half / norm.clamp_min(1e-300), torch.zeros_like(norm))).to(dtype)


def _centroid_rays(cameras: Cameras, silhouettes: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Each camera's ray through its silhouette centroid, for B sets of silhouettes (B, C, H, W).

    Returns:
        rays (B, C, 3) float64 world directions (unnormalised, camera z = 1) and seen (B, C) bool
        (the camera's silhouette has mass; its ray is meaningless otherwise).
    """
    H, W = silhouettes.shape[-2:]
    # A mask's column and row counts are exact in float32 (each <= H or W < 2**24), and float32
    # halves the copy and the sums of the search's batches of masks (measured: 5.6 -> 3 ms for
    # 256 x 4 masks of 40x30): the same float64 values as summing float64 ones.
    exact = silhouettes.dtype == torch.bool and max(H, W) < 2 ** 24
    sil = silhouettes.detach().to("cpu", torch.float32 if exact else torch.float64)
    columns, rows = sil.sum(-2).double(), sil.sum(-1).double()  # (B, C, W), (B, C, H)
    mass = rows.sum(-1)
    safe = mass.clamp_min(1e-300)
    u = (columns * torch.arange(W, dtype=torch.float64)).sum(-1) / safe  # eq. pixel (i, j) at (u, v) = (j, i)
    v = (rows * torch.arange(H, dtype=torch.float64)).sum(-1) / safe
    K, R = cameras.K.detach().cpu().double(), cameras.R.detach().cpu().double()
    pixels = torch.stack([u, v, torch.ones_like(u)], -1)  # (B, C, 3)
    rays = torch.einsum("cji,cjk,bck->bci", R, torch.linalg.inv(K), pixels)
    return rays, mass > 0


def hull_centres(cameras: Cameras, silhouettes: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """:func:`visual_hull_centre` of B sets of silhouettes (B, C, H, W) at once (no depth fallback).

    Returns:
        (B, 3) float64 points and (B,) bool: whether the rays fix the point (two or more cameras
        see something, not all along one line); the point is 0 where they do not.
    """
    rays, seen = _centroid_rays(cameras, silhouettes)
    d = rays / rays.norm(dim=-1, keepdim=True)
    P = (torch.eye(3, dtype=torch.float64) - d[..., :, None] * d[..., None, :]) * seen[..., None, None]
    A = P.sum(1)
    b = (P @ cameras.centers().detach().cpu().double()[None, :, :, None]).sum(1)[..., 0]
    used = seen.sum(-1)
    ok = (used >= 2) & (torch.linalg.eigvalsh(A)[:, 0] > 1e-6 * used)
    eye = torch.eye(3, dtype=torch.float64).expand_as(A)
    point = torch.linalg.solve(torch.where(ok[:, None, None], A, eye), b)
    return torch.where(ok[:, None], point, torch.zeros_like(point)), ok


def visual_hull_centre(cameras: Cameras, silhouettes: torch.Tensor,
                       depths: Optional[torch.Tensor] = None) -> Optional[torch.Tensor]:
    """The point nearest (least squares) to the rays through each camera's silhouette centroid.

    Args:
        cameras: C cameras.
        silhouettes: (C, H, W) weights (binary or field), >= 0.
        depths: optional (C,) depths (along each optical axis) used when the rays do not fix a point
            (one usable camera): the point is then on the first usable ray at that depth.

    Returns:
        (3,) float64 world point in mm, or None when no camera sees anything (or one does and no
        ``depths`` were given).
    """
    point, ok = hull_centres(cameras, silhouettes[None])
    if ok[0]:
        return point[0]
    rays, seen = _centroid_rays(cameras, silhouettes[None])
    if depths is None or not seen.any():
        return None
    c = int(seen[0].nonzero()[0])
    ray = rays[0, c]
    R = cameras.R.detach().cpu().double()
    return cameras.centers().detach().cpu().double()[c] + ray * (depths[c] / (R[c] @ ray)[2])


class Tracker:
    """Fits one frame at a time (see the module docstring).

    Args:
        hand: the :class:`~torchconic.hand.HandModel`; the tracker fits a copy on ``device``
            (``self.hand``), so the caller's hand stays where it is.
        cameras: the data's cameras.
        options: :class:`TrackOptions`.
        binary: whether the silhouettes are binary (picks the default saturation).
        device: ``"cpu"`` or ``"cuda"``.
    """

    def __init__(self, hand, cameras: Cameras, options: TrackOptions, binary: bool = True, device="cpu"):
        self.options, self.binary = options, binary
        # A hand with its own forearm explains the arm; the 26-DOF hand gets it erased from the data.
        self.erases_forearm = options.forearm != "none" and not any(b in hand.bone_names for b in FOREARM_BONES)
        self.dtype = getattr(torch, options.dtype)
        self.device = torch.device(device)
        # nn.Module.to moves in place: a copy keeps the caller's hand (and its buffers) untouched.
        self.hand = copy.deepcopy(hand).to(self.device)
        self.cameras = cameras.to(self.device, self.dtype)
        self.saturation = options.saturation if options.saturation is not None else (
            BINARY_SATURATION if binary else 1.0)
        self.renderer = SilhouetteRenderer(self.hand, self.cameras, saturation=self.saturation)
        # What LM minimises: the silhouette cost, plus the interpenetration prior when weighted; and
        # on binary silhouettes the same on the sharp profile, which then also judges every frame.
        self.model = self._with_priors(self.renderer)
        # The annealing stages after the wide profile: (model, iterations), sharpest last.
        self.sharp: List[Tuple[Any, int]] = []
        if binary:
            previous = self.saturation
            for saturation, iterations in ((options.sharp_saturation, options.sharp_iterations),
                                           (options.fine_saturation, options.fine_iterations)):
                if saturation is not None and saturation != previous:
                    self.sharp.append((self._with_priors(SilhouetteRenderer(self.hand, self.cameras,
                                                                            saturation=saturation)), iterations))
                    previous = saturation
        self.judge = self.sharp[-1][0] if self.sharp else self.model
        # What refines a frame found already, on data cut at its fit (the polish, the whole-sequence
        # refinement): the judging profile, with the cut's undecided pixels left out (ignore_undecided).
        self.refiner = self.judge
        if self.erases_forearm and binary and options.ignore_undecided:
            judging = self.judge.model if isinstance(self.judge, PenalizedModel) else self.judge
            self.refiner = self._with_priors(SilhouetteRenderer(self.hand, self.cameras, settings=judging.settings,
                                                                undecided=BAND))
        # The temporal prior's weights: `temporal` per half-angle radian, and per 50 mm of root position
        # (a hand's size: a turn of one radian moves its fingertips about that far).
        self._temporal_weights = torch.full((self.hand.num_dof,), float(options.temporal), dtype=self.dtype,
                                            device=self.device)
        self._temporal_weights[:3] /= 50.0
        self._outline = SilhouetteRenderer(self.hand, self.cameras)  # model silhouettes (alpha > 0)
        self.root_mask = self.hand.root_mask()
        self._scales: Dict[int, Tuple[Cameras, SilhouetteRenderer]] = {}  # the search's, made when needed
        self.lower, self.upper = (self.hand.joint_limits(self.dtype, self.device) if options.limits
                                  else (None, None))
        self._arm: Union[None, bool, Tracker] = None  # _arm_tracker's, made when needed (False: refused)
        self._polished: Optional[Tuple[torch.Tensor, torch.Tensor]] = None  # the last polish: (state, its data)

    def _with_priors(self, renderer: SilhouetteRenderer):
        """``renderer`` plus the options' priors (:mod:`torchconic.priors`), or itself without any."""
        if not self.options.interpenetration:
            return renderer
        return PenalizedModel(renderer, Interpenetration(self.hand, self.options.interpenetration))

    def target(self, silhouettes: Union[np.ndarray, torch.Tensor]) -> torch.Tensor:
        """(C, H, W) silhouettes (numpy or tensor) -> the (1, C, H, W) target on the tracker's device and dtype."""
        return torch.as_tensor(silhouettes, dtype=self.dtype, device=self.device)[None]

    @torch.no_grad()
    def place(self, target: torch.Tensor, x: Optional[torch.Tensor] = None, rounds: int = 3) -> torch.Tensor:
        """Move the root of ``x`` (default: the rest pose) so that its visual-hull centre is the data's."""
        x = self.hand.rest_state(1, dtype=self.dtype, device=self.device) if x is None else x.clone()
        for _ in range(rounds):
            model = (self._outline(x)[0] > 0).to(self.dtype)
            model_centre = visual_hull_centre(self.cameras, model)
            if model_centre is None:
                break
            depths = (self.cameras.R.double().cpu() @ model_centre + self.cameras.t.double().cpu())[:, 2]
            seen = target[0] * (model.flatten(1).sum(-1) > 0)[:, None, None]  # cameras seeing both
            data_centre = visual_hull_centre(self.cameras, seen, depths)
            if data_centre is None:
                break
            x[0, :3] += (data_centre - model_centre).to(x)
        return x

    def fit(self, target: torch.Tensor, init: torch.Tensor, first: bool = False,
            iterations: Optional[int] = None, anchor: Optional[torch.Tensor] = None) -> FrameFit:
        """Fit one frame (target (1, C, H, W)) from each start of ``init`` (K, D), keeping the lowest cost.

        The K starts are fitted as one batch; the frame's ``starts`` is K. ``iterations``: of the
        all-parameter stage (None: the options'). ``anchor``: (1, D) the temporal prior's
        prediction (:meth:`anchored`), None: no temporal prior.
        """
        o = self.options
        result = self._refine(target, init, o.first_root_iterations if first else o.root_iterations,
                              o.iterations if iterations is None else iterations, anchor=anchor)
        steps = result.iterations
        if self.sharp:  # the annealed edge: the same starts refined on the sharper profiles
            result = self._sharpen(target, result.state, anchor)
            steps = steps + result.iterations
        best = int(result.cost.argmin()) if init.shape[0] > 1 else 0
        state, cost = result.state[best:best + 1], float(result.cost[best])
        steps, converged = int(steps[best]), bool(result.converged[best])
        if anchor is not None and self.releases:
            released = self.release(target, state, anchor)
            if released is not None:
                state, cost, more, converged = released
                steps += more
        return FrameFit(state, cost, steps, converged, True, starts=init.shape[0], iou=self.iou(target, state))

    @property
    def releases(self) -> bool:
        """Whether an anchored fit gets :meth:`release`: ``release`` set, binary data with the sharp
        profiles and the temporal prior (without the prior there is nothing to release), from at
        least :data:`RELEASE_CAMERAS` cameras."""
        o = self.options
        return (o.release is not None and bool(self.sharp) and self.binary and o.temporal > 0
                and self.cameras.num_cameras >= RELEASE_CAMERAS)

    def release(self, target: torch.Tensor, state: torch.Tensor, anchor: torch.Tensor):
        """The fit ``state`` (1, D) refined again on the judging profile *without* the temporal prior
        (``release_iterations`` of LM), kept where its silhouette cost on ``target`` (1, C, H, W) is
        at least the share ``release`` below the fit's: ``(state, cost, iterations, converged)``, the
        cost with the prior towards ``anchor`` (1, D) as the fit's; None where it is not kept.

        The prior holds what the silhouettes do not see, and that includes a joint that began to move
        while hidden: its prediction then lags, and once the joint shows again the prior holds it back
        where the data would take it (measured, brisk 3 cameras seed 4: the thumb's last joint 20-43
        degrees behind; from the true pose LM with the prior ends 6-13 mm off, without it 1-3 mm).
        Only a clear fall of the data cost is taken, so a hidden entry's small drift is not.
        """
        o = self.options
        before = float(self.judge.cost(state, target)[0])
        result = fit_staged(self.judge, target, state, [(None, o.release_iterations)], **self._lm())
        after = float(result.cost[0])
        if not after <= (1 - o.release) * before:
            return None
        prior = TemporalPrior(anchor.to(self.device, self.dtype), self._temporal_weights).cost(result.state)
        return result.state, after + float(prior[0]), int(result.iterations[0]), bool(result.converged[0])

    def anchored(self, model, anchor: Optional[torch.Tensor]):
        """``model`` plus the temporal prior towards ``anchor`` (1, D) (``temporal`` weight,
        :class:`~torchconic.priors.TemporalPrior`); ``model`` itself without an anchor or weight, and
        on field images: the model's own profile pins every entry it can see exactly, and the prior
        then only biases (measured on the paper's 2-camera field experiment: 0.008 -> 0.80 mm mean)."""
        if anchor is None or not self.options.temporal or not self.binary:
            return model
        return PenalizedModel(model, TemporalPrior(anchor.to(self.device, self.dtype), self._temporal_weights))

    def _sharpen(self, target: torch.Tensor, x: torch.Tensor, anchor: Optional[torch.Tensor] = None,
                 first: int = 0):
        """LM of every state of ``x`` (K, D) on each sharp profile in turn from stage ``first``
        (``sharp_saturation`` for ``sharp_iterations``, then ``fine_saturation`` for ``fine_iterations``):
        the last stage's :class:`~torchconic.solvers.FitResult`, its ``iterations`` those of every stage."""
        targets = target.expand(x.shape[0], *target.shape[1:])
        result, steps = None, 0
        for model, iterations in self.sharp[first:]:
            result = fit_staged(self.anchored(model, anchor), targets, x, [(None, iterations)], **self._lm())
            x, steps = result.state, steps + result.iterations
        return dataclasses.replace(result, iterations=steps)

    def _lm(self) -> Dict[str, Any]:
        """The tracker's LM settings for :func:`~torchconic.solvers.fit_staged` (and what passes them on):
        the joint limits; linearize_trials, one render + normal equations per iteration (most steps
        are accepted); compact (:data:`COMPACT_LM`, read at each call), the starts of a batch stop
        at different iterations."""
        return dict(method="lm", lower=self.lower, upper=self.upper, linearize_trials=True, compact=COMPACT_LM,
                    ftol=self.options.ftol)

    def _refine(self, target: torch.Tensor, init: torch.Tensor, root_iterations: int, iterations: int,
                factor: int = 1, anchor: Optional[torch.Tensor] = None):
        """LM on each of ``init`` (K, D) against ``target`` (1, C, H, W) at ``1/factor`` resolution: the
        root for ``root_iterations``, then everything; the :class:`~torchconic.solvers.FitResult`."""
        renderer = self.anchored(self.model, anchor) if factor == 1 else self._scale(factor)[1]
        if factor > 1:
            target = torch.nn.functional.avg_pool2d(target, factor)
        init = init.to(self.device, self.dtype)
        return fit_staged(renderer, target.expand(init.shape[0], *target.shape[1:]), init,
                          [(self.root_mask, root_iterations), (None, iterations)], **self._lm())

    def iou(self, target: torch.Tensor, state: torch.Tensor) -> Tuple[float, ...]:
        """Per camera, IoU of the model's silhouette (alpha > 0) at ``state`` (1, D) and the data's
        (binary silhouettes: > 0.5; field images: > 0).

        On binary silhouettes, pixels of undecided value (within 0.25 of 1/2: the band the forearm's
        erasing leaves) count for neither. Counted by :meth:`~torchconic.renderer.SilhouetteRenderer.overlap`
        (on the CPU in C, without the image). Returns a C-tuple; a camera where both are empty gets 1.
        """
        binary = self.binary
        counts = self._outline.overlap(state.to(self.device, self.dtype), target, 0.5 if binary else 0.0,
                                       0.25 if binary else None)[0]
        return tuple(_iou(counts).tolist())

    def ious(self, targets: torch.Tensor, states: torch.Tensor) -> List[Tuple[float, ...]]:
        """:meth:`iou` of each frame: ``targets`` (F, C, H, W), ``states`` (F, D)."""
        return [self.iou(targets[k:k + 1], states[k:k + 1]) for k in range(states.shape[0])]

    def suspect(self, fit: FrameFit, recent_costs: Sequence[float], recent_ious: Sequence[float] = ()) -> bool:
        """The loss test: is a tracked frame likely lost?

        Suspect when some camera's IoU is below ``suspect_iou``; when the lowest camera IoU is more
        than ``suspect_iou_drop`` below the median of ``recent_ious``; or, with at least 3 recent
        costs known, when the cost exceeds ``suspect_cost`` times the median of ``recent_costs``
        (each the last ``suspect_window`` tracked frames that were not suspect: their costs, their
        lowest camera IoUs; the IoU is stable from frame to frame, one frame is enough). The relative tests follow the scene: silhouette noise lowers every
        frame's IoU alike, a lost finger only the frames it is lost in. An untracked frame is not
        suspect (``tracked`` already says it was not fitted).
        """
        o = self.options
        if not fit.tracked:
            return False
        if fit.iou and min(fit.iou) < o.suspect_iou:
            return True
        if _iou_fell(fit, recent_ious, o.suspect_iou_drop):
            return True
        return len(recent_costs) >= 3 and fit.cost > o.suspect_cost * statistics.median(recent_costs)

    def carry(self, target: torch.Tensor, state: torch.Tensor, empty: Tuple[int, ...] = ()) -> FrameFit:
        """An untracked frame: ``state`` (1, D) carried over, with its cost against ``target`` (1, C, H, W)."""
        state = state.to(self.device, self.dtype)
        return FrameFit(state, float(self.judge.cost(state, target)[0]), 0, False, False, tuple(empty),
                        starts=0, iou=self.iou(target, state))

    def predict(self, state: torch.Tensor, previous: torch.Tensor, seen: Sequence[float] = ()) -> torch.Tensor:
        """The motion prediction ``state + velocity_gain * (state - previous)`` ((1, D) each), within
        the joint limits; with a gain of 1 the constant-velocity step ``2 state - previous`` (as
        before the gain, to the bit). ``seen``: ``state``'s frame's :attr:`FrameFit.seen` (D,); given,
        and ``unseen_gain`` below 1, entry ``i``'s gain is ``velocity_gain * (unseen_gain + (1 -
        unseen_gain) * seen[i])``."""
        previous = previous.to(state)
        o = self.options
        if seen and o.unseen_gain < 1:
            share = torch.tensor(seen, dtype=state.dtype, device=state.device)
            gain = o.velocity_gain * (o.unseen_gain + (1 - o.unseen_gain) * share)
            x = state + gain * (state - previous)
        else:
            gain = o.velocity_gain
            x = 2 * state - previous if gain == 1 else state + gain * (state - previous)
        return x if self.lower is None else torch.clamp(x, self.lower, self.upper)

    @property
    def weighs_seen(self) -> bool:
        """Whether each tracked frame gets its :meth:`seen` shares: ``unseen_gain`` below 1 with the
        velocity prediction and the temporal prior on binary silhouettes (the prior whose pull
        towards an extrapolated step feeds a drift)."""
        o = self.options
        return o.unseen_gain < 1 and o.motion == "velocity" and o.temporal > 0 and self.binary

    @torch.no_grad()
    def seen(self, target: torch.Tensor, state: torch.Tensor) -> Tuple[float, ...]:
        """Per entry of ``state`` (1, D), the share of it the silhouettes ``target`` (1, C, H, W) see:
        ``s_i = m_i / (m_i + SEEN_INFORMATION * w_i^2)``, ``m_i = 1 / [(J^T J)^-1]_ii`` the information
        the judging profile's data term gives entry ``i`` with every other entry free (the Schur
        complement of ``J^T J``; paper eq. 3's normal equations, one more call), ``w_i`` the
        temporal prior's weight. In [0, 1]: near 1 where the data pin the entry down, near 0 where
        they do not see it (a finger folded behind the palm). A D-tuple of floats (``poses.jsonl``'s
        ``seen``; read back bit-identical, so a resumed run predicts as the uninterrupted one)."""
        renderer = self.judge.model if isinstance(self.judge, PenalizedModel) else self.judge
        JtJ = renderer.normal_equations(state.to(self.device, self.dtype), target)[0][0].double()
        w2 = self._temporal_weights.double() ** 2
        # A tiny share of the prior's curvature keeps an entry no pixel sees invertible (its m_i -> 0).
        covariance = torch.linalg.inv(JtJ + 1e-6 * torch.diag(w2))
        information = 1.0 / covariance.diagonal()
        share = information / (information + SEEN_INFORMATION * w2)
        return tuple(share.clamp(0.0, 1.0).cpu().tolist())

    @property
    def polishes(self) -> bool:
        """Whether a good frame gets :meth:`polish`: ``polish`` set, ``forearm="erase"`` on binary
        silhouettes (:func:`_beside`), with the sharp profiles (the polish is the last one's stage)."""
        return self.options.polish is not None and _beside(self) and bool(self.sharp)

    def polish(self, frame, target: torch.Tensor, fit: FrameFit, anchor: Optional[torch.Tensor]) -> FrameFit:
        """``fit`` refined on ``frame`` (the frame as given, (C, H, W)) cut afresh at ``fit.state``
        (``erase_forearm`` with the margin ``polish`` and ``inner=0``: every pixel within the fit's
        ellipses kept whole) in the views where its cut at the prediction, ``target`` (1, C, H, W),
        the data ``fit`` was fitted and judged on, changed the data, the others as given:
        ``fine_iterations`` of LM on the last sharp profile, the temporal prior towards ``anchor``
        (1, D) as the frame's. The result's cost and IoU are those on ``target``, as every frame's,
        so that the loss test compares it with the recent frames; ``fit`` itself where no view was
        cut (:attr:`TrackOptions.polish` says why).
        """
        data = self.cut_at(frame, target, fit.state)
        if data is target:
            return fit
        result = fit_staged(self.anchored(self.refiner, anchor), data, fit.state, [(None, self.sharp[-1][1])],
                            **self._lm())
        state = result.state
        self._polished = (state, data)
        with torch.no_grad():
            cost = float(self.anchored(self.judge, anchor).cost(state, target)[0])
        return dataclasses.replace(fit, state=state, cost=cost, iterations=fit.iterations + int(result.iterations[0]),
                                   converged=bool(result.converged[0]), iou=self.iou(target, state))

    def cut_at(self, frame, target: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """``frame`` (as given, (C, H, W)) cut afresh at ``state`` (1, D) (``erase_forearm`` with the margin
        ``polish``, every pixel within the ellipses at ``state`` kept whole) in the views where its cut
        at the prediction, ``target`` (1, C, H, W), changed the data, the others as given: (1, C, H, W);
        ``target`` itself where no view was cut. The polish's data, and the whole-sequence
        refinement's for a frame whose forearm was cut."""
        raw = self.target(frame)
        views = (raw != target).flatten(2).any(-1)[0]  # (C,) the views the cut at the prediction changed
        if not bool(views.any()):
            return target
        cut = self.target(erase_forearm(frame, self.cameras, self.hand, state, margin_mm=self.options.polish,
                                        beside=True, inner=0.0))
        return torch.where(views[:, None, None], cut[0], raw[0])[None]

    def refined_data(self, frame, target: torch.Tensor, fit: FrameFit) -> torch.Tensor:
        """The data the whole-sequence refinement fits ``fit``'s frame to: with the forearm cut as the
        polish cuts it (:meth:`cut_at`, at the frame's own fit: the polish's data where it polished the
        frame), else ``target``, the data the frame was fitted and judged on."""
        if not (self.polishes and fit.tracked):
            return target
        if self._polished is not None and self._polished[0] is fit.state:
            return self._polished[1]
        return self.cut_at(frame, target, fit.state)

    @property
    def refits_arm(self) -> bool:
        """Whether a suspect frame gets :meth:`arm_refit`: ``arm_refit`` on, ``forearm="erase"`` on
        binary silhouettes (:func:`_beside`), a hand without a forearm of its own, and one
        :func:`~torchconic.forearm.with_forearm` takes."""
        return self.options.arm_refit and _beside(self) and self.erases_forearm and self._arm_tracker() is not None

    def _arm_tracker(self) -> Optional["Tracker"]:
        """The tracker of the hand with :func:`~torchconic.forearm.with_forearm`'s arm (its defaults),
        the same cameras, device and options, used for its :meth:`fit` alone (what acts between
        frames, the cut, recovery, checks and polish, is :func:`track_sequence`'s); made at the first
        call; None for a hand it refuses."""
        if self._arm is None:
            try:
                arm = with_forearm(copy.deepcopy(self.hand).cpu())
            except TorchconicError:
                self._arm = False
            else:
                self._arm = Tracker(arm, self.cameras, self.options, binary=self.binary, device=self.device)
        return self._arm or None

    def arm_refit(self, frame, fit: FrameFit, anchor: torch.Tensor) -> Optional[FrameFit]:
        """``fit`` (a suspect frame's) refitted with the arm in the model, on ``frame`` (the frame as
        given, (C, H, W)): the hand of :meth:`_arm_tracker` (``D + 2`` entries) from the prediction
        ``anchor`` (1, D) and ``fit.state``, the arm's two entries first alone from zero
        (:data:`ARM_ITERATIONS`), then the frame's fit (:meth:`fit`, all stages, the temporal prior
        towards ``anchor`` and the arm's entries found from it). The result's state is the hand's
        ``D`` entries, its cost and IoU the modelled arm's on ``frame``; None where the cut at
        ``fit.state`` erases less than :data:`ARM_SHARE` of every view's pixels (no arm to model).
        :attr:`TrackOptions.arm_refit` says why and what was measured."""
        raw = self.target(frame)
        erased = (raw > 0.5) & (self.target(erase_forearm(frame, self.cameras, self.hand, fit.state)) <= 0)
        if not float(erased.flatten(2).float().mean(-1).max()) >= ARM_SHARE:
            return None
        arm = self._arm_tracker()
        D = self.hand.num_dof
        starts = torch.cat([anchor, fit.state]).to(self.device, self.dtype)  # (2, D)
        entries = torch.zeros(D + 2, dtype=torch.bool, device=self.device)
        entries[D:] = True
        first = fit_staged(arm.model, raw.expand(2, *raw.shape[1:]), torch.cat([starts, starts.new_zeros(2, 2)], 1),
                           [(entries, ARM_ITERATIONS)], **arm._lm())
        result = arm.fit(raw, first.state, anchor=first.state[:1])
        return dataclasses.replace(result, state=result.state[:, :D],
                                   iterations=result.iterations + int(first.iterations.max()))

    @property
    def refines(self) -> bool:
        """Whether :func:`refine_sequence` refits the tracked frames: ``smoothness`` set, on binary
        silhouettes with the sharp profiles (on field images the model's own profile pins every
        entry it sees, as for the temporal prior: :meth:`anchored`)."""
        return self.options.smoothness is not None and self.binary and bool(self.sharp)

    @torch.no_grad()
    def refine(self, targets: torch.Tensor, fits: Sequence[FrameFit], fixed: Optional[torch.Tensor] = None,
               end: bool = False, frames: Optional[Sequence[Any]] = None) -> List[FrameFit]:
        """The frames ``fits`` (consecutive and tracked, their targets (F, C, H, W)) refitted at once
        on the judging profile with the smoothness prior (:func:`~torchconic.sequence.fit_sequence`,
        ``smoothness``, ``smooth_iterations``, the joint limits), from their own fits; ``fixed`` (K, D),
        K <= 2: the refined poses just before them, held. With ``retrack``, the frames the refinement
        moved far get backward chains and a second refinement from them (:meth:`retrack`; ``frames``:
        the frames as given, where the forearm was cut, for the chains to cut afresh), kept where its
        energy is lower; each frame fitted again counts one start more.

        ``end``: no frame follows the last one, so the prior can carry the motion on past it where
        the silhouettes leave an entry open (measured, the demo's closing fist: its last frame 3.79
        -> 15.20 mm at worst, a steady closing carried on past the fist's stop). The last frame is
        held at its own fit, and then the frames just before it are refitted with it free,
        kept where it then fits its silhouettes at least as well as its own fit (:meth:`_free_end`;
        the demo's fist: held; brisk 3-camera seed 3, fingers pressed together in the last frame:
        refined, 11.27 -> 2.06 mm).

        Each frame keeps its own fit as ``tracked_state``; its cost is the judging profile's at the
        refined pose (the refiner's: without the cut's undecided pixels, ``ignore_undecided``), and its
        IoU is measured there."""
        targets = targets.to(self.device, self.dtype)
        init = torch.cat([f.state for f in fits]).to(self.device, self.dtype)
        F = init.shape[0]
        free = F - end  # the stream's last frame held at its own fit first: see _free_end
        after = init[free:] if end else None
        refitted = torch.zeros(F, dtype=torch.long)
        # (end,) the held last frame's cost, on the same data and profile as the others'
        own = self.refiner.cost(init[-1:], targets[-1:]) if end else init.new_zeros(0)
        states, costs = init, own

        def whole(refit):  # the refitted frames' poses and costs, and the held last frame's
            return torch.cat([refit.state, init[free:]]), torch.cat([refit.cost, own])

        if free > 0:
            result = self._refit(targets[:free], init[:free], fixed, after)
            states, costs = whole(result)
            if self.options.retrack is not None:  # a held last frame can start a chain too
                starts, refitted, data = self.retrack(targets, init, states, self._judged(states, targets, costs),
                                                      frames)
                if starts is not None:
                    second = self._refit(data[:free], starts[:free], fixed, after)
                    if second.energy < result.energy:  # each on its own data: the frames cut at its poses
                        targets, (states, costs) = data, whole(second)
        if end and F > 1:
            states, costs = self._free_end(targets, states, costs, fixed)
        ious = self.ious(targets, states)
        costs = costs.tolist()
        return [dataclasses.replace(f, state=states[i:i + 1], cost=float(costs[i]), iou=ious[i],
                                    starts=f.starts + int(refitted[i]), tracked_state=f.state)
                for i, f in enumerate(fits)]

    def _judged(self, states: torch.Tensor, targets: torch.Tensor, costs: torch.Tensor) -> torch.Tensor:
        """The refined ``states``' (F, D) ``costs`` (F,) on ``targets`` (F, C, H, W), the refiner's, as the
        judge has them: on the frames with undecided pixels (a cut's band), the judge's own cost, which
        counts them as the forward fits do (left out, a finger lying in the band costs the same anywhere
        in it: measured, ``scripts/forearm.py`` seed 9 kept apart, a chain that judged its fits so left
        the first frame's thumb 11 mm off). The other frames keep the refiner's: without a band it counts
        the same pixels as the judge."""
        if self.refiner is self.judge:
            return costs
        banded = (targets == BAND).flatten(1).any(1)
        if not bool(banded.any()):
            return costs
        judged = costs.clone()
        judged[banded] = self.judge.cost(states[banded], targets[banded]).to(costs)
        return judged

    def _free_end(self, targets: torch.Tensor, states: torch.Tensor, costs: torch.Tensor,
                  fixed: Optional[torch.Tensor]) -> Tuple[torch.Tensor, torch.Tensor]:
        """The refined window ``states`` (F, D), its last frame held at its own fit, and its ``costs``
        (F,) on ``targets``, with the last :data:`REFINE_OVERLAP` + 1 frames refitted with that frame
        free (the two before them held as refined, or ``fixed``); taken where the last frame then
        fits its silhouettes at least as well as its own fit does, else as they were. The last
        frame's pull reaches only a few frames back through the prior; the whole window refitted
        with it free ran to ``smooth_iterations`` on a 200-frame fist's last window (1.2 s)."""
        F = states.shape[0]
        start = max(F - 1 - REFINE_OVERLAP, 0)
        before = states[:start] if fixed is None else torch.cat([fixed, states[:start]])
        tail = self._refit(targets[start:], states[start:], before[-2:] if before.shape[0] else None)
        if tail.cost[-1] > costs[-1]:
            return states, costs
        return torch.cat([states[:start], tail.state]), torch.cat([costs[:start], tail.cost])

    def _refit(self, targets: torch.Tensor, init: torch.Tensor, fixed: Optional[torch.Tensor],
               after: Optional[torch.Tensor] = None):
        """:func:`~torchconic.sequence.fit_sequence` of ``init`` (F, D) on ``targets`` (F, C, H, W) with the
        options' smoothness prior, ``fixed`` and ``after`` held before and after."""
        o = self.options
        return fit_sequence(self.refiner, targets, init, o.smoothness, fixed=fixed, after=after,
                            iterations=o.smooth_iterations, lower=self.lower, upper=self.upper,
                            ftol=SMOOTH_FTOL, settle=SMOOTH_SETTLE)

    def retrack(self, targets: torch.Tensor, tracked: torch.Tensor, refined: torch.Tensor, costs: torch.Tensor,
                frames: Optional[Sequence[Any]] = None
                ) -> Tuple[Optional[torch.Tensor], torch.Tensor, torch.Tensor]:
        """Backward chains over the frames that the refinement moved by more than ``retrack`` (mm, some
        joint) from their own fits ``tracked`` (F, D) to ``refined`` (F, D), on ``targets`` (F, C, H, W);
        ``costs`` (F,): the refined poses' data costs there, the judge's (the cut's undecided pixels
        counted, as the forward fits count them).

        A frame the refinement moves far is one whose own fit the later frames disagree with: the
        forward tracking kept a wrong pose there (a finger flexed while hidden, the first frames'
        ambiguity), and the prior pulls it only part of the way back, into the valley between the two
        (measured, brisk 3-camera seed 9: frames 0-5 13-27 mm off after the refinement). So the
        frames are tracked again backwards, each fitted (:meth:`fit`) from the pose of the frame
        after it and from the constant-velocity prediction backwards from the two after it (the
        lower cost kept), starting from the refined poses after a run of moved frames and going on
        past the run until a frame the refinement left in place is fitted back where it is refined
        (within :data:`RETRACK_AGREE_MM`), or until a backward fit explains its frame worse than the
        refined pose does: the chain has lost the hand there (no recovery, no loss test; measured,
        ``scripts/forearm.py`` seed 9: a chain from one start on past that point went 28-90 mm off
        over 26 frames). Neither frame is taken.

        With the forearm cut, ``targets`` are the frames cut at their own fits (:meth:`refined_data`),
        and a wrong fit's cut can take the very finger it lost off the data (measured,
        ``scripts/forearm.py`` seed 9, frames 1-3: a thumb 19-53 mm off costs 224-328 on its own
        cut, the truth there 390-496; the truth's fit on the truth's cut 172-227). So where
        ``frames[t]`` (the frame as given, None: not cut) is there, a backward fit fits the frame
        cut afresh at its start and then gives the frame cut at the fit (:meth:`cut_at`) to the
        second refinement, whose energy is then its own frames' (each cut at its pose).

        Returns:
            ``(starts, fitted, data)``: starts (F, D), the backward fits where there are any and the own
            fits elsewhere, for a second refinement (None: no chain ran, nothing to refit); fitted
            (F,) int64, 1 where a frame was fitted again; data (F, C, H, W), ``targets`` with the
            frames cut afresh at their backward fits.
        """
        F = tracked.shape[0]
        joints = self.hand.joints
        moved = (joints(refined) - joints(tracked)).norm(dim=-1).amax(-1) > self.options.retrack
        fitted = torch.zeros(F, dtype=torch.long)
        starts, data = tracked.clone(), targets  # copied only once a frame is cut afresh
        t = F - 2
        while t >= 0:
            if moved[t] and not moved[t + 1]:
                x = refined[t + 1:t + 2]
                later = refined[t + 2:t + 3] if t + 2 < F else x  # the pose after x, for the velocity
                while t >= 0:
                    frame = None if frames is None else frames[t]
                    target = targets[t:t + 1] if frame is None else self.cut_at(frame, targets[t:t + 1], x)
                    # From the pose after it and from the constant-velocity prediction backwards, as the
                    # forward tracking starts from its prediction (the lower cost kept).
                    later, x = x, self.fit(target, torch.cat([x, 2 * x - later])).state
                    fitted[t] = 1
                    if not moved[t] and (joints(x) - joints(refined[t:t + 1])).norm(dim=-1).amax() <= RETRACK_AGREE_MM:
                        break
                    own = targets[t:t + 1] if frame is None else self.cut_at(frame, targets[t:t + 1], x)
                    if float(self.judge.cost(x, own)[0]) > float(costs[t]):
                        break
                    starts[t] = x[0]
                    if frame is not None:
                        data = targets.clone() if data is targets else data
                        data[t] = own[0]
                    t -= 1
            t -= 1
        return (starts if bool(fitted.any()) else None), fitted, data

    @torch.no_grad()
    def choose_start(self, target: torch.Tensor, *starts: torch.Tensor) -> torch.Tensor:
        """The start (1, D) of lowest cost on ``target`` (1, C, H, W) among ``starts``: one batched render,
        no derivatives (the first wins ties)."""
        x = torch.cat(starts)
        cost = self.judge.cost(x, target.expand(x.shape[0], *target.shape[1:]))
        best = int(torch.nan_to_num(cost, nan=math.inf).argmin())
        return x[best:best + 1]

    def recover(self, target: torch.Tensor, fit: FrameFit, start: torch.Tensor, earlier: Sequence[torch.Tensor] = (),
                anchor: Optional[torch.Tensor] = None) -> FrameFit:
        """A suspect frame fitted again from many starts (:func:`~torchconic.multistart.fit_multistart`).

        The frame's ``start`` (1, D) (the prediction or the previous pose), ``recovery_starts - 1``
        starts spread around it (:data:`RECOVERY_SPREAD`: root turns and shifts, one finger
        re-seeded open / half / closed), the frame's fit and the ``earlier`` (1, D) poses (the last
        good ones) are screened by cost; LM refines ``start`` and the best ``recovery_keep - 1``
        others (the same stages as :meth:`fit`, on the first sharp profile: a wider basin than the
        fine one's), and the best of them goes on through the remaining sharp stages. With
        ``finger_sweep``, the finger sweep's mixes of the start, the fit and the earlier poses
        (:meth:`sweep`) are also fitted as a frame is (:meth:`fit`: the wide profile's basin, which
        the mixes need: a sweep's flexion levels are an eighth of a joint's range apart). The
        lowest cost of these results and ``fit`` on the judging profile is kept; ``starts`` counts
        every start LM refined for the frame.
        The spread is around the start, not the fit: a lost finger usually drags the fit's root
        off too, while the start's root is a frame's motion from the truth.
        """
        o = self.options
        poses = [fit.state, *[x.to(fit.state) for x in earlier]]  # besides the start
        extra = torch.cat(poses)[:, None]
        searched = self.sharp[0][0] if self.sharp else self.model
        result = fit_multistart(self.anchored(searched, anchor), target, start.to(fit.state),
                                hypotheses=o.recovery_starts, seed=0, spread=RECOVERY_SPREAD, keep=o.recovery_keep,
                                stages=[(self.root_mask, o.root_iterations), (None, o.iterations)],
                                extra_starts=extra, **self._lm())
        refined = fit.starts + o.recovery_keep
        steps = int(result.iterations[0])
        if len(self.sharp) > 1:  # the fine stages, on the winner only
            result = self._sharpen(target, result.state[:1], anchor, first=1)
            steps += int(result.iterations[0])
        best = FrameFit(result.state[:1], float(result.cost[0]), fit.iterations + steps, bool(result.converged[0]),
                        True)  # cost on the judging profile, with the prior as fit's
        if o.finger_sweep:
            swept = self.sweep(target, torch.cat([start.to(fit.state), *poses]))
            again = self.fit(target, swept, anchor=anchor)
            refined += swept.shape[0]
            best = dataclasses.replace(again if again.cost < best.cost else best,
                                       iterations=best.iterations + again.iterations)
        if not best.cost < fit.cost:
            return dataclasses.replace(fit, starts=refined)
        # The sweep's fit has its IoU already (Tracker.fit), the multistart's result not.
        return dataclasses.replace(best, starts=refined, iou=best.iou or self.iou(target, best.state))

    def resweep(self, target: torch.Tensor, fit: FrameFit) -> FrameFit:
        """The first frame's search's last step (with ``finger_sweep``): the finger sweep of the found
        pose with single entries too, screened at the search's finest scale (:meth:`sweep`,
        :meth:`search_factors`), and the best of its finger re-seeds refined at that scale
        (:meth:`_alternative`, :data:`SEARCH_ALTERNATIVES` of them), both then fitted as a frame is
        (:meth:`fit`); kept where it costs less.

        The search's usual miss is the right orientation with one finger on a wrong branch: one
        wrong joint or a wrong spread, which the whole-finger levels cannot set alone. Measured
        (``scripts/placement.py``, README): it places the 4 finger misses of seed 4242 (24-35 mm)
        within 0.5 mm, and it replaced :meth:`recover` there (the same hands placed on seeds 4242
        and 777, 0.3-0.4 s less per first frame on average at 4 cameras, at most 1.5-1.7 s instead
        of 1.8-2.6 s); the sweep screened at full resolution took 0.25 s a frame, at 1/2 0.06 s.
        The levels with the spread at rest place a finger bent on a wrong branch and turned
        sideways with it (both entries wrong: seed 99's hands 7 and 15, 42 and 30 mm off, within
        0.4 mm; nothing else moved on seven seeds, README).
        """
        fine = self.search_factors()[2]
        swept = self.sweep(target, fit.state, entries=True, factor=fine)
        if SEARCH_ALTERNATIVES:
            swept = torch.cat([swept, self._alternative(target, fit.state, fine, SEARCH_ALTERNATIVES)])
        again = self.fit(target, swept)
        return dataclasses.replace(again if again.cost < fit.cost else fit, starts=fit.starts + swept.shape[0],
                                   iterations=fit.iterations + again.iterations)

    def _alternative(self, target: torch.Tensor, x: torch.Tensor, factor: int, keep: int) -> torch.Tensor:
        """(1, D): of the finger re-seeds of ``x`` (1, D) (:func:`~torchconic.multistart.finger_levels`,
        each finger at each flexion level, with its spread as it is and at rest), the ``keep``
        (>= 1; :data:`SEARCH_ALTERNATIVES` in :meth:`resweep`) of lowest cost at ``1/factor``,
        refined there by LM (:data:`SEARCH_LM`), the one of lowest cost.

        The sweep keeps a re-seed only where it costs less than the pose as it is, while LM from
        a re-seed that costs more can still reach the truth: a finger bent on a wrong branch and
        turned sideways to cover its pixels (scripts/placement.py, seed 99: a ring finger 19 mm
        off, whose re-seed at half its range with the spread at rest costs 458 against the
        found pose's 367 at 1/2, and LM takes it to the truth, 120).
        """
        starts, cost = self._reseed_costs(target, x, factor)
        starts = starts[cost.argsort()[:keep]]
        result = self._refine(target, starts, *SEARCH_LM, factor)
        return result.state[int(torch.nan_to_num(result.cost, nan=math.inf).argmin())][None]

    def check(self, target: torch.Tensor, fit: FrameFit, start: torch.Tensor,
              anchor: Optional[torch.Tensor] = None) -> FrameFit:
        """The finger check of a good frame whose agreement fell a little (``finger_check``): the
        finger sweep of its fit and its ``start`` (1, D) with single entries too (:meth:`sweep`,
        beginning at the fit), screened at the search's finest scale (:meth:`search_factors`); the
        first mix that is neither of them is fitted as a frame is (:meth:`fit`, the temporal prior
        towards ``anchor`` as the frame's), and kept where it costs less. With ``reseed``, the fit's
        finger re-seeds (:meth:`reseeds`) are fitted too, as one batch, and their best is kept where
        its silhouette cost (the judging profile's, without the prior) is at least the share
        ``reseed`` below that of what the check keeps otherwise; the frame's cost stays the one
        with the prior, as every fit's. ``starts`` counts every start fitted.

        For a finger that drifted off a little at a time, most often one wrong joint (the sweep's
        single entries): one LM start, where the recovery (:meth:`recover`, kept for the frames the
        loss test flags) screens dozens and refines ``recovery_keep`` and the sweep's. The re-seeds
        are for a finger that drifted onto a wrong branch, which the sweep cannot leave: it keeps
        a lower cost only (``TrackOptions.reseed``).
        """
        sources = torch.cat([fit.state, start.to(fit.state)])
        fine = self.search_factors()[2]
        swept = self.sweep(target, sources, entries=True, factor=fine)
        mixes = [x for x in swept if not any(torch.equal(x, source) for source in sources)]
        kept, starts, iterations = fit, fit.starts, fit.iterations
        if mixes:
            again = self.fit(target, mixes[0][None], anchor=anchor)
            kept = again if again.cost < fit.cost else fit
            starts, iterations = starts + 1, iterations + again.iterations
        if self.options.reseed is not None:
            reseeds = self.reseeds(target, fit.state, fine)
            # Every re-seed fitted as a frame is (all stages), the best kept: cheaper ways that picked
            # the best re-seed earlier (LM at 1/2 resolution, or the wide stage alone) lost gains that
            # this keeps (README, "The finger check's re-seeds").
            again = self.fit(target, reseeds, anchor=anchor)
            with torch.no_grad():  # the silhouette costs alone: the prior holds the start, which may be wrong
                data = self.judge.cost(torch.cat([kept.state, again.state]), target.expand(2, *target.shape[1:]))
            if float(data[1]) < (1 - self.options.reseed) * float(data[0]):
                kept = again
            starts, iterations = starts + reseeds.shape[0], iterations + again.iterations
        if starts == fit.starts:  # nothing fitted: the fit as it is
            return fit
        return dataclasses.replace(kept, starts=starts, iterations=iterations)

    def _reseed_costs(self, target: torch.Tensor, x: torch.Tensor, factor: int) -> Tuple[torch.Tensor, torch.Tensor]:
        """The finger re-seeds of ``x`` (1, D) (:func:`~torchconic.multistart.finger_levels`: each
        finger at each flexion level, its spread as it is and at rest; (F * R, D), finger by finger)
        and their (F * R,) costs on ``target`` (1, C, H, W) at ``1/factor`` (NaN: inf)."""
        starts = finger_levels(self.hand, x, lower=self.lower, upper=self.upper, rest=True)
        cost = self.screen(target, starts, factor, rounds=0)  # the costs alone: nothing placed
        return starts, torch.nan_to_num(cost, nan=math.inf)

    def reseeds(self, target: torch.Tensor, x: torch.Tensor, factor: int) -> torch.Tensor:
        """(F, D): per finger of the hand (state order), the re-seed of ``x`` (1, D) of lowest cost on
        ``target`` (1, C, H, W) at ``1/factor`` resolution (:meth:`_reseed_costs`), the finger check's
        ``reseed`` starts. Whatever it costs against ``x``: a finger on a wrong branch costs less than
        its every re-seed, and LM from the nearest one (the lowest) still reaches the truth."""
        starts, cost = self._reseed_costs(target, x, factor)
        fingers = len(finger_groups(self.hand))
        per_finger = starts.shape[0] // fingers
        rows = cost.view(fingers, per_finger).argmin(1) + per_finger * torch.arange(fingers, device=cost.device)
        return starts[rows]

    @torch.no_grad()
    def sweep(self, target: torch.Tensor, sources: torch.Tensor, entries: bool = False,
              factor: int = 1) -> torch.Tensor:
        """The finger sweep's starts (:func:`~torchconic.multistart.sweep_fingers` on the first sharp
        profile, without the temporal prior) from ``sources`` (S, D), row 0 the frame's start: one
        sweep that begins at the start and one at the source of lowest cost ((1 or 2, D), one when
        they agree). The start's root is a frame's motion from the truth, while the lowest-cost
        source (the fit) often has its root dragged off by the lost fingers; the prior would pull
        every finger back to the start, which is what a fast motion left behind. ``entries``: each
        finger entry alone at each level too (the sweep's ``entries``; five times the renders).
        ``factor``: screen at ``1/factor`` resolution on the wide profile (the search's
        :meth:`screen` renderer) instead.

        Each flexion level is also tried with the finger's spread at rest (the sweep's ``rest``):
        a finger bent on a wrong branch turns sideways to cover its pixels. Measured against the
        sweep without it (same masks, same hour): ``scripts/placement.py`` placed 2 more of 420
        turned hands (seed 99's 42 and 30 mm misses within 0.4 mm), none lost; in the finger
        check and the recovery, ``scripts/robustness.py --trackers robust`` 87.1% -> 87.7% of the
        random frames within 10 mm on seeds 0-7 (10 deg/frame 4 cameras 90.9% -> 94.4%), seeds
        8-11 88.5% -> 88.7%, the motions through each other 86.5% -> 87.4%; losses: 10 deg/frame 2
        cameras seed 4 20% -> 5%, seed 7 65% -> 55%, 3 cameras seed 0 62.5% -> 55% (README).
        """
        if factor > 1:
            model, target = self._scale(factor)[1], torch.nn.functional.avg_pool2d(target, factor)
        else:
            model = self.sharp[0][0] if self.sharp else self.model
        cost = model.cost(sources, target.expand(sources.shape[0], *target.shape[1:]))
        best = int(torch.nan_to_num(cost, nan=math.inf).argmin())
        return torch.cat([sweep_fingers(model, target, sources[:, None], lower=self.lower, upper=self.upper, begin=b,
                                        entries=entries, rest=True)[0] for b in sorted({0, best})])

    # ------------------------------------------------------------------ first-frame search
    def _root_rotations(self, count: int) -> torch.Tensor:
        """(N, k) values of the root bone's k mobile rotation entries covering its orientations.

        k = 3: ``count`` near-uniform rotations (:func:`rotation_candidates`). k = 1 or 2: a grid of
        about ``count ** (1/k)`` values per entry over the half-angle period [-pi/2, pi/2) (or the
        entry's joint limits when finite). k = 0: one empty row.
        """
        index = self.root_mask.nonzero().flatten()[3:]
        k = len(index)
        if k == 3:
            return rotation_candidates(count, self.dtype).to(self.device)
        lower, upper = self.hand.joint_limits(torch.float64, "cpu")
        axes = []
        for i in index.tolist():
            n = max(1, round(count ** (1.0 / k)))
            if math.isfinite(lower[i]) and math.isfinite(upper[i]):
                axes.append(torch.linspace(float(lower[i]), float(upper[i]), n, dtype=torch.float64))
            else:
                axes.append(torch.arange(n, dtype=torch.float64) * (math.pi / n) - math.pi / 2)
        grid = torch.cartesian_prod(*axes).reshape(-1, k) if k else torch.zeros(1, 0, dtype=torch.float64)
        return grid.to(self.device, self.dtype)

    def _shapes(self) -> torch.Tensor:
        """(S, D) hand shapes of the search: the rest pose and the ends of :data:`SEARCH_SHAPES`' gestures
        that the hand has (by its DOF names), root entries at rest."""
        rest = self.hand.rest_state(1, dtype=self.dtype, device=self.device)
        shapes = [rest]
        for name in SEARCH_SHAPES[1:]:
            try:
                shape = gesture_states(self.hand, name, 2, dtype=self.dtype)[-1:].to(self.device)
            except TorchconicError:  # a user hand with none of the gesture's entries
                continue
            shape[:, self.root_mask] = rest[:, self.root_mask]
            shapes.append(shape)
        return torch.cat(shapes)

    def candidates(self, rotations: Optional[int] = None) -> torch.Tensor:
        """The search's first starts (before placing): every root orientation (``rotations`` of them,
        None: ``search_rotations``) times every hand shape, (N * S, D), the root position at rest."""
        count = self.options.search_rotations if rotations is None else rotations
        rotations, shapes = self._root_rotations(count), self._shapes()
        x = shapes.repeat_interleave(rotations.shape[0], 0)
        x[:, self.root_mask.nonzero().flatten()[3:]] = rotations.repeat(shapes.shape[0], 1)
        return x

    def _neighbours(self, x: torch.Tensor, step_deg: float) -> torch.Tensor:
        """Each state of ``x`` (B, D) and its 2k (k = 3: 14) neighbours turned by about ``step_deg``
        about the hand's centroid: the root's k mobile rotation entries moved along each axis and
        (k = 3) each diagonal by half the angle (the state's half-angle convention), the root
        position moved to keep the centroid; (B * (1 + neighbours), D), each state's group together."""
        index = self.root_mask.nonzero().flatten()[3:]
        k = len(index)
        if k == 0:  # a root that cannot turn: nothing to climb
            return x.clone()
        signs = torch.tensor(list(itertools.product((-1.0, 0.0, 1.0), repeat=k)), dtype=self.dtype,
                             device=self.device).reshape(-1, k)
        ones = signs.abs().sum(-1)
        directions = signs[(ones <= 1) | ((ones == 3) & (k == 3))]
        directions = directions / directions.norm(dim=-1, keepdim=True).clamp_min(1)
        y = x.repeat_interleave(directions.shape[0], 0)
        y[:, index] += directions.repeat(x.shape[0], 1) * math.radians(step_deg) / 2
        # Turn about the hand's centroid, not the wrist: the turned hand stays where it was placed.
        y[:, :3] += self._centroids(x).repeat_interleave(directions.shape[0], 0) - self._centroids(y)
        return y

    def _turned_over(self, x: torch.Tensor) -> torch.Tensor:
        """States ``x`` (B, D) turned by 180 degrees about each hand's long axis (wrist to centroid)
        through its centroid; ``x`` itself for a root that cannot turn freely (fewer than 3 rotation entries)."""
        index = self.root_mask.nonzero().flatten()[3:]
        if len(index) != 3:
            return x.clone()
        centroid = self._centroids(x)
        axis = centroid - self.hand.joints(x)[:, 0]
        axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        q = rotvec_to_quat(x[:, index].double())  # the root's rotation (eq. 5), world from hand
        w, v = q[:, :1], q[:, 1:]
        # (0, a) * (w, v): the turn by pi about the world axis a after the root's rotation.
        a = axis.double()
        turned_w = -(a * v).sum(-1, keepdim=True)
        turned_v = w * a + torch.cross(a, v, dim=-1)
        turned_w, turned_v = torch.where(turned_w < 0, -turned_w, turned_w), torch.where(turned_w < 0, -turned_v, turned_v)
        half = torch.atan2(turned_v.norm(dim=-1, keepdim=True), turned_w)  # half the rotation angle
        y = x.clone()
        y[:, index] = (turned_v / turned_v.norm(dim=-1, keepdim=True).clamp_min(1e-12) * half).to(x)
        y[:, :3] += centroid - self._centroids(y)
        return y

    def _centroids(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3) volume-weighted mean of the ellipsoid centres of states ``x`` (B, D)."""
        centres, _ = self.hand.ellipsoids(x)
        weight = self.hand.ellipsoid_radii.prod(-1).to(x)
        return (centres * weight[:, None]).sum(-2) / weight.sum()

    def _scale(self, factor: int) -> Tuple[Cameras, SilhouetteRenderer]:
        """The cameras and renderer at ``1/factor`` resolution (made once per factor)."""
        if factor not in self._scales:
            cameras = self.cameras.downsampled(factor)
            self._scales[factor] = cameras, SilhouetteRenderer(self.hand, cameras, saturation=self.saturation)
        return self._scales[factor]

    def search_factors(self) -> Tuple[int, int, int]:
        """The search's screening scales, coarse to fine: the coarsest factor of (8, 4, 2) that divides
        the image and keeps >= 30 pixels across, then halved twice (at least 1): a 30x40 image
        still tells the hand's orientation apart, and costs little more than its geometry."""
        H, W = self.cameras.image_size
        coarse = next((f for f in (8, 4, 2) if H % f == 0 and W % f == 0 and min(H, W) // f >= 30), 1)
        return coarse, max(coarse // 2, 1), max(coarse // 4, 1)

    @torch.no_grad()
    def screen(self, target: torch.Tensor, x: torch.Tensor, factor: int, rounds: int = 2) -> torch.Tensor:
        """Place states ``x`` (B, D) in place on ``target`` (1, C, H, W) and return their costs (B,),
        both at ``1/factor`` resolution, in chunks of :data:`SEARCH_CHUNK`.

        Placing is :meth:`place` for a batch: each state's root moves by the difference of the
        data's and its own silhouettes' visual-hull centres (``rounds`` times); the two centres'
        common bias (perspective, the shape) cancels, which matching the ellipsoids' 3D centroid
        to the data's centre does not (15-30 mm off for a turned hand).
        """
        cameras, renderer = self._scale(factor)
        small = torch.nn.functional.avg_pool2d(target, factor) if factor > 1 else target
        data, _ = hull_centres(cameras, small > 0)

        def placed_costs(part: torch.Tensor) -> torch.Tensor:
            costs = []
            for chunk in part.split(SEARCH_CHUNK):  # views: placing writes into x
                for _ in range(rounds):
                    model, ok = hull_centres(cameras, renderer(chunk) > 0)
                    chunk[:, :3] += torch.where(ok[:, None], data - model, torch.zeros_like(model)).to(chunk)
                costs.append(renderer.cost(chunk, small.expand(chunk.shape[0], *small.shape[1:])))
            return torch.cat(costs)

        return torch.cat(_in_threads(placed_costs, x))

    def search(self, target: torch.Tensor, rotations: Optional[int] = None) -> FrameFit:
        """The first frame without a given start: a global search over the root's orientation
        (``rotations`` orientations, None: ``search_rotations``; re-acquisition passes
        ``reacquire_rotations``).

        With ``coarse, middle, fine`` the :meth:`search_factors` (8, 4, 2 at 320x240):

        1. every candidate of :meth:`candidates` (``rotations`` orientations times the
           hand shapes) is placed and screened by cost at 1/coarse; the best :data:`SEARCH_KEEP` go on;
        2. each climbs at 1/middle: it is replaced by the best of itself and its :meth:`_neighbours`,
           turns of :data:`SEARCH_STEPS` degrees in turn; the better half goes on;
        3. each, a copy with open fingers and one turned over are fitted by LM (:data:`SEARCH_LM`
           iterations) at 1/fine (:meth:`_search_lm`);
        4. the ``search_starts`` lowest costs are fitted by LM at full resolution (:meth:`fit`,
           ``first_root_iterations``, then ``search_iterations``); the lowest cost wins;
        5. with ``recovery``, :meth:`resweep` (with ``finger_sweep``: the finger sweep of single
           entries and whole fingers, and the best of the finger re-seeds refined at 1/fine,
           :meth:`_alternative`; again after a round that lowered the cost by at least
           :data:`SEARCH_RESWEEP_GAIN`, at most :data:`SEARCH_RESWEEPS` rounds) or else
           :meth:`recover` from that pose (per-finger re-seeds and small root turns around it)
           replaces it where it costs less.

        Falls back to :meth:`place` (the rest pose at the visual-hull centre) when the silhouettes
        give no centre (one camera). Returns the frame's :class:`FrameFit` (``starts``: search_starts).
        """
        if visual_hull_centre(self.cameras, target[0]) is None:
            return self.fit(target, self.place(target), first=True)
        coarse, middle, fine = self.search_factors()
        x = self.candidates(rotations)
        x = x[self.screen(target, x, coarse).argsort()[:SEARCH_KEEP]]
        self.screen(target, x, middle, rounds=1)  # placed again at this scale
        for step in SEARCH_STEPS:
            # Hill climbing per hypothesis: each keeps its best neighbour (itself included), so one
            # hypothesis's neighbours cannot crowd out the others (the flipped hand often wins coarse).
            group = self._neighbours(x, step)
            best, pick = self.screen(target, group, middle, rounds=0).view(x.shape[0], -1).min(-1)
            x = group.view(x.shape[0], -1, x.shape[1])[torch.arange(x.shape[0]), pick]
        x = x[best.argsort()[:SEARCH_KEEP // 2]]  # LM's time grows with its starts: the better half goes on
        # A right orientation with the wrong fingers can cost more than a flipped hand, and LM does
        # not open a fist: each hypothesis also goes on with open fingers, and hypotheses are
        # compared only once LM (cheap at this scale) has fitted them whole.
        opened = x.clone()
        opened[:, ~self.root_mask] = self.hand.rest_state(1, dtype=self.dtype, device=self.device)[:, ~self.root_mask]
        # A flat-ish hand seen from its front or its back casts nearly the same silhouettes: each
        # hypothesis also goes on turned over (180 degrees about its own long axis).
        x = torch.cat([x, opened, self._turned_over(x)])
        # (Measured and not taken: this LM at 1/middle, about 20% faster for the whole first frame,
        # placed 37 instead of 39 of scripts/placement.py's 40 turned hands at 3 cameras.)
        self.screen(target, x, fine, rounds=1)
        x = self._search_lm(target, x, fine)
        fit = self.fit(target, x, first=True, iterations=self.options.search_iterations)
        if self.options.recovery:
            # The right orientation with one finger on a wrong branch is the search's usual miss
            # (scripts/placement.py: 24-35 mm): the sweep (or the recovery's per-finger re-seeds)
            # around the found pose fixes it, and its result is kept only where it costs less.
            if self.options.finger_sweep:
                # Another round only after one that helped: with one finger fixed, the sweep of the
                # next can find what the wrong one hid (a second round placed a 66 mm miss of
                # scripts/placement.py's seed 2026 within 0.6 mm). Helped means a finger fixed,
                # not the refit polishing the pose: on scripts/placement.py's 420 hands of seven
                # seeds, the 21 rounds that fixed a finger (the worst joint's error down by over 1 mm)
                # lowered the cost by 12-94%, and no round after one that lowered it by less than
                # 5% changed the worst joint's error by more than 0.4 mm.
                for _ in range(SEARCH_RESWEEPS):
                    swept = self.resweep(target, fit)
                    helped, fit = swept.cost < (1.0 - SEARCH_RESWEEP_GAIN) * fit.cost, swept
                    if not helped:
                        break
            else:
                fit = self.recover(target, fit, fit.state)
        return fit

    def _search_lm(self, target: torch.Tensor, x: torch.Tensor, factor: int) -> torch.Tensor:
        """The search's LM (:data:`SEARCH_LM` iterations) of every state of ``x`` (B, D) at ``1/factor``:
        the ``search_starts`` states of lowest cost, best first.

        The same as one LM batch of ``x``, bit for bit (each state's LM is its own), for less work:
        a state that occurs more than once is fitted once (the open-fingered copy of a hypothesis
        that was open already: 1-8 of the 24 states, 3 on average, on 12 of scripts/placement.py's
        turned hands), and the batch is split over :func:`_search_threads` threads.
        """
        unique, inverse = torch.unique(x, dim=0, return_inverse=True)
        results = _in_threads(lambda part: self._refine(target, part, *SEARCH_LM, factor), unique)
        state, cost = torch.cat([r.state for r in results])[inverse], torch.cat([r.cost for r in results])[inverse]
        return state[cost.argsort()[:self.options.search_starts]]

    def record(self, frame: str, fit: FrameFit) -> Dict[str, Any]:
        """The ``poses.jsonl`` line of a frame (joints from the state, in float64)."""
        state = fit.state[0].detach().cpu()
        joints = self.hand.joints(state.double()[None].to(self.device))[0].cpu()
        return {"frame": frame, "state": state.tolist(), "joints": joints.tolist(), "cost": fit.cost,
                "iterations": fit.iterations, "converged": fit.converged, "tracked": fit.tracked,
                "starts": fit.starts, "iou": list(fit.iou), "suspect": fit.suspect,
                **({"seen": list(fit.seen)} if fit.seen else {}),
                **({"tracked_state": fit.tracked_state[0].detach().cpu().tolist()}
                   if fit.tracked_state is not None else {})}


def idle_threads(limit: int) -> int:
    """This thread plus the cores left idle (the process's cores less the 1-minute load average, which
    counts this process too, rounded), at most ``limit`` and the cores: what a second thread may take
    without taking another process's core (:func:`_search_threads`, ``torchconic fit``'s kernel threads)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    try:
        idle = cores - os.getloadavg()[0]
    except (AttributeError, OSError):  # no load average (Windows): assume a free core
        idle = cores - 1.0
    return max(1, min(limit, cores, 1 + int(math.floor(idle + 0.5))))


# The most threads `torchconic fit` gives the C kernel by default (--kernel-threads): its normal
# equations split a 3-camera 320x240 frame into tiles of rows; measured on a 2-core AMD EPYC: 0.89 ms
# on one thread, 0.63 ms on two (cpu_kernel.py). More were not measured (no larger machine at hand).
KERNEL_THREADS = 2


def use_fit_threads(threads: int = 1, kernel_threads: Optional[int] = None) -> None:
    """Set this process's threads as ``torchconic fit`` does: torch's ops on ``threads`` (its default 1:
    fastest for these small tensors, and on a busy machine), the C kernel on ``kernel_threads``
    (:func:`~torchconic.cpu_kernel.set_threads`; None: :func:`idle_threads` up to :data:`KERNEL_THREADS`).
    The measurement scripts call it to time what ``fit`` runs."""
    torch.set_num_threads(threads)
    cpu_kernel.set_threads(idle_threads(KERNEL_THREADS) if kernel_threads is None else kernel_threads)


def _search_threads() -> int:
    """Threads for the search's batches: :func:`idle_threads` up to :data:`SEARCH_THREADS`.

    Measured on a 2-core machine whose cores were both busy with other work (3 cameras, 320x240, one
    torch thread): split in two, the search's LM took 1.27-1.76 s against 1.01-1.44 s unsplit (two
    batches' Python and setup: about 1.2 times the work of one), so a busy machine gets no split.
    The gain on a free core was not measured (no idle machine at hand); at best it halves the
    split parts.
    """
    return idle_threads(SEARCH_THREADS)


def _in_threads(work: Callable[[torch.Tensor], Any], x: torch.Tensor, threads: Optional[int] = None) -> List[Any]:
    """``work`` of contiguous shares of the states ``x`` (B, D) (views: ``work`` may write into them),
    run in ``threads`` threads (default :func:`_search_threads`; one share: in this thread): the results, in order.

    Each share is a batch of its own; the search's work (renders, LM) treats every state of a batch
    alone, so the results are those of one batch. The C kernel and torch release the GIL, so the
    shares run on as many cores. An exception in a share is raised here.
    """
    threads = _search_threads() if threads is None else threads
    parts = list(x.tensor_split(min(max(threads, 1), x.shape[0]))) if x.shape[0] else [x]
    if len(parts) == 1:
        return [work(parts[0])]
    results: List[Any] = [None] * len(parts)
    errors: List[Optional[BaseException]] = [None] * len(parts)
    grad = torch.is_grad_enabled()  # grad mode is per thread: the caller's, in every share

    def run(k: int) -> None:
        try:  # this thread's own share too: its kernel calls stay on one thread (the others are busy)
            with torch.set_grad_enabled(grad), cpu_kernel.one_thread():
                results[k] = work(parts[k])
        except BaseException as err:  # raised in the caller's thread below
            errors[k] = err

    helpers = [threading.Thread(target=run, args=(k,), name="torchconic-search") for k in range(1, len(parts))]
    for helper in helpers:
        helper.start()
    run(0)
    for helper in helpers:
        helper.join()
    for err in errors:
        if err is not None:
            raise err
    return results


class TrackHistory:
    """What the tracking policy carries from frame to frame (:func:`track_sequence` updates it in place).

    Give the same history to a later :func:`track_sequence` call to continue a sequence exactly as
    an uninterrupted run; :meth:`from_records` rebuilds it from saved frames (``--resume``).

    Attributes:
        state: (1, D) the last frame's pose (None before any frame).
        previous: (1, D) the pose of the frame before it when both were tracked (the motion
            model's velocity), else None.
        any_tracked: whether some frame was tracked (until then each frame starts as the first).
        last_tracked, last_good: whether the last frame was tracked, and tracked and not suspect.
        suspect_run: how many frames at the end were suspect in a row (the re-acquisition's count).
        recent_costs, recent_ious: the costs and lowest camera IoUs of the last ``suspect_window``
            tracked frames that were not suspect (the loss test's history).
        good_states: the last :data:`RECOVERY_MEMORY` such poses (the recovery's earlier poses).
        seen: the last frame's :attr:`FrameFit.seen` (the prediction's per-entry gains).
    """

    def __init__(self, window: int = TrackOptions.suspect_window):
        self.state: Optional[torch.Tensor] = None
        self.previous: Optional[torch.Tensor] = None
        self.any_tracked = self.last_tracked = self.last_good = False
        self.suspect_run = 0
        self.recent_costs: Deque[float] = collections.deque(maxlen=window)
        self.recent_ious: Deque[float] = collections.deque(maxlen=window)
        self.good_states: Deque[torch.Tensor] = collections.deque(maxlen=RECOVERY_MEMORY)
        self.seen: Tuple[float, ...] = ()

    def update(self, fit: FrameFit) -> None:
        """Take in the frame just fitted (or carried over)."""
        self.previous = self.state if fit.tracked and self.last_tracked else None
        self.state, self.seen = fit.state, fit.seen
        self.last_tracked, self.last_good = fit.tracked, fit.tracked and not fit.suspect
        self.suspect_run = self.suspect_run + 1 if fit.suspect else 0
        if fit.tracked:
            self.any_tracked = True
            if not fit.suspect:
                self.recent_costs.append(fit.cost)
                if fit.iou:  # an older run's record has none: unknown, not a perfect 1
                    self.recent_ious.append(min(fit.iou))
                self.good_states.append(fit.state)

    @classmethod
    def from_records(cls, records: Sequence[Dict[str, Any]], window: int, dtype: torch.dtype,
                     device="cpu") -> "TrackHistory":
        """The history after the ``poses.jsonl`` records (in order), as the run that wrote them had it.

        States read back from the file are bit-identical to the ones written, so the replay gives
        the same history; records of older runs (no ``iou`` / ``suspect``) count as good frames
        whose IoU is unknown: none enters ``recent_ious`` (an IoU of 1 there made the next frames'
        IoU look fallen, and sent them to the finger check).
        """
        history = cls(window)
        for r in records:
            # The tracking carried on from a refined frame's own fit (FrameFit.tracked_state).
            state = torch.tensor([r.get("tracked_state", r["state"])], dtype=dtype, device=device)
            history.update(FrameFit(state, r["cost"], r["iterations"], r["converged"], r["tracked"],
                                    iou=tuple(r.get("iou") or ()), suspect=r.get("suspect", False),
                                    seen=tuple(r.get("seen") or ())))
        return history


def track_sequence(tracker: Tracker, targets: Iterable[Union[np.ndarray, torch.Tensor]],
                   init: Optional[torch.Tensor] = None, history: Optional[TrackHistory] = None,
                   refine: bool = False, fixed: Optional[torch.Tensor] = None) -> Iterator[FrameFit]:
    """The tracking policy (see the module docstring) over ``targets``, one :class:`FrameFit` per frame.

    A generator: it takes the next target only after yielding the previous frame's fit, so
    ``targets`` may be a live stream (a generator of camera frames) and the caller can save each
    frame before the next is read. Calling it again with the same ``history`` continues exactly as
    an uninterrupted run.

    Args:
        tracker: the :class:`Tracker` (cameras, options, device).
        targets: any iterable of (C, H, W) silhouettes, numpy or tensor, in the tracker's cameras'
            order; a camera whose silhouette is all zeros makes the frame untracked.
        init: (1, D) the first tracked frame's start (e.g. :meth:`Dataset.init_state`); None: the
            options' ``placement``: the global search (:meth:`Tracker.search`) or the rest pose placed
            at the silhouettes' visual-hull centre (:meth:`Tracker.place`).
        history: a :class:`TrackHistory`, updated in place after every frame; None: a new one
            (the start of a sequence).
        refine: pass the fits through :func:`refine_sequence` where the tracker refines
            (:attr:`Tracker.refines`): each fit then comes out up to :data:`REFINE_WINDOW` frames
            after its target was read, refined. ``fixed``: the refined poses of the (at most two)
            tracked frames just before ``targets`` (a resumed run's), held by the refinement.

    Yields:
        :class:`FrameFit` per target: fitted (``tracked``), or the previous pose carried over (before
        any frame: ``init`` or the rest pose) with ``empty`` naming the empty cameras.

    Example (``masks()`` yields each new frame's (C, H, W) silhouettes from the cameras):
        >>> tracker = Tracker(HandModel.default(), cameras, TrackOptions())
        >>> history = TrackHistory()
        >>> for fit in track_sequence(tracker, masks(), history=history):
        ...     joints = tracker.hand.joints(fit.state)  # (1, J, 3) mm
    """
    tracked = _tracked(tracker, targets, init, history)
    try:
        if refine and tracker.refines:
            yield from refine_sequence(tracker, tracked, fixed)
        else:
            for _, fit, _ in tracked:
                yield fit
    finally:
        tracked.close()  # closes `targets` now (e.g. a reading thread), not when collected


def _tracked(tracker: Tracker, targets: Iterable[Union[np.ndarray, torch.Tensor]], init: Optional[torch.Tensor],
             history: Optional[TrackHistory]) -> Iterator[Tuple[torch.Tensor, FrameFit, Any]]:
    """:func:`track_sequence`'s policy: per target, the (1, C, H, W) target the frame was fitted to
    (the forearm cut), its :class:`FrameFit`, ``seconds`` set, and the frame as given where the
    refinement's data is cut at the fit (:meth:`Tracker.refined_data`), else None."""
    o = tracker.options
    h = TrackHistory(o.suspect_window) if history is None else history
    last = time.perf_counter()
    for frame in targets:
        # `frame` stays as given: a suspect frame's refit cuts it afresh at its fit (_recut).
        silhouettes = _erased(tracker, frame, h, init) if tracker.erases_forearm else frame
        target = tracker.target(silhouettes)
        fitted = target
        seen = target[0].flatten(1).any(-1).tolist()  # one device sync for all cameras
        empty = tuple(c for c, any_pixel in enumerate(seen) if not any_pixel)
        if empty:
            state = h.state
            if state is None:
                state = init if init is not None else tracker.hand.rest_state(1, dtype=tracker.dtype)
            fit = tracker.carry(target, state, empty)
        elif h.any_tracked:
            fit = _track_frame(tracker, target, h, frame)
        else:
            if init is not None:
                fit = tracker.fit(target, init, first=True)
            elif o.placement == "search":
                fit = tracker.search(target)
                if tracker.erases_forearm:  # found with the forearm in the data: refitted without it
                    erased = tracker.target(erase_forearm(frame, tracker.cameras, tracker.hand, fit.state,
                                                          at_border=True, beside=_beside(tracker)))
                    if not torch.equal(erased, target):
                        refit = tracker.fit(erased, fit.state, first=True)
                        fit, fitted = dataclasses.replace(refit, starts=fit.starts + 1), erased
            else:
                fit = tracker.fit(target, tracker.place(target), first=True)
            fit.suspect = tracker.suspect(fit, h.recent_costs, h.recent_ious)
            if fit.suspect and tracker.erases_forearm and init is not None:
                fit, fitted = _recut(tracker, frame, fitted, fit, None, h, at=init)
        if fit.tracked and tracker.weighs_seen:
            fit.seen = tracker.seen(target, fit.state)
        h.update(fit)
        cut = None
        if tracker.refines and tracker.erases_forearm:
            refined = tracker.refined_data(frame, fitted, fit)
            cut = frame if refined is not fitted else None  # cut at the fit: the chains cut it afresh
            fitted = refined
        fit.seconds = time.perf_counter() - last
        yield fitted, fit, cut
        last = time.perf_counter()


def refine_sequence(tracker: Tracker, tracked: Iterable[Tuple[Any, ...]],
                    fixed: Optional[torch.Tensor] = None) -> Iterator[FrameFit]:
    """The whole-sequence refinement (``TrackOptions.smoothness``) of a stream of fitted frames.

    Consecutive tracked frames are gathered into windows of :data:`REFINE_WINDOW` and each window
    is refitted at once (:meth:`Tracker.refine`), from the frames' own fits, with the refined poses
    of the two frames before it held; its last :data:`REFINE_OVERLAP` frames are not emitted but
    refitted again, from their own fits, with the next window. An untracked frame ends a window
    (emitted as it is, and nothing is held across it), and so does the end of the stream. Windows
    start at the first frame and after each emission, so a run resumed after its last emitted frame
    (with ``fixed``, the refined poses of the last two tracked frames before it) refines exactly
    as the uninterrupted one. A :class:`~torchconic.app.dataset.DataError` from ``tracked`` (a file
    that cannot be read) ends the window too: its frames come out, then the error.

    Args:
        tracker: the :class:`Tracker`.
        tracked: (target (1, C, H, W), :class:`FrameFit`) per frame, in order, or (target, fit,
            frame) with the frame as given (C, H, W) where ``target`` is its forearm cut at the fit
            (None where it is not), for :meth:`Tracker.retrack`'s chains to cut afresh.
        fixed: (K, D), K <= 2, the refined poses just before the stream; None: none.

    Yields:
        every frame's :class:`FrameFit`, in order, each once its window is refined; ``seconds``
        includes its share of the refinement (split over the frames the window emits).
    """
    held: Deque[torch.Tensor] = collections.deque(maxlen=2)
    if fixed is not None:
        held.extend(fixed.to(tracker.device, tracker.dtype).split(1))
    window: List[Tuple[torch.Tensor, FrameFit, Any]] = []

    def emit(keep: int) -> List[FrameFit]:
        start = time.perf_counter()
        frames = [frame for _, _, frame in window]
        fits = tracker.refine(torch.cat([t for t, _, _ in window]), [f for _, f, _ in window],
                              torch.cat(list(held)) if held else None, end=keep == 0,
                              frames=frames if any(frame is not None for frame in frames) else None)
        emitted = fits[:len(fits) - keep]
        share = (time.perf_counter() - start) / len(emitted)
        for fit in emitted:
            fit.seconds += share
            held.append(fit.state)
        del window[:len(emitted)]
        return emitted

    try:
        for target, fit, *frame in tracked:
            if not fit.tracked:
                if window:
                    last = window[-1][1].state  # the window's last frame's own fit
                    yield from emit(0)
                    if torch.equal(fit.state, last):  # the carried pose: the refined one
                        fit = dataclasses.replace(fit, state=held[-1], tracked_state=fit.state)
                held.clear()
                yield fit
                continue
            window.append((target, fit, frame[0] if frame else None))
            if len(window) == REFINE_WINDOW:
                yield from emit(REFINE_OVERLAP)
    except DataError:
        # A file that cannot be read mid-run: the frames fitted before it are refined and given out
        # first, so that they are kept (track_folder writes them); a resume starts again at their window.
        if window:
            yield from emit(0)
        raise
    if window:
        yield from emit(0)


def _window_start(records: Sequence[Dict[str, Any]]) -> int:
    """How many of ``records`` precede the start of the :func:`refine_sequence` window the next frame
    belongs to: windows start after an untracked frame and every ``REFINE_WINDOW - REFINE_OVERLAP``
    tracked frames after it."""
    start = 0
    for i, r in enumerate(records):
        if not r["tracked"]:
            start = i + 1
    step = REFINE_WINDOW - REFINE_OVERLAP
    return start + (len(records) - start) // step * step


def _held_states(records: Sequence[Dict[str, Any]], tracker: Tracker) -> Optional[torch.Tensor]:
    """(K, D), K <= 2: the poses of the tracked frames that end ``records`` (after the last untracked
    one), which :func:`refine_sequence` holds when a run resumes; None without any."""
    tail: List[List[float]] = []
    for r in reversed(records[-2:]):
        if not r["tracked"]:
            break
        tail.insert(0, r["state"])
    return torch.tensor(tail, dtype=tracker.dtype, device=tracker.device) if tail else None


def _erased(tracker: Tracker, silhouettes, h: TrackHistory, init: Optional[torch.Tensor]):
    """``silhouettes`` with the forearm erased at the hand's expected pose (before any frame: ``init``;
    none known, or after an untracked frame: unchanged). The pose is the motion prediction where
    the velocity is known (after a good frame), else the last pose, and the margin grows by the
    wrist's last motion: hand pixels must never be cut because the hand moved. A suspect last
    frame still cuts: an arm left in the data keeps the next frames suspect too. After a good frame
    on binary silhouettes, every view is cut when some view's data leave the image outside the
    hand's grown ellipses (``forearm="erase"``: ``erase_forearm(all_views=True)``; the hand's own
    fingers leaving the image are not an arm: measured, ``scripts/robustness.py`` over seeds 0-7,
    README) or reach the image border at all (``"erase-plane"``); otherwise (before any good frame,
    after a suspect one, or always with ``forearm="erase-border"``) only the views whose data beyond
    the cut reach the image border: where the pose is uncertain a hand that moved past the cut must
    not be cut. On the first frame, at its given start, ``forearm="erase"`` also cuts the views
    where the cut takes :data:`FIRST_CUT_SHARE` of the image (measured, ``scripts/forearm.py`` seed 9: the hand leaves
    a view at the border while its arm ends inside it, so the border rule kept the arm and the next
    16 frames were flagged; cutting every view there instead lost brisk sequences without a forearm,
    ``scripts/robustness.py`` 5 deg/frame 4 cameras seed 1: 100% -> 97.5% of frames within 10 mm).
    Each cut also takes the arm beside the hand where :func:`_beside` says so."""
    if h.state is None:
        # The first frame's given start is that frame's own pose: with forearm="erase" a view is also
        # cut where what the cut takes is 1% of the image (an arm that ends inside the view while the
        # hand leaves it; speckle beyond the cut is far less).
        if init is None:
            return silhouettes
        beside = _beside(tracker)
        return erase_forearm(silhouettes, tracker.cameras, tracker.hand, init, at_border=True, beside=beside,
                             cut_share=FIRST_CUT_SHARE if beside else 0.0)
    if not h.last_tracked:  # after a gap the hand may be anywhere: nothing to cut by
        return silhouettes
    pose, margin = h.state, MARGIN_MM
    if h.previous is not None and h.last_good:
        if tracker.options.motion == "velocity":
            pose = tracker.predict(h.state, h.previous, h.seen)
        # The wrist is the root joint, the state's first three entries (HandModel.joints[:, 0]).
        margin += float((h.state[0, :3].double() - h.previous[0, :3].double()).norm())
    # Every view once the pose is trusted and some view's data leave the image outside the hand's
    # grown ellipses (an arm leaves it somewhere; the views where it ends inside are then cut too);
    # "erase-plane": as soon as any data leave the image, the hand's own too. Field images (the
    # model's own renders) are exact: the band would only bias them.
    forearm, trusted = tracker.options.forearm, h.last_good and tracker.binary
    if forearm == "erase" and trusted:
        return erase_forearm(silhouettes, tracker.cameras, tracker.hand, pose, margin_mm=margin, at_border=True,
                             beside=True, all_views=True)
    every_view = forearm == "erase-plane" and trusted and touches_border(torch.as_tensor(silhouettes))
    return erase_forearm(silhouettes, tracker.cameras, tracker.hand, pose, margin_mm=margin, at_border=not every_view,
                         beside=_beside(tracker))


def _beside(tracker: Tracker) -> bool:
    """Whether the forearm's cuts also take the arm beside the hand (``erase_forearm(beside=True)``):
    ``forearm="erase"`` on binary silhouettes (field images are the model's own renders, without an arm)."""
    return tracker.options.forearm == "erase" and tracker.binary


def _track_frame(tracker: Tracker, target: torch.Tensor, h: TrackHistory, frame) -> FrameFit:
    """A frame after a tracked one: the start, the fit, the loss test, the forearm's cut at the fit
    (``frame``: the frame's data before any cut, :func:`_recut`), recovery and re-acquisition."""
    o, state = tracker.options, h.state
    start = state
    # The velocity is known between two tracked frames, and a suspect frame's motion is not extrapolated.
    if o.motion == "velocity" and h.previous is not None and h.last_good:
        start = tracker.choose_start(target, state, tracker.predict(state, h.previous, h.seen))
    fit = tracker.fit(target, start, anchor=start)
    fit.suspect = tracker.suspect(fit, h.recent_costs, h.recent_ious)
    if not fit.suspect and _drifting(o, fit, h):
        fit = tracker.check(target, fit, start, anchor=start)
        fit.suspect = tracker.suspect(fit, h.recent_costs, h.recent_ious)
    recut = None  # a refit kept by _recut or the arm refit: judged on other data than `target`
    if fit.suspect and tracker.erases_forearm:
        kept, _ = _recut(tracker, frame, target, fit, start, h)
        if kept.suspect and tracker.refits_arm and h.recent_ious:
            kept = _kept_refit(tracker, tracker.arm_refit(frame, kept, start), kept, h, gain=math.inf)
        if kept is not fit:
            fit = recut = kept
    if fit.suspect and o.recovery:
        earlier = [state] * (start is not state) + list(h.good_states)
        fit = tracker.recover(target, fit, start, earlier, anchor=start)
        fit.suspect = tracker.suspect(fit, h.recent_costs, h.recent_ious)
    if fit.suspect and o.recovery and o.placement == "search" and (
            h.suspect_run + 1 >= o.reacquire_after or not h.last_tracked):
        # Re-acquisition: still lost after a gap in the data or for `reacquire_after` frames, the
        # first frame's global search, kept where its silhouette cost is the lower (compared without
        # the temporal prior: the search has none).
        found = tracker.search(target, o.reacquire_rotations)
        if float(tracker.judge.cost(found.state, target)[0]) < float(tracker.judge.cost(fit.state, target)[0]):
            found.starts += fit.starts
            found.suspect = tracker.suspect(found, h.recent_costs, h.recent_ious)
            fit = found
    if not fit.suspect and tracker.polishes and fit is not recut:
        polished = tracker.polish(frame, target, fit, start)
        if polished is not fit:
            polished.suspect = tracker.suspect(polished, h.recent_costs, h.recent_ious)
            if not polished.suspect:
                fit = polished
    return fit


def _iou(counts: torch.Tensor) -> torch.Tensor:
    """Per image, from :meth:`~torchconic.renderer.SilhouetteRenderer.overlap`'s counts (..., 2): the
    intersection over the union's decided pixels, 1 where that union is empty; (...,) float64."""
    inter, union = counts[..., 0], counts[..., 1]
    return torch.where(union > 0, inter.double() / union.clamp_min(1).double(), torch.ones_like(union).double())


def _iou_fell(fit: FrameFit, recent_ious: Sequence[float], drop: float) -> bool:
    """Whether ``fit``'s lowest camera IoU is more than ``drop`` below the median of ``recent_ious`` (False
    without either): the loss test's relative IoU rule (``suspect_iou_drop``) and the finger check's
    (``finger_check``)."""
    return bool(recent_ious) and bool(fit.iou) and min(fit.iou) < statistics.median(recent_ious) - drop


def _drifting(o: TrackOptions, fit: FrameFit, h: TrackHistory) -> bool:
    """Whether a frame that passed the loss test gets the finger check (``finger_check``): after a good
    frame, its lowest camera IoU more than ``finger_check`` below the median of the recent good
    frames' (:func:`_iou_fell`, the loss test's rule with a smaller drop)."""
    return o.finger_check is not None and h.last_good and _iou_fell(fit, h.recent_ious, o.finger_check)


def _recut(tracker: Tracker, frame, target: torch.Tensor, fit: FrameFit, anchor: Optional[torch.Tensor],
           h: TrackHistory, at: Optional[torch.Tensor] = None) -> Tuple[FrameFit, torch.Tensor]:
    """A suspect frame's fit refitted on its data cut in every view at the fit itself, with the arm
    beside the hand (:func:`_beside`: ``forearm="erase"``, binary silhouettes; and some view's data
    leave the image, :func:`~torchconic.app.forearm.touches_border`); kept when the loss test then
    passes, or, still suspect (and flagged so), when its mean camera IoU is :data:`RECUT_GAIN`
    above the fit's; else ``fit`` as it is. Returns the fit kept and the data it was fitted and
    judged on (``target`` (1, C, H, W) for ``fit``, the cut for a refit). ``anchor`` (1, D): the
    frame's prediction, for the temporal prior.

    ``at`` (1, D): the first frame's given start (``anchor`` None): cut there and refitted from there
    (as a first frame, ``first_root_iterations``), not at the fit. That start is the frame's own
    pose, while the suspect fit may have a finger pulled away: measured on a test's frame (a 100 mm
    arm flexed, 3 cameras 160x120, ``tests/app/test_forearm_erase.py``), refitted from the fit on
    the cut at the fit the thumb's tip went from 11 to 25 mm off at IoU 0.99 (its data lie in the
    cut's undecided band, which the IoU counts for neither), from the start 3 mm. No recent frames
    are known there, so the refit is kept only where it passes the loss test, by its absolute IoU
    bound alone. Measured (``scripts/forearm.py`` seed 36 kept apart, a held-out sequence): the
    first frame's cut at its given start left a short arm in one view, under its 1% rule
    (:data:`FIRST_CUT_SHARE`); the frame was suspect at IoU 0.799, and so was every frame after it,
    each cut only in the views whose arm reaches the border (none here), until frame 24: 24 frames
    flagged, a fingertip 18 mm off; with this refit none flagged, the fingertips 2.45 -> 1.04 times
    the error without an arm. The first frame found by the search (or placed) gets no such refit:
    its fit is the only pose known, and the refit at a fit judged by the absolute bound alone is
    the risk described below. Not :func:`_erased`'s rule for every view (data on the border
    outside the hand's grown ellipses): measured with it, ``scripts/forearm.py`` seed 3 lost the hand
    (70% of frames within 10 mm instead of 100%); a suspect frame's fit may be the hand dragged down
    the arm, and its grown ellipses then cover the arm's border pixels.

    After a suspect frame only the views whose arm reaches the border are cut (:func:`_erased`), so
    an arm that ends inside a view stays in its data, lowers its IoU and keeps the later frames
    suspect, until the re-acquisition's search explains the arm with the hand (measured,
    ``scripts/forearm.py`` seed 3 before the cut beside the hand: the wrist 160 mm off from frame
    24). The fit is this frame's pose, not a frame's motion away, so its cut (with the plain margin)
    spares the hand. ``frame`` is the frame as given, cut afresh here, not the data cut at the
    prediction: after a suspect frame that cut has taken the arm off the views where it reaches the
    border, so the cut data touch no border and, judged by them, the refit never ran where an arm ends
    inside another view (measured, ``scripts/forearm.py`` over 23 sequences: the fingertips 1.40 ->
    1.28 times the error without an arm together, seed 22's flagged frames 15 -> 11, seed 9's 5 -> 0).
    Only with earlier good frames known (``h.recent_ious``): the loss test then
    compares the refit with them, while without them only the absolute IoU bound judges it
    (measured, seed 0: a refit just after a suspect first frame kept a lost finger, 23 mm off, at
    IoU 0.9, where the recovery found it).
    """
    first = at is not None
    if not (_beside(tracker) and (first or h.recent_ious) and touches_border(torch.as_tensor(frame))):
        return fit, target
    pose = fit.state if at is None else at.to(fit.state)
    cut = tracker.target(erase_forearm(frame, tracker.cameras, tracker.hand, pose))
    if torch.equal(cut, target):
        return fit, target
    refit = tracker.fit(cut, pose, first=True) if first else tracker.fit(cut, pose, anchor=anchor)
    kept = _kept_refit(tracker, refit, fit, h, gain=math.inf if first else None)
    return (kept, cut) if kept is refit else (fit, target)


def _kept_refit(tracker: Tracker, refit: Optional[FrameFit], fit: FrameFit, h: TrackHistory,
                gain: Optional[float] = None) -> FrameFit:
    """A suspect frame's ``refit`` (:func:`_recut`'s, :meth:`Tracker.arm_refit`'s) kept when it passes
    the loss test against ``h``'s recent frames, or, still suspect, when its mean camera IoU is
    ``gain`` (None: :data:`RECUT_GAIN`, read at the call) above ``fit``'s (its starts then counting
    ``fit``'s too); else ``fit`` (also for no refit, None)."""
    if refit is None:
        return fit
    gain = RECUT_GAIN if gain is None else gain
    refit.suspect = tracker.suspect(refit, h.recent_costs, h.recent_ious)
    if refit.suspect and not sum(refit.iou) > sum(fit.iou) + gain * len(fit.iou):
        return fit
    refit.starts += fit.starts
    return refit


# --------------------------------------------------------------------------- run folders

def _hand_digest(hand) -> str:
    return hashlib.sha256(json.dumps(hand.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


def run_description(data: str, hand, hand_file: Optional[str], options: TrackOptions) -> Dict[str, Any]:
    """What ``run.json`` records: everything that decides the poses (not the device)."""
    return {"format": "torchconic-run", "version": 1, "data": os.path.abspath(data),
            "hand": None if hand_file is None else os.path.abspath(hand_file), "hand_digest": _hand_digest(hand),
            "options": dataclasses.asdict(options)}


# Options added after run.json first recorded options, with what a run.json without them meant:
# the old first-frame placement, no recovery and no motion model. The search's and the recovery's
# sizes do not matter without them, and the loss test's only flag frames (older records have no
# flag), so any values of those match.
_ADDED_OPTIONS = {"placement": "hull", "recovery": False, "motion": "none", "interpenetration": 0.0,
                  "sharp_saturation": None, "fine_saturation": None, "temporal": 0.0, "forearm": "none",
                  "finger_sweep": False, "finger_check": None, "velocity_gain": 1.0,
                  "unseen_gain": 1.0, "release": None, "reseed": None, "polish": None, "arm_refit": False,
                  "smoothness": None, "retrack": None, "ignore_undecided": False}
_FLAG_OPTIONS = ("suspect_iou", "suspect_cost", "suspect_window", "suspect_iou_drop", "search_rotations",
                 "reacquire_rotations", "search_starts",
                 "search_iterations", "recovery_starts", "recovery_keep", "sharp_iterations", "fine_iterations",
                 "reacquire_after", "release_iterations", "smooth_iterations")
# Options that decide nothing while another is at its idle value, so any values of them match then:
# the prediction's gains without a motion prediction, the release without the temporal prior, the
# finger check's re-seeds without the check (all: the paper's tracker), the polish and the arm refit
# without the forearm's default cut, the undecided pixels without any cut, the refinement's iterations
# and backward chains without the refinement.
_IDLE_OPTIONS = (("motion", "none", ("velocity_gain", "unseen_gain")),
                 ("smoothness", None, ("smooth_iterations", "retrack")),
                 ("temporal", 0, ("release", "release_iterations")),
                 ("finger_check", None, ("reseed",)),
                 *((("forearm", cut, ("polish", "arm_refit")) for cut in ("erase-plane", "erase-border"))),
                 ("forearm", "none", ("polish", "arm_refit", "ignore_undecided")))


def _differences(old: Dict[str, Any], new: Dict[str, Any]) -> List[str]:
    options = old.get("options") or {}
    if isinstance(options, dict) and "search_rotations" in options and "reacquire_rotations" not in options:
        # Before reacquire_rotations, re-acquisition screened search_rotations orientations.
        options = {**options, "reacquire_rotations": options["search_rotations"]}
    if isinstance(options, dict) and "iterations" in options:  # fill in what an older run.json lacks
        older = {k: v for k, v in _ADDED_OPTIONS.items() if k not in options}
        if older:
            flags = {k: new["options"][k] for k in _FLAG_OPTIONS if k not in options}
            options = {**older, **flags, **options}
    for option, idle, moot in _IDLE_OPTIONS:
        if isinstance(options, dict) and options.get(option) == new["options"].get(option) == idle:
            options = {**options, **{k: new["options"].get(k) for k in moot}}
    flat_old = {**{k: v for k, v in old.items() if k != "options"}, **options}
    flat_new = {**{k: v for k, v in new.items() if k != "options"}, **new["options"]}
    keys = list(flat_new) + ["frames"] * ("frames" not in flat_new)  # a selection, or none, must match too
    return [f"{k} {flat_old.get(k)!r} vs {flat_new.get(k)!r}" for k in keys
            if k not in ("device",) and flat_old.get(k) != flat_new.get(k)]


def read_run(out: str) -> Dict[str, Any]:
    """``out/run.json`` as a dict ({} when there is none).

    Raises:
        RunError: the file exists but cannot be read or is not a JSON object (one line, ending
            ``"; use --overwrite to replace the run"``).
    """
    path = os.path.join(out, "run.json")
    if not os.path.exists(path):
        return {}
    try:
        run = read_json(path, RunError)
    except RunError as err:
        raise RunError(f"{err}; use --overwrite to replace the run") from None
    if not isinstance(run, dict):
        raise RunError(f"{path}: expected a JSON object; use --overwrite to replace the run")
    return run


def run_hand(out: str):
    """The :class:`~torchconic.hand.HandModel` of the run in ``out`` (``run.json``'s ``hand`` file; the
    default hand when none is recorded)."""
    hand_file = read_run(out).get("hand")
    return HandModel.default() if hand_file is None else HandModel.from_file(hand_file)


def prepare_run(out: str, description: Dict[str, Any], frames: List[str], resume: bool,
                overwrite: bool) -> List[Dict[str, Any]]:
    """Check ``out`` against this run and return the pose records already done (resume), else [].

    Raises:
        RunError: ``out`` holds another run (or an unknown ``poses.jsonl``), or this run without
            ``resume`` / ``overwrite``.
    """
    run_path, poses_path = os.path.join(out, "run.json"), os.path.join(out, "poses.jsonl")
    if os.path.exists(out) and not os.path.isdir(out):
        raise RunError(f"{out}: exists and is not a folder")
    has_run, has_poses = os.path.exists(run_path), os.path.exists(poses_path)
    if overwrite or not (has_run or has_poses):
        return []
    if not has_run:
        raise RunError(f"{poses_path}: exists but {run_path} does not (not a torchconic fit folder); "
                       "use --overwrite to replace it")
    diffs = _differences(read_run(out), description)
    if diffs:
        raise RunError(f"{out}: holds a different run ({'; '.join(diffs)}); use --overwrite to replace it "
                       "or choose another --out")
    records, dropped = read_records(poses_path, POSE_KEYS, drop_partial=True) if has_poses else ([], False)
    if not resume:
        raise RunError(f"{out}: already holds this run ({len(records)} of {len(frames)} frames); "
                       "use --resume to continue it or --overwrite to start again")
    for i, record in enumerate(records):
        if i >= len(frames) or record["frame"] != frames[i]:
            raise RunError(f"{poses_path}: line {i + 1}: frame {record['frame']!r} is not the data's frame "
                           f"{frames[i] if i < len(frames) else '(none left)'!r}; use --overwrite to start again")
    if dropped:
        log.info("dropped the partial last line of %s", poses_path)
    return records


def track_folder(data: str, out: str, hand, options: TrackOptions = TrackOptions(), hand_file: Optional[str] = None,
                 device="cpu", resume: bool = False, overwrite: bool = False,
                 progress: Optional[Callable[[int, int], None]] = None,
                 frames: Optional[slice] = None) -> Dict[str, Any]:
    """Track every frame of the data folder ``data`` (or ``frames`` of them) into ``out/poses.jsonl``.

    Args:
        data: the data folder (:class:`~torchconic.app.dataset.Dataset` layout).
        out: the output folder (created).
        hand: :class:`~torchconic.hand.HandModel`; ``hand_file`` is recorded in ``run.json``.
        options: :class:`TrackOptions`.
        device: where to fit.
        resume, overwrite: see :func:`prepare_run`.
        progress: called as ``progress(done, total)`` after each frame.
        frames: a slice of the data's frames to track (``fit --start/--stop/--step``); recorded in
            ``run.json``, so a resume with another selection is refused. None: all of them.

    Returns:
        a summary: frames, tracked, not_tracked (names), converged, new_frames, seconds (of this call),
        frames_per_second (new frames / seconds, None when there were none: the whole loop's rate,
        reading, the first frame's search, recoveries and writing included), steady_frames (new frames
        tracked from one LM start: no search, recovery or re-acquisition), steady_seconds (their time
        in the loop, :attr:`FrameFit.seconds`: from the previous frame's end, waiting for its
        silhouettes and fitting it, and its share of the whole-sequence refinement),
        steady_frames_per_second (steady_frames / steady_seconds, None without any) and poses (the
        file).

    Raises:
        DataError, CameraFileError, PoseFileError, RunError: one-line messages.
    """
    dataset = Dataset.open(data)
    description = run_description(data, hand, hand_file, options)
    if frames is not None and frames != slice(None):
        dataset = dataset.select(frames)
        description["frames"] = [frames.start, frames.stop, frames.step]
    done = prepare_run(out, description, dataset.frames, resume, overwrite)
    methods = dataset.choose_methods(options.silhouette, options.threshold)
    tracker = Tracker(hand, dataset.cameras, options, binary=dataset.binary, device=device)
    if tracker.refines and len(done) < len(dataset):
        # Resumed within a window of the refinement (interrupted while it wrote a window's frames):
        # from that window's start, so that its frames are refined as in the uninterrupted run.
        done = done[:_window_start(done)]
    log.info("tracking %d frames of %d cameras (%dx%d) on %s in %s, saturation %g%s", len(dataset),
             len(dataset.cameras), dataset.cameras.width, dataset.cameras.height, device, options.dtype,
             tracker.saturation, f"; resuming after {len(done)} frames" if done else "")
    os.makedirs(out, exist_ok=True)
    poses_path = os.path.join(out, "poses.jsonl")
    write_records(poses_path, done)  # exactly the frames kept (drops a partial last line)
    with open(os.path.join(out, "run.json"), "w", encoding="utf-8") as f:
        json.dump({**description, "silhouettes": dict(zip(dataset.cameras.names, methods)),
                   "device": str(device)}, f, indent=1)
        f.write("\n")

    def targets():
        # The next frames' silhouettes are read in a background thread while the tracker fits this one
        # (SilhouettePrefetch: the same arrays, and a file's error raised at its own frame).
        with dataset.prefetched(range(len(done), len(dataset)), PREFETCH_FRAMES) as frames_read:
            for index in range(len(done), len(dataset)):
                try:
                    _, silhouettes, _ = next(frames_read)
                except DataError as err:
                    raise DataError(f"{err} (the {index} frames before it are kept in {poses_path}: fix the "
                                    "file and rerun with --resume)") from None
                yield silhouettes

    # The policy's history, as the uninterrupted run had it (older records: no "suspect", not flagged).
    history = TrackHistory.from_records(done, options.suspect_window, tracker.dtype, tracker.device)
    fits = track_sequence(tracker, targets(), init=dataset.init_state(tracker.hand, tracker.dtype), history=history,
                          refine=True, fixed=_held_states(done, tracker))
    records = list(done)
    start = time.perf_counter()
    if progress:
        progress(len(done), len(dataset))
    steady_frames, steady_seconds = 0, 0.0
    try:
        with open(poses_path, "a", encoding="utf-8") as f:
            for index, fit in enumerate(fits, start=len(done)):
                frame = dataset.frames[index]
                if fit.empty:
                    names = ", ".join(dataset.files[c][index] for c in fit.empty)
                    log.warning("%s: empty silhouette; frame %s not tracked, previous pose carried over", names,
                                frame)
                record = tracker.record(frame, fit)
                append_record(f, record)
                records.append(record)
                if progress:
                    progress(index + 1, len(dataset))
                if fit.tracked and fit.starts == 1:  # one LM start: no search, recovery or re-acquisition
                    steady_frames += 1
                    steady_seconds += fit.seconds
    finally:
        fits.close()  # on any error (or Ctrl-C): closes targets(), which stops the reading thread now
    seconds = time.perf_counter() - start
    new = len(records) - len(done)
    summary = {"frames": len(records), "tracked": sum(r["tracked"] for r in records),
               "not_tracked": [r["frame"] for r in records if not r["tracked"]],
               "converged": sum(r["converged"] for r in records), "new_frames": new, "seconds": seconds,
               "frames_per_second": new / seconds if new and seconds > 0 else None,
               "steady_frames": steady_frames, "steady_seconds": steady_seconds,
               "steady_frames_per_second": steady_frames / steady_seconds if steady_frames and steady_seconds > 0
               else None,
               "poses": poses_path}
    with open(os.path.join(out, "summary.json"), "w", encoding="utf-8") as f:
        json.dump(summary, f, indent=1)
        f.write("\n")
    return summary
