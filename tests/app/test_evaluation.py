import json
import sys

import matplotlib
import numpy as np
import pytest

from torchconic.app.evaluation import format_report, joint_errors, plot_errors, read_truth
from torchconic.app.poses import PoseFileError


def _records(offsets, tracked=None):
    """Frames whose 3 joints are displaced by the given (3,) offsets (mm) from zero."""
    return [{"frame": f"{k:06d}", "joints": (np.zeros((3, 3)) + np.asarray(o)).tolist(), "state": [0.0],
             "tracked": True if tracked is None else tracked[k]} for k, o in enumerate(offsets)]


def test_errors_per_frame_and_overall():
    truth = _records([[0, 0, 0]] * 3)
    poses = _records([[3, 4, 0], [0, 0, 1], [0, 0, 0]], tracked=[True, False, True])
    poses[2]["joints"][1] = [0.0, 6.0, 0.0]  # one joint 6 mm off
    result = joint_errors(poses, truth)
    assert [r["mean_mm"] for r in result["frames"]] == pytest.approx([5.0, 1.0, 2.0])
    assert [r["max_mm"] for r in result["frames"]] == pytest.approx([5.0, 1.0, 6.0])
    assert result["mean_mm"] == pytest.approx(8 / 3) and result["max_mm"] == pytest.approx(6.0)
    assert result["tracked"] == 2 and result["frames_evaluated"] == 3
    report = format_report(result)
    assert report.splitlines()[0].split() == ["frame", "mean_mm", "max_mm", "tracked"]
    assert "000001          1.00     1.00  no" in report
    assert report.splitlines()[-1].split() == ["overall", "2.67", "6.00", "2/3"]


def test_frames_are_matched_by_name():
    truth = _records([[0, 0, 0], [1, 0, 0]])[::-1]
    assert joint_errors(_records([[0, 0, 0]]), truth)["mean_mm"] == 0.0


def test_bad_input():
    truth = _records([[0, 0, 0]])
    with pytest.raises(PoseFileError, match="no frames"):
        joint_errors([], truth)
    with pytest.raises(PoseFileError, match="truth.jsonl: no ground truth for frame '000001'"):
        joint_errors(_records([[0, 0, 0]] * 2), truth, "truth.jsonl")
    short = _records([[0, 0, 0]])
    short[0]["joints"] = short[0]["joints"][:2]
    with pytest.raises(PoseFileError, match="3 joints, the fit has 2"):
        joint_errors(short, truth)


@pytest.mark.parametrize("frames", [1, 40])
def test_plot(frames):
    rng = np.random.default_rng(0)
    offsets = rng.uniform(0, 5, (frames, 3))
    tracked = [k % 7 != 3 for k in range(frames)]
    image = plot_errors(joint_errors(_records(offsets, tracked), _records(np.zeros((frames, 3)))), size=(300, 500))
    assert image.shape == (300, 500, 3) and image.dtype == np.uint8
    red, blue = (image[..., 2] > 150) & (image[..., 0] < 100), (image[..., 0] > 150) & (image[..., 2] < 100)
    assert red.sum() > 10 and blue.sum() > 10  # both curves are drawn
    shaded = (np.abs(image.astype(int) - 224) <= 2).all(-1)
    assert (shaded.sum() > 500) == (frames > 3)  # untracked frames (3, 10, ...) are shaded grey


def test_plot_has_the_default_size_and_leaves_matplotlib_state_alone():
    backend = matplotlib.get_backend()
    result = joint_errors(_records([[1, 0, 0], [0, 2, 0]]), _records([[0, 0, 0]] * 2))
    image = plot_errors(result)
    assert image.shape == (360, 640, 3) and image.dtype == np.uint8 and image.flags.c_contiguous
    assert matplotlib.get_backend() == backend  # no backend switch, no pyplot figure left open
    pyplot = sys.modules.get("matplotlib.pyplot")
    assert pyplot is None or pyplot.get_fignums() == []


def test_truth_with_joints_only_is_scored(tmp_path):
    # 3D joints from another source, no state: read_truth (what `evaluate --truth` calls) takes them.
    path = tmp_path / "mocap.jsonl"
    lines = [{"frame": f"{k:06d}", "joints": (np.zeros((3, 3)) + [0, 0, k]).tolist()} for k in range(2)]
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    truth = read_truth(str(path))
    result = joint_errors(_records([[0, 0, 0], [0, 0, 0]]), truth, str(path))
    assert [r["mean_mm"] for r in result["frames"]] == pytest.approx([0.0, 1.0])
    path.write_text(json.dumps({"frame": "000000", "joints": [[0, 0]]}) + "\n")
    with pytest.raises(PoseFileError, match=r"mocap.jsonl: line 1: joints"):
        read_truth(str(path))
    path.write_text(json.dumps({"frame": "000000", "state": [0.0]}) + "\n")
    with pytest.raises(PoseFileError, match="joints: missing"):
        read_truth(str(path))
