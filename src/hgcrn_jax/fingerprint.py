"""Content fingerprints of a dataset split: one sha256 that two copies of a split share
exactly when their scenario files (or shards) are byte-identical, so that a difference
between two runs' data is visible at once (split manifests and a training run's
``environment.json`` record them)."""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from pathlib import Path

from hgcrn_jax.fsutil import sha256


def _files(item: Path) -> list[Path]:
    """The files of one scenario item: a folder's files (sorted by name) or the file."""
    if item.is_dir():
        return sorted(f for f in item.iterdir() if f.is_file())
    return [item]


def files_fingerprint(items: Iterable[str | Path], root: str | Path) -> str:
    """sha256 over the scenario ``items`` (folders or files) in sorted order: each file's
    path relative to ``root`` and the sha256 of its bytes. Order of listing, folder
    timestamps and anything outside the items do not enter."""
    root = Path(root)
    digest = hashlib.sha256()
    for item in sorted(Path(i) for i in items):
        for f in _files(item):
            digest.update(f"{f.relative_to(root).as_posix()}\0{sha256(f)}\n".encode())
    return digest.hexdigest()


def checksums_fingerprint(checksums: dict[str, str]) -> str:
    """sha256 over ``name -> sha256`` pairs (a processed split's shards) in name order."""
    digest = hashlib.sha256()
    for name in sorted(checksums):
        digest.update(f"{name}\0{checksums[name]}\n".encode())
    return digest.hexdigest()
