"""Error types raised for bad input. Every message names the file and the problem."""

from __future__ import annotations

from pathlib import Path


class UserError(ValueError):
    """A problem the user can fix, about one file: ``str(err)`` is ``"<path>: <problem>"``.
    CLIs print it as one line, ``error: <path>: <problem>``, and exit 2."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class InputError(UserError):
    """Bad input data."""


class OutputError(UserError):
    """An output cannot be written (read-only, missing parent, a file where a folder is
    expected, disk full)."""


class MissingFileError(InputError):
    """A file the scenario needs does not exist."""


class CorruptFileError(InputError):
    """A file exists but cannot be parsed (truncated parquet, broken JSON, ...)."""


class MissingFocalTrackError(InputError):
    """The scenario's focal track id has no rows."""


class InvalidValuesError(InputError):
    """Non-finite or out-of-range values, or inconsistent shapes."""


class UnknownObjectTypeError(InputError):
    """An ``object_type`` outside Argoverse 2's vocabulary."""


class SchemaMismatchError(InputError):
    """Preprocessed arrays or a checkpoint from another schema version or preset."""


class UntrustedCodeError(InputError):
    """A run or model folder would run code of its own (its plugins) that the user has not
    trusted (``--trust-plugins``, ``trust_plugins=True``)."""
