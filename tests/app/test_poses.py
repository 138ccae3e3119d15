"""Pose files: poses.jsonl / ground_truth.jsonl writing and reading."""
import json

import pytest

from torchconic.app.poses import POSE_KEYS, PoseFileError, append_record, read_records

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
