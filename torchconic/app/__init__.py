"""The tracking application built on the library: data folders in, poses, overlays and reports out.

:mod:`~torchconic.app.dataset` (data folders -> silhouettes), :mod:`~torchconic.app.tracking`
(the tracking policy over a sequence of targets, and run folders), :mod:`~torchconic.app.synth`
and :mod:`~torchconic.app.gestures` (synthetic sequences), :mod:`~torchconic.app.poses`
(pose files), :mod:`~torchconic.app.overlay` and :mod:`~torchconic.app.evaluation` (what a
user looks at), :mod:`~torchconic.app.progress`, and :mod:`~torchconic.app.cli` (the
``torchconic`` command). Unlike the library it uses OpenCV, tqdm and matplotlib.
"""
from .dataset import DataError, Dataset
from .gestures import gesture_states
from .synth import synthesize
from .tracking import FrameFit, TrackOptions, Tracker, track_folder, track_sequence

__all__ = ["DataError", "Dataset", "FrameFit", "TrackOptions", "Tracker", "gesture_states", "synthesize", "track_folder",
           "track_sequence"]
