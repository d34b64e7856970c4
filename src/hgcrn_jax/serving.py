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
from hgcrn_jax.pipeline import full_budgets, pack

ARTIFACT_VERSION = 1
FILES = {
    "function": "forecast.stablehlo",
    "params": "params.npz",
    "config": "config.json",
    "info": "artifact.json",
}


def single_scene_inputs(cfg: GraphConfig) -> dict[str, np.ndarray]:
    """The model inputs of one empty scene at ``cfg``'s per-scenario budgets: the shapes
    and dtypes the artifact's function takes (``Forecaster.predict_arrays`` packs a real
    scene to the same)."""
    rows = {k: np.zeros((1, *s), d) for k, (s, d) in schema.shapes(cfg).items()}
    return schema.model_inputs(pack(rows, full_budgets(rows, 1)))


def load_artifact(path: str | Path) -> Forecaster:
    """The artifact at ``path`` as a Forecaster (CorruptFileError if it is not one)."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "artifact does not exist")
    try:
        with zipfile.ZipFile(path) as z:
            blobs = {k: z.read(name) for k, name in FILES.items()}
        info = json.loads(blobs["info"])
        cfg = Config.from_dict(json.loads(blobs["config"]))
        with np.load(io.BytesIO(blobs["params"]), allow_pickle=False) as npz:
            params = {k: npz[k] for k in npz.files}
    except (OSError, KeyError, ValueError, TypeError, zipfile.BadZipFile) as err:
        raise CorruptFileError(path, f"not a forecasting artifact ({err})") from err
    if info.get("version") != ARTIFACT_VERSION:
        raise SchemaMismatchError(
            path, f"artifact version {info.get('version')}, this code reads {ARTIFACT_VERSION}"
        )
    try:
        exported = jax.export.deserialize(bytearray(blobs["function"]))
    except Exception as err:  # any failure means an unreadable program
        raise CorruptFileError(path, f"cannot deserialise its program ({err})") from err

    call = jax.jit(exported.call)  # one compiled call, not a re-trace per scene

    def predict(p, batch):
        return call(p, schema.model_inputs(batch))

    return Forecaster(cfg, predict, params, float(info["temperature"]))
