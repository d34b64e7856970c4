"""A trained model ready to predict: the one loaded-model type that eval, the API,
packaging, export and the experiments use. ``runs.load_model`` loads one from a run or
model folder, ``serving.load_artifact`` from an exported artifact. This module imports
neither the model's code nor orbax, so that an artifact loads without them."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hgcrn_jax import schema
from hgcrn_jax.anchor import anchor_for
from hgcrn_jax.batching import EdgeBudgets, pack
from hgcrn_jax.config import Config
from hgcrn_jax.prediction import Predict, probabilities


@dataclass(frozen=True)
class TrainedModel:
    """A trained model: its configuration, parameters and compiled predictor, the
    temperatures its probabilities are calibrated with, and where it came from.

    Attributes:
        cfg: the configuration it was trained with.
        params: its parameters (float32 tree of the model's structure).
        predict: ``(params, packed batch) -> (trajectories, scores)``
            (``prediction.predict_fn``, or an exported program's call).
        temperature: the softmax temperature fitted on validation.
        top_mode_temperature: the temperature of the top mode's risk weights
            (``runs.load_calibration``; None: weighed by the probabilities).
        buckets: batch-1 padding budgets (``batching.fit_buckets``); () for none.
        budgets: the training batch's budgets (None for an artifact).
        path: the run folder, model folder or artifact it was loaded from.
        checkpoint: what was loaded: kind (best | latest | packaged | artifact), step and
            the checkpoint's metadata.
    """

    cfg: Config
    params: Any
    predict: Predict
    temperature: float = 1.0
    top_mode_temperature: float | None = None
    buckets: tuple[EdgeBudgets, ...] = ()
    budgets: EdgeBudgets | None = None
    path: Path | None = None
    checkpoint: dict = field(default_factory=lambda: {"kind": "packaged", "step": None, "meta": {}})

    def describe(self) -> str:
        c = self.checkpoint
        if c["kind"] in ("packaged", "artifact"):
            return f"the {c['kind']} parameters"
        b = c["meta"].get("best")
        score_txt = f", val focal brier-minFDE@6 {b:.3f}" if c["kind"] == "best" and b else ""
        return f"the {c['kind']} checkpoint, step {c['step']}{score_txt}"

    def probabilities(
        self,
        traj: np.ndarray,
        scores: np.ndarray,
        top_mode: str | None = None,
        inputs: dict[str, np.ndarray] | None = None,
    ) -> np.ndarray:
        """The forecast's probabilities (..., K), calibrated and with the top mode ranked
        by ``top_mode`` (the configuration's ``model.top_mode`` where None). ``inputs``,
        the model inputs of the same scenes (S, ...; traj (S, A, K, F, 2)), are what
        ``kinematic`` reads its anchor from (``anchor.anchor_for``)."""
        how = top_mode or self.cfg.model.top_mode
        anchor = None if inputs is None else anchor_for(how, inputs, traj.shape[-2])
        return probabilities(traj, scores, self.temperature, how, self.top_mode_temperature, anchor)


def empty_batch(cfg: Config, budgets: EdgeBudgets) -> dict[str, np.ndarray]:
    """An empty packed batch of the run's shapes (to build parameter structures)."""
    return schema.model_inputs(pack(schema.empty_rows(cfg.graph, budgets.batch_size), budgets))
