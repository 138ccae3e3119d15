"""The project's error classes: every error a user can cause derives from :class:`TorchconicError`.

A :class:`TorchconicError` is a :class:`ValueError` whose message is one line that names what
was wrong (the argument, or the file and the field). The ``torchconic`` command prints such a
message and exits with status 2; any other exception is an internal bug and keeps its traceback.

Example:
    >>> try:
    ...     HandModel.from_file("missing.json")
    ... except TorchconicError as err:
    ...     print(err)
    missing.json: no such file
"""
from __future__ import annotations

__all__ = ["InputFileError", "ShapeError", "TorchconicError"]


class TorchconicError(ValueError):
    """Bad input to torchconic: a value, a tensor or a file; the message is one line."""


class ShapeError(TorchconicError):
    """A tensor does not have the documented shape (:func:`~torchconic.check.check_shape`)."""


class InputFileError(TorchconicError):
    """A file cannot be read or is malformed; the message is ``"<path>: <field>: <problem>"``."""
