"""Shards of preprocessed scenarios: pickle-free ``.npz`` files of the schema's arrays
stacked on a leading scenario axis, plus a manifest per split. Used by preprocessing
(writer) and the data pipeline (reader).

A shard proves what it is: its record (``shard_NNNNN.json``, written after the ``.npz``)
holds the build id (schema version + graph-settings hash), the shard size and index, the
input scenario folders it was built from and the sha256 of the ``.npz``; the manifest
repeats every shard's checksum. Resuming a split trusts a shard only when all of these
match, and reading one verifies its checksum, so a truncated or stale shard is never used.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from hgcrn_jax import schema
from hgcrn_jax.config import GraphConfig
from hgcrn_jax.errors import CorruptFileError, MissingFileError, SchemaMismatchError
from hgcrn_jax.fsutil import atomic_path, sha256

MANIFEST = "manifest.json"


def shard_name(i: int) -> str:
    return f"shard_{i:05d}.npz"


def record_path(shard: Path) -> Path:
    return Path(shard).with_suffix(".json")


def write_shard(path: Path, rows: list[dict[str, np.ndarray]], cfg: GraphConfig) -> str:
    """Stack ``rows`` (each one scenario), write them atomically; return the sha256 (the
    same for the same rows: zip members carry the zip format's fixed default time)."""
    arrays = schema.stack(rows, cfg)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
        digest = sha256(tmp)
    return digest


def read_shard(path: Path, cfg: GraphConfig, checksum: str | None = None) -> dict[str, np.ndarray]:
    """One shard's arrays, checked against the schema (and ``checksum`` when given)."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "shard is missing: preprocess again")
    if checksum is not None and sha256(path) != checksum:
        raise CorruptFileError(
            path, "shard does not match the checksum in the manifest (changed or truncated)"
        )
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as err:
        raise CorruptFileError(path, f"cannot read shard ({type(err).__name__}: {err})") from err
    schema.check(arrays, cfg, str(path), batched=1)
    return arrays


def read_record(shard: Path) -> dict | None:
    """The shard's record, or None where it is missing or unreadable."""
    try:
        return json.loads(record_path(shard).read_text())
    except (OSError, ValueError):
        return None


def stale_reason(shard: Path, expect: dict) -> str | None:
    """Why an existing shard cannot be reused for ``expect`` (its planned record fields:
    build_id, shard_size, index, inputs), or None when it proves to be that shard."""
    if not shard.is_file():
        return "missing"
    rec = read_record(shard)
    if rec is None:
        return "no readable record"
    for key in ("build_id", "shard_size", "index", "inputs"):
        if rec.get(key) != expect[key]:
            return f"built with another {key.replace('_', ' ')}"
    if rec.get("sha256") != sha256(shard):
        return "its bytes do not match its checksum (truncated or changed)"
    return None


def is_preprocessed(split_dir: Path) -> bool:
    """Whether ``split_dir`` is a preprocessed split: its manifest.json is ours (it has a
    schema version), not the record of a raw data split (the simulator's, the AV1
    converter's). A manifest that does not parse counts as ours, so reading it reports
    the damage instead of treating the folder as raw data."""
    path = Path(split_dir) / MANIFEST
    if not path.is_file():
        return False
    try:
        return "schema_version" in json.loads(path.read_text())
    except ValueError:
        return True


def read_manifest(split_dir: Path) -> dict:
    path = Path(split_dir) / MANIFEST
    if not path.is_file():
        raise MissingFileError(
            path,
            "not a preprocessed split (no manifest.json); run "
            "`make preprocess` or `python -m data_prep.preprocess`",
        )
    try:
        return json.loads(path.read_text())
    except ValueError as err:
        raise CorruptFileError(path, f"manifest is not valid JSON ({err})") from err


def split_fingerprints(split_dir: Path) -> dict[str, str | None]:
    """The content fingerprints a processed split's manifest records: of its shards
    (``fingerprint``) and of the scenario files they were built from
    (``source_fingerprint``); None where a manifest from before them lacks one."""
    manifest = read_manifest(split_dir)
    return {k: manifest.get(k) for k in ("fingerprint", "source_fingerprint")}


def check_manifest(manifest: dict, cfg: GraphConfig, graph_hash: str, source: str) -> None:
    if manifest.get("schema_version") != schema.SCHEMA_VERSION:
        raise SchemaMismatchError(
            source,
            f"schema v{manifest.get('schema_version')}, this code "
            f"reads v{schema.SCHEMA_VERSION}: preprocess again",
        )
    if manifest.get("graph_hash") != graph_hash:
        raise SchemaMismatchError(
            source,
            f"preprocessed with preset {manifest.get('preset')!r} graph settings "
            f"(hash {manifest.get('graph_hash')}), but the config asks for hash {graph_hash}",
        )


def process_shards(names: list[str], process_index: int = 0, process_count: int = 1) -> list[str]:
    """The shards one process of a multi-host job reads: every ``process_count``-th from
    its index on, so the processes' subsets are disjoint and cover the split."""
    return list(names)[process_index::process_count]


def checked_shards(
    split_dir: Path,
    cfg: GraphConfig,
    graph_hash: str,
    process_index: int = 0,
    process_count: int = 1,
) -> dict[str, str]:
    """{shard name: checksum} of this process's shards (``process_shards``), in manifest
    order, after the manifest is checked against ``cfg``; a shard without a checksum is
    an error (every manifest of this schema lists one per shard)."""
    split_dir = Path(split_dir)
    manifest = read_manifest(split_dir)
    check_manifest(manifest, cfg, graph_hash, str(split_dir / MANIFEST))
    sums = manifest.get("checksums", {})
    names = process_shards(manifest["shards"], process_index, process_count)
    missing = [s for s in names if s not in sums]
    if missing:
        raise CorruptFileError(
            split_dir / MANIFEST, f"no checksum of {missing[0]}: preprocess again"
        )
    return {n: sums[n] for n in names}


def load_split(
    split_dir: Path,
    cfg: GraphConfig,
    graph_hash: str,
    process_index: int = 0,
    process_count: int = 1,
) -> dict[str, np.ndarray]:
    """All shards of a split (of this process's subset, ``process_shards``) concatenated
    (scenario axis first), each verified against the manifest's checksum and the schema."""
    split_dir = Path(split_dir)
    shards = checked_shards(split_dir, cfg, graph_hash, process_index, process_count)
    parts = [read_shard(split_dir / n, cfg, c) for n, c in shards.items()]
    parts = [p for p in parts if len(p["scenario_id"])]
    if not parts:
        return schema.stack([], cfg)
    return {k: np.concatenate([p[k] for p in parts]) for k in schema.FIELDS}
