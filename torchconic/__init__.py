"""torchconic: differentiable conic-field silhouettes of ellipsoid bodies (Kaimakis & Lasenby 2007).

Data flow: state -> :mod:`~torchconic.skeleton` -> :mod:`~torchconic.ellipsoids`
-> :mod:`~torchconic.projection` (conics) -> :mod:`~torchconic.raster` (fields)
-> :mod:`~torchconic.renderer`; fitting in :mod:`~torchconic.solvers`, tracking data folders in
:mod:`~torchconic.dataset` and :mod:`~torchconic.tracking`.
"""
from .cameras import CameraFileError, Cameras
from .check import ShapeError, check_shape
from .dataset import DataError, Dataset
from .ellipsoids import dual_quadric_to_ellipsoid, ellipsoid_dual_quadric, ellipsoid_shape, ellipsoid_to_dual_quadric
from .gestures import gesture_states
from .hand import HandFileError, HandModel
from .projection import Conics, conic_matrix, dual_quadric_to_conic, project_ellipsoids
from .raster import rasterize_culled, rasterize_dense
from .renderer import SilhouetteRenderer, render_conics, render_dual_quadrics, render_ellipsoids
from .rotations import quat_to_rotmat, rotvec_to_quat, rotvec_to_rotmat
from .skeleton import BonePoses, forward_kinematics
from .solvers import FitOptions, FitResult, FitStatus, fit, fit_staged
from .synth import synthesize
from .tracking import TrackOptions, Tracker, track_folder

__version__ = "0.1.0"

__all__ = [
    "BonePoses", "CameraFileError", "Cameras", "Conics", "DataError", "Dataset", "FitOptions", "FitResult", "FitStatus",
    "HandFileError", "HandModel", "ShapeError", "SilhouetteRenderer", "TrackOptions", "Tracker", "check_shape",
    "conic_matrix",
    "dual_quadric_to_conic", "dual_quadric_to_ellipsoid", "ellipsoid_dual_quadric", "ellipsoid_shape",
    "ellipsoid_to_dual_quadric", "fit", "fit_staged", "forward_kinematics", "gesture_states", "project_ellipsoids",
    "quat_to_rotmat",
    "rasterize_culled", "rasterize_dense", "render_conics", "render_dual_quadrics", "render_ellipsoids",
    "rotvec_to_quat", "rotvec_to_rotmat", "synthesize", "track_folder",
]
