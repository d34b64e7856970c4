"""Atomic file writes (write under a temporary name in the same folder, then rename) and
output checks that fail early with one line naming the real path."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from hgcrn_jax.errors import OutputError


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _read_umask()  # read once: os.umask can only be read by setting it (not thread-safe)


def _why(err: OSError) -> str:
    return err.strerror or type(err).__name__


def _make_dir(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError as err:
        raise OutputError(path, "exists and is not a folder") from err
    except NotADirectoryError as err:
        raise OutputError(path, "a file stands where one of its parent folders should be") from err
    except OSError as err:
        raise OutputError(path, f"cannot create the folder ({_why(err)})") from err


def ensure_dir(path: str | Path) -> Path:
    """Create ``path`` (and parents) if needed and prove it writable by making a file in
    it; raise OutputError naming it otherwise (a file in the way, read-only, ...)."""
    path = Path(path)
    _make_dir(path)
    try:
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as err:
        raise OutputError(path, f"folder is not writable ({_why(err)})") from err
    return path


def check_output_file(path: str | Path) -> Path:
    """Fail now, not after the work, if the file ``path`` cannot be written."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(path, "is a folder; a file name is expected")
    ensure_dir(path.parent)
    return path


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it to ``path`` on success.

    On any exception the temporary file is removed, so an interrupted run never leaves a
    half-written file under the final name; an OSError while writing (disk full,
    read-only) becomes an OutputError that names ``path``, not the temporary name.
    """
    path = Path(path)
    _make_dir(path.parent)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as err:
        raise OutputError(path, f"cannot write ({_why(err)})") from err
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the usual mode
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except OSError as err:
        tmp_path.unlink(missing_ok=True)
        raise OutputError(path, f"cannot write ({_why(err)})") from err
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json_atomic(path: str | Path, obj: Any, indent: int | None = 1) -> None:
    data = json.dumps(obj, indent=indent, sort_keys=False, default=_json_default)
    write_bytes_atomic(path, data.encode())


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def sha256(path: str | Path) -> str:
    """The sha256 hex digest of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
