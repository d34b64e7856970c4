"""Error types raised for bad input. Every message names the file and the problem."""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Bad input data: ``str(err)`` is ``"<path>: <problem>"``."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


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
