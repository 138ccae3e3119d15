"""Pose files: ``poses.jsonl`` (tracker output) and ``ground_truth.jsonl`` (``torchconic synth``).

One JSON object per line, one line per frame, in frame order::

    {"frame": "000000", "state": [26], "joints": [[x, y, z], ...], "cost": c, "iterations": n,
     "converged": true, "tracked": true}

Since the tracker's loss signals, a ``poses.jsonl`` line may also have ``"starts"`` (how many
starts LM refined), ``"iou"`` (per camera, model against data silhouette) and ``"suspect"``
(the loss test fired), and with ``TrackOptions.unseen_gain`` below 1 ``"seen"`` (per state
entry, the share of it the frame's silhouettes see, which the next frame's prediction uses;
``--resume`` reads it back); files without them (older runs) are read as before, and the keys
are checked only where present (:data:`OPTIONAL_POSE_KEYS`).

``ground_truth.jsonl`` has the ``frame``, ``state`` and ``joints`` keys (``torchconic synth``
writes all three); truth from other sources may have only ``frame`` and ``joints``
(:data:`JOINT_TRUTH_KEYS`, what ``torchconic evaluate --truth`` needs). Joints are in mm, in
``HandModel.joints`` order. Floats are written with ``repr`` precision, so a state read back is
bit-identical to the one written (float32 and float64): ``--resume`` relies on it.
"""
from __future__ import annotations

import json
import os
from typing import IO, Any, Callable, Dict, List, Sequence, Tuple

from ..errors import InputFileError
from ..jsonfile import is_number, numbers, parse_json, read_text, shown

__all__ = ["JOINT_TRUTH_KEYS", "OPTIONAL_POSE_KEYS", "POSE_KEYS", "PoseFileError", "TRUTH_KEYS", "append_record",
           "read_fit_poses", "read_records", "write_records"]

POSE_KEYS = ("frame", "state", "joints", "cost", "iterations", "converged", "tracked")
OPTIONAL_POSE_KEYS = ("starts", "iou", "suspect", "seen")
TRUTH_KEYS = ("frame", "state", "joints")
JOINT_TRUTH_KEYS = ("frame", "joints")  # ground truth from other sources: 3D joints only, no state


class PoseFileError(InputFileError):
    """A pose file cannot be read; the one-line message names the file, the line and the field."""


# A per-camera IoU or a per-entry seen share: a list of shares.
_SHARES: Tuple[Callable[[Any], bool], str] = (
    lambda v: isinstance(v, list) and all(is_number(u) and 0 <= u <= 1 for u in v), "a list of numbers in [0, 1]")
# The fit's fields of a poses.jsonl line: what each must be, and how an error says it.
_FIT_FIELDS: Dict[str, Tuple[Callable[[Any], bool], str]] = {
    "cost": (is_number, "a finite number"),
    "iterations": (lambda v: type(v) is int and is_number(v) and v >= 0, "a count of iterations"),
    "converged": (lambda v: type(v) is bool, "true or false"),
    "tracked": (lambda v: type(v) is bool, "true or false"),
    "starts": (lambda v: type(v) is int and v >= 0, "a count of starts"),
    "iou": _SHARES,
    "seen": _SHARES,
    "suspect": (lambda v: type(v) is bool, "true or false"),
}


def write_records(path: str, records: Sequence[Dict[str, Any]]) -> None:
    """Atomically replace ``path`` with exactly these records, one line each (a reader never sees half a file)."""
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        for record in records:
            f.write(json.dumps(record, allow_nan=False) + "\n")
    os.replace(tmp, path)


def read_fit_poses(out: str, error: Callable[[str], Exception], purpose: str) -> List[Dict[str, Any]]:
    """The records of a fit's ``OUT/poses.jsonl`` (a partial last line left out), for a command that
    needs some: raises ``error`` with one line when the file is missing or holds none (``purpose``:
    what they are for, e.g. ``"export"``); a malformed file raises :class:`PoseFileError`."""
    path = os.path.join(out, "poses.jsonl")
    if not os.path.isfile(path):
        raise error(f"{path}: no such file (run torchconic fit first)")
    records, _ = read_records(path, POSE_KEYS, drop_partial=True)
    if not records:
        raise error(f"{path}: no poses to {purpose}")
    return records


def append_record(f: IO[str], record: Dict[str, Any]) -> None:
    """Write one record as a line and push it to the disk, so that a killed run keeps it."""
    f.write(json.dumps(record, allow_nan=False) + "\n")
    f.flush()
    os.fsync(f.fileno())


def _check(record: Any, keys: Sequence[str], where: str) -> None:
    """Raise PoseFileError naming ``where`` and the field unless ``record`` is a valid line with ``keys``."""
    if not isinstance(record, dict):
        raise PoseFileError(f"{where}: expected a JSON object, got {shown(record)}")
    for key in keys:
        if key not in record:
            raise PoseFileError(f"{where}: {key}: missing")
    if not isinstance(record["frame"], str):
        raise PoseFileError(f"{where}: frame: expected a string, got {shown(record['frame'])}")
    for key, shape in (("state", (-1,)), ("joints", (-1, 3))):
        if key not in record:  # not required here (``keys`` said so): nothing to check
            continue
        if not numbers(record[key], shape, f"{where}: {key}", PoseFileError).numel():
            raise PoseFileError(f"{where}: {key}: expected at least one number, got []")
    for key in (*keys, *(k for k in OPTIONAL_POSE_KEYS if k in record and k not in keys)):
        if key in _FIT_FIELDS and not _FIT_FIELDS[key][0](record[key]):
            raise PoseFileError(f"{where}: {key}: expected {_FIT_FIELDS[key][1]}, got {shown(record[key])}")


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
    lines = read_text(path, PoseFileError).split("\n")
    records, dropped = [], False
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        where = f"{path}: line {number}"
        try:
            record = parse_json(line, where, PoseFileError)
        except PoseFileError:
            if number == len(lines) and drop_partial:  # text after the final newline: a cut-short write
                dropped = True
                break
            raise
        _check(record, keys, where)
        records.append(record)
    seen = set()
    for record in records:
        if record["frame"] in seen:
            raise PoseFileError(f"{path}: frame {record['frame']!r} appears twice")
        seen.add(record["frame"])
    return records, dropped
