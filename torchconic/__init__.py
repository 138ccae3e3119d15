"""torchconic: differentiable conic-field silhouettes of ellipsoid bodies (Kaimakis & Lasenby 2007).

The library, in the order the data flows: state -> :mod:`~torchconic.skeleton` ->
:mod:`~torchconic.hand` (ellipsoids) -> :mod:`~torchconic.projection` (conics, eqs 15-17) ->
:mod:`~torchconic.raster` (fields, eqs 18-19) -> :mod:`~torchconic.renderer` ->
:mod:`~torchconic.jacobian` (eqs 21-39) -> :mod:`~torchconic.solvers` (GN / LM, eq. 3) ->
:mod:`~torchconic.multistart` (the best of several starts, the finger sweep); :mod:`~torchconic.priors` adds
residuals to any model (interpenetration, a temporal pull), :mod:`~torchconic.sequence` fits a
window of frames at once under a smoothness prior, :mod:`~torchconic.calibration` fits the hand's
shape to many frames at once, :mod:`~torchconic.forearm` adds a forearm to a hand.
The tracking application (data folders, the tracker, the ``torchconic`` command) is
:mod:`torchconic.app`; importing the library does not import it (nor OpenCV).
"""
from .calibration import CalibrationOptions, CalibrationResult, calibrate
from .cameras import CameraFileError, Cameras
from .ellipsoids import ellipsoid_dual_quadric
from .errors import ShapeError, TorchconicError
from .forearm import with_forearm
from .hand import HandModel
from .hand_file import HandFileError
from .multistart import StartSpread, fit_multistart, sweep_fingers
from .projection import Conics, dual_quadric_to_conic, project_ellipsoids
from .renderer import RenderSettings, SilhouetteRenderer, render_conics, render_dual_quadrics, render_ellipsoids
from .rotations import quat_to_rotmat, rotvec_to_quat, rotvec_to_rotmat
from .solvers import FitOptions, FitResult, FitStatus, fit, fit_staged

__version__ = "0.1.0"

__all__ = [
    "CameraFileError", "Cameras", "Conics", "FitOptions", "FitResult", "FitStatus", "HandFileError", "HandModel",
    "RenderSettings", "ShapeError", "SilhouetteRenderer", "TorchconicError", "dual_quadric_to_conic",
    "ellipsoid_dual_quadric", "fit", "fit_staged", "project_ellipsoids", "quat_to_rotmat", "render_conics",
    "render_dual_quadrics", "render_ellipsoids", "rotvec_to_quat", "rotvec_to_rotmat", "StartSpread",
    "fit_multistart", "sweep_fingers", "CalibrationOptions", "CalibrationResult", "calibrate", "with_forearm",
]
