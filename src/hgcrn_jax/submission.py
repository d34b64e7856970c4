"""Forecasts in city coordinates and the challenge submission files (numpy, pyarrow, h5py).

AV2 (``.parquet``): one row per (scenario_id, track_id, mode) with columns
``scenario_id``, ``track_id``, ``probability``, ``predicted_trajectory_x`` and
``predicted_trajectory_y`` (60 floats each); for each (scenario, track) the K
probabilities sum to 1.

AV1 (``.h5``), as argoverse-api's ``generate_forecasting_h5`` writes it: one dataset
``argoverse_forecasting`` of float64 rows ``(sequence id, x, y, probability)``, K x 30
rows per sequence (mode after mode, x and y rounded through float32), gzip level 9; the
AGENT's forecasts only, the probabilities of a sequence summing to 1.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from hgcrn_jax.errors import InputError
from hgcrn_jax.fsutil import atomic_path

SUBMISSION_SCHEMA = pa.schema(
    [
        ("scenario_id", pa.string()),
        ("track_id", pa.string()),
        ("probability", pa.float64()),
        ("predicted_trajectory_x", pa.list_(pa.float64())),
        ("predicted_trajectory_y", pa.list_(pa.float64())),
    ]
)


def to_city(xy: np.ndarray, origin: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Scenario-frame points (S, ..., 2) -> city frame, per scenario origin (S, 2) and
    rotation (S,): city = R(rotation) @ local + origin."""
    xy = np.asarray(xy, np.float64)
    c, s = np.cos(rotation), np.sin(rotation)
    shape = (len(xy),) + (1,) * (xy.ndim - 2)
    c, s = c.reshape(shape), s.reshape(shape)
    x, y = xy[..., 0], xy[..., 1]
    out = np.stack([c * x - s * y, s * x + c * y], -1)
    return out + np.asarray(origin, np.float64).reshape(shape + (2,))


def to_local(xy: np.ndarray, origin: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """The inverse of ``to_city``."""
    shape = (len(xy),) + (1,) * (np.ndim(xy) - 2)
    d = np.asarray(xy, np.float64) - np.asarray(origin, np.float64).reshape(shape + (2,))
    c, s = np.cos(rotation).reshape(shape), np.sin(rotation).reshape(shape)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def submission_table(scenario_ids, track_ids, forecasts: np.ndarray, probs: np.ndarray) -> pa.Table:
    """Rows for N agents: forecasts (N, K, T, 2) in city coordinates, probs (N, K).
    Each (scenario, track) may appear once: a repeat would make an invalid submission
    (K rows more, probabilities summing to more than 1), so it is refused."""
    N, K, T, _ = forecasts.shape
    pairs = list(zip(map(str, scenario_ids), map(str, track_ids)))
    if len(set(pairs)) != len(pairs):
        seen: set = set()
        dup = next(p for p in pairs if p in seen or seen.add(p))
        raise InputError(
            f"scenario {dup[0]}", f"submission rows for track {dup[1]!r} twice (invalid)"
        )
    p = np.asarray(probs, np.float64)
    p = p / p.sum(-1, keepdims=True)
    f = forecasts.reshape(N * K, T, 2)
    return pa.table(
        {
            "scenario_id": pa.array(np.repeat(np.asarray(scenario_ids, object), K), pa.string()),
            "track_id": pa.array(np.repeat(np.asarray(track_ids, object), K), pa.string()),
            "probability": pa.array(p.reshape(-1)),
            "predicted_trajectory_x": pa.array(list(f[..., 0]), pa.list_(pa.float64())),
            "predicted_trajectory_y": pa.array(list(f[..., 1]), pa.list_(pa.float64())),
        },
        schema=SUBMISSION_SCHEMA,
    )


def write_submission(path: str | Path, table: pa.Table) -> None:
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


AV1_DATASET = "argoverse_forecasting"
AV1_FUTURE = 30


def av1_rows(sequence_ids, forecasts: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """(S * K * 30, 4) rows of the AV1 file: forecasts (S, K, 30, 2) city frame, probs
    (S, K), sequence ids integers (AV1's CSV names)."""
    S, K, T, _ = forecasts.shape
    if T != AV1_FUTURE:
        raise InputError("submission", f"AV1 forecasts have {AV1_FUTURE} steps, these {T}")
    try:
        ids = np.array([int(str(i)) for i in sequence_ids], np.float64)
    except ValueError as err:
        raise InputError("submission", f"AV1 sequence ids are integers ({err})") from err
    if len(set(ids.tolist())) != len(ids):
        raise InputError("submission", "a sequence appears twice (invalid)")
    p = np.asarray(probs, np.float64)
    p = p / p.sum(-1, keepdims=True)
    xy = forecasts.astype(np.float32).astype(np.float64).reshape(S, K * T, 2)
    rows = np.empty((S, K * T, 4), np.float64)
    rows[..., 0] = ids[:, None]
    rows[..., 1:3] = xy
    rows[..., 3] = np.repeat(p, T, axis=1)
    return rows.reshape(-1, 4)


def write_av1_submission(path: str | Path, sequence_ids, forecasts, probs) -> int:
    """Write the AV1 challenge h5 file; returns its row count."""
    import h5py

    rows = av1_rows(sequence_ids, forecasts, probs)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as hf:
        hf.create_dataset(AV1_DATASET, data=rows, compression="gzip", compression_opts=9)
    return len(rows)
