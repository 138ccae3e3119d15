"""Pose files: poses.jsonl / ground_truth.jsonl writing and reading."""
import json
import re

import pytest

from torchconic.errors import InputFileError, TorchconicError
from torchconic.app.poses import JOINT_TRUTH_KEYS, POSE_KEYS, TRUTH_KEYS, PoseFileError, append_record, read_records

RECORD = {"frame": "000000", "state": [0.1] * 26, "joints": [[1.0, 2.0, 3.0]] * 26, "cost": 1.5,
          "iterations": 7, "converged": True, "tracked": True}


def test_round_trip_is_exact(tmp_path):
    path = tmp_path / "poses.jsonl"
    records = [dict(RECORD, frame=f"{k:06d}", state=[0.1 + k / 3] * 26) for k in range(3)]
    with open(path, "w") as f:
        for r in records:
            append_record(f, r)
    back, dropped = read_records(str(path), POSE_KEYS)
    assert back == records and not dropped


def test_partial_last_line_is_dropped_only_when_asked(tmp_path):
    path = tmp_path / "poses.jsonl"
    path.write_text(json.dumps(RECORD) + "\n" + json.dumps(RECORD)[:40])
    records, dropped = read_records(str(path), POSE_KEYS, drop_partial=True)
    assert len(records) == 1 and dropped
    with pytest.raises(PoseFileError, match="poses.jsonl"):
        read_records(str(path), POSE_KEYS)


@pytest.mark.parametrize("change,field", [(dict(state=[float("nan")]), "state"), (dict(frame=3), "frame"),
                                          (dict(joints=[[1, 2]]), "joints")])
def test_malformed_record_names_the_field(tmp_path, change, field):
    path = tmp_path / "truth.jsonl"
    bad = {k: v for k, v in dict(RECORD, **change).items()}
    path.write_text(json.dumps(RECORD) + "\n" + json.dumps(bad).replace("NaN", "1e999") + "\n")
    with pytest.raises(PoseFileError) as err:
        read_records(str(path))
    assert field in str(err.value) and "\n" not in str(err.value)


def test_missing_key_and_missing_file(tmp_path):
    path = tmp_path / "poses.jsonl"
    path.write_text(json.dumps({k: v for k, v in RECORD.items() if k != "cost"}) + "\n")
    with pytest.raises(PoseFileError, match="cost: missing"):
        read_records(str(path), POSE_KEYS)
    with pytest.raises(PoseFileError, match="no such file"):
        read_records(str(tmp_path / "nope.jsonl"))



HUGE = 10 ** 400  # a JSON integer too big for a double: math.isfinite overflows on it


@pytest.mark.parametrize("number", [HUGE, -HUGE, float("nan"), float("inf"), float("-inf")],
                         ids=["400 digits", "-400 digits", "NaN", "Infinity", "-Infinity"])
@pytest.mark.parametrize("field", ["state", "joints"])
def test_numbers_that_are_not_finite_doubles_are_refused(tmp_path, field, number):
    path = tmp_path / "poses.jsonl"
    bad = dict(RECORD, **{field: [number] * 26 if field == "state" else [[number, 0, 0]] * 26})
    path.write_text(json.dumps(RECORD) + "\n" + json.dumps(bad) + "\n")  # NaN, Infinity: Python's literals
    with pytest.raises(PoseFileError) as err:
        read_records(str(path), POSE_KEYS)
    message = str(err.value)
    assert message.startswith(f"{path}: line 2: {field}: expected ") and "finite" in message
    assert "\n" not in message and len(message) < 200 + len(str(path))


@pytest.mark.parametrize("field,value", [("cost", "cheap"), ("cost", HUGE), ("iterations", -1), ("iterations", 2.5),
                                         ("converged", 1), ("tracked", "yes")],
                         ids=["cost-text", "cost-400 digits", "iterations-negative", "iterations-2.5", "converged-1",
                              "tracked-text"])
def test_the_fit_fields_of_poses_are_checked(tmp_path, field, value):
    path = tmp_path / "poses.jsonl"
    path.write_text(json.dumps(dict(RECORD, **{field: value})) + "\n")
    with pytest.raises(PoseFileError, match=f"^{re.escape(str(path))}: line 1: {field}: expected "):
        read_records(str(path), POSE_KEYS)
    read_records(str(path))  # ground truth has no such field


def test_pose_file_errors_are_torchconic_file_errors(tmp_path):
    assert issubclass(PoseFileError, InputFileError) and issubclass(PoseFileError, TorchconicError)
    path = tmp_path / "poses.jsonl"
    path.write_text('{"frame": "0",\n')
    with pytest.raises(PoseFileError, match=f"^{re.escape(str(path))}: line 1: invalid JSON at line 1 column"):
        read_records(str(path))


def test_truth_with_joints_only(tmp_path):
    # Ground truth from other sources: no state; the state is still required where asked for.
    path = tmp_path / "truth.jsonl"
    path.write_text(json.dumps({"frame": "000000", "joints": [[1.0, 2.0, 3.0]] * 4}) + "\n")
    records, _ = read_records(str(path), JOINT_TRUTH_KEYS)
    assert records == [{"frame": "000000", "joints": [[1.0, 2.0, 3.0]] * 4}]
    with pytest.raises(PoseFileError, match="line 1: state: missing"):
        read_records(str(path), TRUTH_KEYS)
    path.write_text(json.dumps({"frame": "000000", "joints": [[1.0, 2.0, 3.0]], "state": []}) + "\n")
    with pytest.raises(PoseFileError, match="state: expected at least one number"):
        read_records(str(path), JOINT_TRUTH_KEYS)  # a state that is there is still checked


@pytest.mark.parametrize("value", [[0.5, 1.5], [-0.1], "all", [float("nan")]], ids=["above-1", "negative", "text", "NaN"])
def test_the_seen_shares_of_poses_are_checked(tmp_path, value):
    path = tmp_path / "poses.jsonl"
    path.write_text(json.dumps(dict(RECORD, seen=[0.25] * 26)) + "\n" + json.dumps(dict(RECORD, seen=value)) + "\n")
    with pytest.raises(PoseFileError, match=f"^{re.escape(str(path))}: line 2: seen: expected a list of numbers in "):
        read_records(str(path), POSE_KEYS)
