"""Pose files: ``poses.jsonl`` (tracker output) and ``ground_truth.jsonl`` (``torchconic synth``).

One JSON object per line, one line per frame, in frame order::

    {"frame": "000000", "state": [26], "joints": [[x, y, z], ...], "cost": c, "iterations": n,
     "converged": true, "tracked": true}

``ground_truth.jsonl`` has the ``frame``, ``state`` and ``joints`` keys. Joints are in mm, in
``HandModel.joints`` order. Floats are written with ``repr`` precision, so a state read back is
bit-identical to the one written (float32 and float64): ``--resume`` relies on it.
"""
from __future__ import annotations

import json
import math
import os
from typing import IO, Any, Dict, List, Sequence, Tuple

__all__ = ["PoseFileError", "append_record", "read_records"]

POSE_KEYS = ("frame", "state", "joints", "cost", "iterations", "converged", "tracked")
TRUTH_KEYS = ("frame", "state", "joints")


class PoseFileError(ValueError):
    """A pose file cannot be read; the one-line message names the file, the line and the field."""


def append_record(f: IO[str], record: Dict[str, Any]) -> None:
    """Write one record as a line and push it to the disk, so that a killed run keeps it."""
    f.write(json.dumps(record, allow_nan=False) + "\n")
    f.flush()
    os.fsync(f.fileno())


def _numbers(value: Any) -> bool:
    return isinstance(value, list) and all(
        type(v) in (int, float) and math.isfinite(v) for v in value)


def _check(record: Any, keys: Sequence[str], where: str) -> None:
    if not isinstance(record, dict):
        raise PoseFileError(f"{where}: expected a JSON object")
    for key in keys:
        if key not in record:
            raise PoseFileError(f"{where}: {key}: missing")
    if not isinstance(record["frame"], str):
        raise PoseFileError(f"{where}: frame: expected a string")
    if not _numbers(record["state"]) or not record["state"]:
        raise PoseFileError(f"{where}: state: expected a list of finite numbers")
    joints = record["joints"]
    if not (isinstance(joints, list) and joints and all(_numbers(j) and len(j) == 3 for j in joints)):
        raise PoseFileError(f"{where}: joints: expected a list of [x, y, z] finite numbers")


def read_records(path: str, keys: Sequence[str] = TRUTH_KEYS,
                 drop_partial: bool = False) -> Tuple[List[Dict[str, Any]], bool]:
    """Read a pose file.

    Args:
        path: the ``.jsonl`` file.
        keys: keys every line must have (``POSE_KEYS`` or ``TRUTH_KEYS``).
        drop_partial: accept a last line cut short by an interrupted writer (no newline, not
            valid JSON) and leave it out, instead of raising.

    Returns:
        the records, and whether a partial last line was dropped.

    Raises:
        PoseFileError: missing file, bad JSON or a missing/malformed field, naming the line.
    """
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except FileNotFoundError:
        raise PoseFileError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise PoseFileError(f"{path}: cannot read: {err}") from None
    lines = text.split("\n")
    records, dropped = [], False
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        last = number == len(lines)  # text after the final newline
        try:
            record = json.loads(line)
        except json.JSONDecodeError as err:
            if last and drop_partial:
                dropped = True
                break
            raise PoseFileError(f"{path}: line {number}: invalid JSON: {err.msg}") from None
        _check(record, keys, f"{path}: line {number}")
        records.append(record)
    seen = set()
    for record in records:
        if record["frame"] in seen:
            raise PoseFileError(f"{path}: frame {record['frame']!r} appears twice")
        seen.add(record["frame"])
    return records, dropped
