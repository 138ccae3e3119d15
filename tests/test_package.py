"""The library's public surface: what `import torchconic` gives, and what it does not pull in."""
import subprocess
import sys

import torchconic as tc


def test_public_api_is_small_and_importable():
    assert 15 <= len(tc.__all__) <= 30
    for name in tc.__all__:
        assert getattr(tc, name) is not None, name
    # Test references and the application stay out of the top level.
    for name in ("rasterize_dense", "rasterize_culled", "check_shape", "Dataset", "Tracker", "track_folder"):
        assert not hasattr(tc, name), name


def test_every_user_error_is_a_torchconic_error():
    for cls in (tc.ShapeError, tc.HandFileError, tc.CameraFileError):
        assert issubclass(cls, tc.TorchconicError) and issubclass(cls, ValueError)


def test_the_library_imports_neither_opencv_nor_kornia_nor_the_app():
    # (tqdm is left out of the check: torch itself imports it.)
    code = ("import sys, torchconic, torchconic.renderer, torchconic.solvers\n"
            "torchconic.HandModel.default()\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('cv2', 'kornia', 'matplotlib')"
            " or m.startswith('torchconic.app'))\n"
            "print(bad)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
