"""Shards of preprocessed scenarios: pickle-free ``.npz`` files of the schema's arrays
stacked on a leading scenario axis, plus a manifest per split. Used by preprocessing
(writer) and the data pipeline (reader)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hgcrn_jax import schema
from hgcrn_jax.config import GraphConfig
from hgcrn_jax.errors import MissingFileError, SchemaMismatchError
from hgcrn_jax.fsutil import atomic_path

MANIFEST = "manifest.json"


def shard_name(i: int) -> str:
    return f"shard_{i:05d}.npz"


def write_shard(path: Path, rows: list[dict[str, np.ndarray]], cfg: GraphConfig) -> None:
    """Stack ``rows`` (each one scenario) and write them atomically."""
    arrays = schema.stack(rows, cfg)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)


def read_shard(path: Path, cfg: GraphConfig) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    schema.check(arrays, cfg, str(path), batched=1)
    return arrays


def read_manifest(split_dir: Path) -> dict:
    path = Path(split_dir) / MANIFEST
    if not path.is_file():
        raise MissingFileError(
            path,
            "not a preprocessed split (no manifest.json); run "
            "`make preprocess` or `python -m data_prep.preprocess`",
        )
    return json.loads(path.read_text())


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


def load_split(split_dir: Path, cfg: GraphConfig, graph_hash: str) -> dict[str, np.ndarray]:
    """All shards of a split concatenated (scenario axis first)."""
    split_dir = Path(split_dir)
    manifest = read_manifest(split_dir)
    check_manifest(manifest, cfg, graph_hash, str(split_dir / MANIFEST))
    parts = [read_shard(split_dir / s, cfg) for s in manifest["shards"]]
    parts = [p for p in parts if len(p["scenario_id"])]
    if not parts:
        return schema.stack([], cfg)
    return {k: np.concatenate([p[k] for p in parts]) for k in schema.FIELDS}
