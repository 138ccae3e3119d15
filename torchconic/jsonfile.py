"""One JSON reader and one finite-number validator for every file torchconic reads.

Hand files, camera files, and the application's ``init.json``, ``poses.jsonl``,
``run.json`` and ``synth.json`` all go through :func:`read_json` (or :func:`parse_json` for
one line of a JSON-lines file) and check their numbers with :func:`is_number` /
:func:`numbers`, so every problem is reported in the same one-line style, naming the file
(and the field): ``"<path>: invalid JSON at line 3 column 5: Expecting ','"``.

Numbers: JSON allows integers of any size and Python's reader accepts ``NaN`` and
``Infinity``; a finite number here is an int or float whose magnitude fits a double
(a 400-digit integer does not, and is refused rather than overflowing later).
"""
from __future__ import annotations

import json
import os
import sys
from typing import Any, Sequence, Type

import torch

from .errors import InputFileError

__all__ = ["is_number", "numbers", "parse_json", "read_json", "read_text", "shown"]


def read_text(path: "str | os.PathLike", error: Type[Exception] = InputFileError) -> str:
    """The UTF-8 text of ``path``.

    Raises:
        error: ``"<path>: no such file"`` or ``"<path>: cannot read: ..."``.
    """
    name = os.fspath(path)
    try:
        with open(name, encoding="utf-8") as f:
            return f.read()
    except FileNotFoundError:
        raise error(f"{name}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise error(f"{name}: cannot read: {getattr(err, 'strerror', None) or err}") from None


def read_json(path: "str | os.PathLike", error: Type[Exception] = InputFileError) -> Any:
    """The JSON value in ``path`` (:func:`read_text`, then :func:`parse_json`).

    Raises:
        error: ``"<path>: no such file"``, ``"<path>: cannot read: ..."`` or
            ``"<path>: invalid JSON at line L column C: ..."``.
    """
    return parse_json(read_text(path, error), os.fspath(path), error)


def parse_json(text: str, where: str, error: Type[Exception] = InputFileError) -> Any:
    """``json.loads(text)`` with a one-line ``error`` naming ``where`` (a file, or a file and line)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise error(f"{where}: invalid JSON at line {err.lineno} column {err.colno}: {err.msg}") from None
    except RecursionError:
        raise error(f"{where}: invalid JSON: nested too deeply") from None


def is_number(value: Any) -> bool:
    """A JSON number that is finite as a double (not a bool, NaN, an infinity or an oversized int)."""
    # Compares exactly: NaN fails, and an int too big for a double compares greater than the max.
    return type(value) in (int, float) and abs(value) <= sys.float_info.max


def numbers(value: Any, shape: Sequence[int], where: str, error: Type[Exception] = InputFileError,
            dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """A nested list of finite numbers of exactly ``shape`` (``-1``: any length), as a tensor.

    Raises:
        error: ``"<where>: expected 3x3 numbers, all finite, got ..."``.
    """
    def ok(v: Any, dims: Sequence[int]) -> bool:
        if not dims:
            return is_number(v)
        return isinstance(v, list) and dims[0] in (-1, len(v)) and all(ok(e, dims[1:]) for e in v)

    if not ok(value, shape):
        size = "x".join("N" if d == -1 else str(d) for d in shape)
        raise error(f"{where}: expected {size} numbers, all finite, got {shown(value)}")
    return torch.tensor(value, dtype=dtype)


def shown(value: Any, limit: int = 60) -> str:
    """``value`` as short one-line JSON for an error message."""
    try:
        text = json.dumps(value, default=str)
    except (ValueError, RecursionError):
        text = repr(value)
    text = " ".join(text.split())
    return text if len(text) <= limit else text[:limit - 3] + "..."
