"""Run an exported artifact (``export.py``) on raw AV2 scenarios.

    from hgcrn_jax.serving import load_artifact
    fc = load_artifact("standard.hgcrn")
    out = fc.forecast("path/to/scenario_dir")   # {track_id: (trajectories, probabilities)}

This needs jax, numpy and the project's reading and graph modules (``io``, ``graph``,
``schema``, ``pipeline``); it imports no model, training or Flax code: the forecast is the
deserialised StableHLO program, called with the stored parameters. The result is an
``api.Forecaster``, so it forecasts exactly as the live model of the run does.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import jax
import numpy as np

from hgcrn_jax import schema
from hgcrn_jax.api import Forecaster
from hgcrn_jax.config import Config, GraphConfig
from hgcrn_jax.errors import CorruptFileError, MissingFileError, SchemaMismatchError
from hgcrn_jax.pipeline import EdgeBudgets, full_budgets, pack

# 3: programs take lane_rows (a decoder may read the lanes); 4: and agent_slots and
# agent_rows (the encoder computes on packed agent rows)
ARTIFACT_VERSION = 4
FILES = {
    "params": "params.npz",
    "config": "config.json",
    "info": "artifact.json",
}
PROGRAM = "forecast_{}.stablehlo"  # one per padding bucket


def single_scene_inputs(cfg: GraphConfig, budgets: EdgeBudgets | None = None) -> dict:
    """The model inputs of one empty scene packed to ``budgets`` (the per-scenario ones by
    default): the shapes and dtypes a program of the artifact takes
    (``Forecaster.predict_arrays`` packs a real scene to the same)."""
    rows = schema.empty_rows(cfg, 1)
    return schema.model_inputs(pack(rows, budgets or full_budgets(rows, 1)))


def shape_key(inputs: dict) -> tuple:
    """What tells the programs apart: the packed agent, lane and edge rows."""
    return tuple(np.shape(inputs[k])[-1] for k in ("e0", "e1", "e3", "map_edges")) + (
        np.shape(inputs["lane_mask"])[0],
        np.shape(inputs["agent_slots"])[0],
    )


def load_artifact(path: str | Path) -> Forecaster:
    """The artifact at ``path`` as a Forecaster (CorruptFileError if it is not one)."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "artifact does not exist")
    try:
        with zipfile.ZipFile(path) as z:
            blobs = {k: z.read(name) for k, name in FILES.items()}
            info = json.loads(blobs["info"])
            programs = [z.read(PROGRAM.format(i)) for i in range(len(info.get("buckets", [])))]
        buckets = tuple(EdgeBudgets(**b) for b in info.get("buckets", []))
        cfg = Config.from_dict(json.loads(blobs["config"]))
        with np.load(io.BytesIO(blobs["params"]), allow_pickle=False) as npz:
            params = {k: npz[k] for k in npz.files}
    except (OSError, KeyError, ValueError, TypeError, zipfile.BadZipFile) as err:
        raise CorruptFileError(path, f"not a forecasting artifact ({err})") from err
    if info.get("version") != ARTIFACT_VERSION or not programs:
        raise SchemaMismatchError(
            path, f"artifact version {info.get('version')}, this code reads {ARTIFACT_VERSION}"
        )
    calls = {}
    for b, blob in zip(buckets, programs):
        try:
            exported = jax.export.deserialize(bytearray(blob))
        except Exception as err:  # any failure means an unreadable program
            raise CorruptFileError(path, f"cannot deserialise its program ({err})") from err
        # one compiled call per bucket, not a re-trace per scene
        calls[shape_key(single_scene_inputs(cfg.graph, b))] = jax.jit(exported.call)

    def predict(p, batch):
        inputs = schema.model_inputs(batch)
        return calls[shape_key(inputs)](p, inputs)

    top = info.get("top_mode_temperature")  # absent from artifacts written before it was fitted
    top = None if top is None else float(top)
    return Forecaster(cfg, predict, params, float(info["temperature"]), buckets, top)
