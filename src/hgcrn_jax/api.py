"""The Python API: load a trained run once, forecast raw AV2 scenarios in city coordinates.

from hgcrn_jax.api import Forecaster
fc = Forecaster.from_run("runs/default")   # or Forecaster.pretrained(): the shipped model
out = fc.forecast("path/to/scenario_dir")   # {track_id: (trajectories, probabilities)}
traj, prob = out[focal_track_id]            # (K, 60, 2) city frame, (K,) summing to 1
probs, worlds = fc.forecast_worlds("path/to/scenario_dir")  # the multi-agent track
# (K,) world probabilities; {track_id: (K, 60, 2)}: world k is every track's trajectory k

The API leaves XLA's settings as the process has them; the command line applies
``hgcrn_jax.hostenv.use_xla_flags()`` first. Call it before the first forecast to get the
command line's numbers bit for bit (without it they agree to float rounding).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hgcrn_jax import schema
from hgcrn_jax.batching import full_budgets, pack, pick_bucket
from hgcrn_jax.config import Config
from hgcrn_jax.errors import InvalidValuesError
from hgcrn_jax.graph.build import build_graph
from hgcrn_jax.io.formats import read_any
from hgcrn_jax.scenario import LaneMap, Scenario
from hgcrn_jax.submission import to_city
from hgcrn_jax.trained import TrainedModel
from hgcrn_jax.worlds import index_joined, world_actors


@dataclass(frozen=True)
class Forecaster:
    """Forecasts of raw scenarios from one trained model (``trained.TrainedModel``: a
    run or model folder's, or an exported artifact's)."""

    model: TrainedModel

    @property
    def cfg(self) -> Config:
        return self.model.cfg

    @staticmethod
    def from_run(
        run: str | Path,
        trust_plugins: bool = False,
        plugins: Sequence[str] = (),
        follow: str | None = None,
        top_mode: str | None = None,
    ) -> Forecaster:
        """A trained run or model folder. A folder whose model has parts of its own
        (plugins) is refused (UntrustedCodeError) unless ``trust_plugins`` lets its
        copies of the plugin files run; ``plugins`` are files or modules of yours to
        import first (a module the folder names is imported only from here).
        ``follow`` and ``top_mode`` override its ``model.follow`` and ``model.top_mode``."""
        from hgcrn_jax.runs import load_model  # the model's code: not for artifacts

        return Forecaster(load_model(Path(run), trust_plugins, plugins, follow, top_mode))

    @staticmethod
    def pretrained(
        name: str = "standard", follow: str | None = None, top_mode: str | None = None
    ) -> Forecaster:
        """A model that ships with the package (``hgcrn_jax.pretrained``): no training."""
        from hgcrn_jax import pretrained

        return Forecaster.from_run(pretrained.path(name), follow=follow, top_mode=top_mode)

    def predict_arrays(
        self, arrays: dict[str, np.ndarray], source: str = "<arrays>", top_mode: str | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """One scenario's schema arrays -> (A, K, F, 2) scenario frame, (A, K) probabilities
        (the top mode ranked by ``top_mode``, the model's ``model.top_mode`` where None).
        Arrays of another schema version or graph configuration are refused
        (SchemaMismatchError), as the CLI refuses such shards, and so are NaN or infinite
        values in any array the model or the city frame reads (InvalidValuesError naming
        the array): they would come out as NaN forecasts."""
        schema.check(arrays, self.cfg.graph, source)
        _check_finite(arrays, source)
        rows = {k: v[None] for k, v in arrays.items()}
        m = self.model
        budgets = pick_bucket(rows, m.buckets) if m.buckets else full_budgets(rows, 1)
        traj, scores = m.predict(m.params, pack(rows, budgets))
        traj = np.asarray(traj)
        return traj[0], m.probabilities(traj, np.asarray(scores), top_mode, rows)[0]

    def forecast(
        self, scenario_dir: str | Path, all_agents: bool = False
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Forecasts of the focal and every scored track (every observed agent with
        ``all_agents``) of a raw scenario, in city coordinates: an AV2 scenario directory,
        or an AV1 sequence CSV (its city map found as ``io.av1.find_maps_dir`` says)."""
        scen, lmap = read_any(scenario_dir)
        return self.forecast_scenario(scen, lmap, all_agents, str(scenario_dir))

    def forecast_worlds(self, scenario_dir: str | Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The multi-agent track's forecast of a raw scenario: K joint worlds of its focal
        and scored tracks, ``(probabilities (K,), {track_id: (K, 60, 2) city frame})``;
        world k holds every track's trajectory k and the probabilities are the worlds',
        shared by the tracks (the modes joined by index, ``worlds.index_joined``)."""
        scen, lmap = read_any(scenario_dir)
        return _worlds_of(self, scen, lmap, str(scenario_dir))

    def forecast_scenario(
        self, scen: Scenario, lmap: LaneMap, all_agents: bool = False, source: str = "<scenario>"
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """``forecast`` of a scenario and its map already in memory (``scenario.Scenario``,
        ``scenario.LaneMap``): the same forecasts, by track id, in city coordinates."""
        arrays, _ = build_graph(scen, lmap, self.cfg.graph, source=source)
        traj, prob = self.predict_arrays(arrays, source)
        city = to_city(traj[None], arrays["origin"][None], arrays["rotation"][None])[0]
        keep = arrays["agent_mask"] & arrays["agent_valid"][-1]
        if not all_agents:
            keep &= arrays["agent_scored"]
        keep[0] = True  # the focal agent
        return {str(arrays["agent_track_id"][i]): (city[i], prob[i]) for i in np.nonzero(keep)[0]}


def _worlds_of(
    fc: Forecaster, scen: Scenario, lmap: LaneMap, source: str
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    arrays, _ = build_graph(scen, lmap, fc.cfg.graph, source=source)
    # a world's probability is its own: not the single-agent ranking's swap, agent by agent
    traj, prob = fc.predict_arrays(arrays, source, top_mode="probability")
    city = to_city(traj[None], arrays["origin"][None], arrays["rotation"][None])[0]
    actors = world_actors({k: v[None] for k, v in arrays.items()})[0]
    _, world_probs = index_joined(traj[None], prob[None], actors[None])
    ids = arrays["agent_track_id"]
    return world_probs[0], {str(ids[i]): city[i] for i in np.flatnonzero(actors)}


def _check_finite(arrays: dict[str, np.ndarray], source: str) -> None:
    for name, arr in schema.model_inputs(arrays).items():
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            bad = ~np.isfinite(arr)
            first = tuple(int(i) for i in np.argwhere(bad)[0])
            at = f" at {list(first)}" if first else ""
            raise InvalidValuesError(
                source,
                f"array {name} holds {int(bad.sum())} non-finite values ({arr[first]}{at}); "
                "refused: the forecasts would be NaN",
            )


def forecast(
    run: str | Path, scenario_dir: str | Path, trust_plugins: bool = False
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """One-call form of ``Forecaster.from_run(run, trust_plugins).forecast(scenario_dir)``."""
    return Forecaster.from_run(run, trust_plugins).forecast(scenario_dir)
