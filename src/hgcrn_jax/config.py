"""Typed configuration: graph construction, model and training, with presets.

Presets: ``av2`` (the paper's Argoverse 2 setting), ``av1`` (Argoverse 1: 20 observed,
30 future steps), ``tiny`` (AV2-format data at a size a 2-core CPU trains in minutes; the
default for ``make train`` and the tests). Any field can be overridden from the command
line as ``--set section.field=value`` (e.g. ``--set model.hidden=64``).

Values the paper leaves unstated and why we chose them (graph section):
- ``k_nearest`` = 6: with a 3 m spacing the six nearest pieces cover the agent's lane and
  both neighbours one node up- and downstream, so a lane change is reachable from E1.
- ``depth = ceil(speed * horizon / gap)`` (the paper's rule) clipped to [``min_depth``,
  ``max_depth``]: the minimum (2) keeps slow and parked agents connected ahead. The
  maximum is not a free number: it is the rule applied to ``depth_cap_speed`` = 36 m/s
  (130 km/h, above the motorway speeds of the embedded data and of AV2's cities), so it
  binds only for agents faster than that (under 1% of agents at every preset; the
  ``experiments/e1_depth.py`` report measures it) and only bounds E1 against tracking
  glitches. At the av2 preset that is 72 lane nodes, 216 m ahead.
- ``delta_aa`` = 40 m (L1): 3 s headway at 50 km/h is ~40 m; beyond that interaction is weak.
- radii: agents within 100 m of the focal agent, lanes within 100 m (AV2's own crop is
  ~100 m around the AV), so a 6 s forecast at urban speed stays on the map.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
from dataclasses import dataclass, field, fields, replace
from typing import Any

from hgcrn_jax import schema


@dataclass(frozen=True)
class GraphConfig:
    num_observed: int = 50
    num_future: int = 60
    tau: int = 5  # steps per snapshot
    agent_radius: float = 100.0  # metres from the focal agent at the last observed step
    lane_radius: float = 100.0
    lane_spacing: float = 3.0  # metres between lane nodes
    k_nearest: int = 6
    min_depth: int = 2
    depth_cap_speed: float = 36.0  # m/s; the search depth's cap is the rule at this speed
    delta_aa: float = 40.0  # L1 metres
    # budgets (fixed array sizes). av2: the 99th percentile of the embedded training split
    # (`preprocess --fit-budgets`, now at AV2's density: 69 tracks a scenario) times 1.5
    # for real scenes denser than the simulated ones, rounded up; the real AV2 sample fits
    # with room (tests check it). Eval reports every truncation.
    max_agents: int = 128
    max_lanes: int = 1664
    max_e0: int = 1856
    max_e1: int = 2432  # per snapshot; E2 is E1 reversed and has the same budget
    max_e3: int = 2176  # per snapshot
    max_map_edges: int = 1856  # per map relation (pre, suc, left, right)

    @property
    def num_snapshots(self) -> int:
        return self.num_observed // self.tau

    def __post_init__(self) -> None:
        _check_fields("graph", self)
        # snapshots are whole: P = num_observed / tau (AV2 50 / 5 = 10, AV1 20 / 5 = 4)
        if self.num_observed % self.tau:
            raise ValueError(
                f"graph.tau={self.tau} must be a positive divisor of "
                f"graph.num_observed={self.num_observed} (snapshots of tau steps)"
            )
        _check_memory(
            "graph",
            1,
            self,
            f"lower the budgets (graph.max_agents={self.max_agents}, "
            f"max_lanes={self.max_lanes}, the edge budgets) or the steps",
        )

    @property
    def horizon_s(self) -> float:
        return self.num_future * 0.1

    @property
    def max_depth(self) -> int:
        """The search-depth cap: the paper's rule at ``depth_cap_speed``."""
        return int(math.ceil(self.depth_cap_speed * self.horizon_s / self.lane_spacing - 1e-9))


# fixed choices; the named parts (model.conv, ...) are checked against the model registry
# by ``model.registry.check`` when a model is built, since plugins can add to them
CHOICES: dict[str, tuple[str, ...]] = {
    "model.norm": ("nodes", "all", "none"),
    "model.top_mode": ("expected_error", "probability"),
    "model.dtype": ("float32", "bfloat16"),
    "train.score_loss": ("max_margin", "cross_entropy"),
    "train.loss_agents": ("dynamic", "all"),
    "train.road_lanes": ("reachable", "all"),
    "train.input": ("memory", "stream"),
}
PART_FIELDS = {
    "model": ("conv", "gcm", "gate", "map_encoder", "motion_encoder", "decoder"),
    "train": ("loss",),
}


# the range of every number in the config, (least, most; None: no bound), and whether the
# least value itself is allowed (">=") or not (">"); every float must also be finite.
# Where memory follows a number, the padded arrays it plans are checked against this
# machine's memory (``_check_memory``: the budgets, the steps, the batch); the caps here
# bound the rest far above any recipe: the model's width, depth and modes, the lane
# spacing (the lane pieces of a map are resampled at it before the budget cuts them),
# the int32 indices of the budgets, and the seed (jax keeps 32 bits of it)
_I32 = 2**31 - 1
BOUNDS: dict[str, tuple[str, float, float | None]] = {
    "graph.num_observed": (">=", 1, None),
    "graph.num_future": (">=", 1, None),
    "graph.tau": (">=", 1, None),
    "graph.agent_radius": (">", 0, None),
    "graph.lane_radius": (">", 0, None),
    "graph.lane_spacing": (">=", 0.1, None),
    "graph.k_nearest": (">=", 1, None),
    "graph.min_depth": (">=", 0, None),
    "graph.depth_cap_speed": (">", 0, 1000.0),
    "graph.delta_aa": (">=", 0, None),
    "graph.max_agents": (">=", 1, _I32),
    "graph.max_lanes": (">=", 1, _I32),
    "graph.max_e0": (">=", 1, _I32),
    "graph.max_e1": (">=", 1, _I32),
    "graph.max_e3": (">=", 1, _I32),
    "graph.max_map_edges": (">=", 1, _I32),
    "model.hidden": (">=", 1, 4096),
    "model.num_gcm_layers": (">=", 0, 64),
    "model.num_modes": (">=", 1, 64),
    "model.map_layers": (">=", 0, 64),
    "model.lane_candidates": (">=", 0, None),
    "train.batch_size": (">=", 1, None),
    "train.epochs": (">=", 1, None),
    "train.lr": (">", 0, None),
    "train.lr_end": (">=", 0, None),
    "train.warmup_steps": (">=", 0, None),
    "train.weight_decay": (">=", 0, None),
    "train.grad_clip": (">", 0, None),
    "train.lambda_goal": (">=", 0, None),
    "train.lambda_reg": (">=", 0, None),
    "train.lambda_score": (">=", 0, None),
    "train.lambda_road": (">=", 0, None),
    "train.score_margin": (">=", 0, None),
    "train.seed": (">=", 0, 2**32 - 1),
    "train.checkpoint_every": (">=", 1, None),
    "train.max_steps": (">=", 0, None),
    "train.eval_max_batches": (">=", 0, None),
    "train.shuffle_shards": (">=", 1, None),
    "train.budget_scenes": (">=", 1, None),
    "train.devices": (">=", 0, None),
}

_TYPES = {"str": (str,), "int": (int,), "float": (float, int), "bool": (bool,)}


def _check_types(section: str, obj: object) -> None:
    """Reject a value of the wrong type (``model.conv=true``, a float depth) when the
    config is built; an int given for a float field becomes that float."""
    for f in fields(obj):
        v, want = getattr(obj, f.name), _TYPES.get(str(f.type))
        if want is None:
            continue
        if isinstance(v, bool) and bool not in want or not isinstance(v, want):
            raise ValueError(f"{section}.{f.name}={v!r} is not of type {f.type}")
        if str(f.type) == "float" and not isinstance(v, float):
            object.__setattr__(obj, f.name, float(v))


def _check_fields(section: str, obj: object) -> None:
    """Reject a value of the wrong type, an unknown named choice, a non-finite float or a
    number out of its range (``BOUNDS``) when the config is built, not deep in a run: the
    same for --set, a preset and a run's config.json read back."""
    _check_types(section, obj)
    for f in fields(obj):
        key, v = f"{section}.{f.name}", getattr(obj, f.name)
        allowed = CHOICES.get(key)
        if allowed is not None and v not in allowed:
            raise ValueError(f"{key}={v!r} is not one of {list(allowed)}")
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"{key}={v!r} must be a finite number")
        if key in BOUNDS:
            op, least, most = BOUNDS[key]
            if v < least or op == ">" and v == least:
                raise ValueError(f"{key}={v!r} must be {op} {least}")
            if most is not None and v > most:
                raise ValueError(f"{key}={v!r} must be <= {most}")


def machine_memory() -> int | None:
    """This machine's physical memory in bytes (None where the system does not say)."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None


def _check_memory(what: str, scenes: int, graph: GraphConfig, advice: str) -> None:
    """Refuse a config whose padded arrays of ``scenes`` scenarios (the schema's shapes)
    exceed this machine's memory, before anything is allocated."""
    have = machine_memory()
    need = scenes * schema.scenario_bytes(graph)
    if have is not None and need > have:
        raise ValueError(
            f"{what}: the padded arrays of {scenes} scenario{'s' * (scenes > 1)} need "
            f"{need / 2**30:.1f} GiB, more than this machine's {have / 2**30:.1f} GiB of "
            f"memory; {advice}"
        )


@dataclass(frozen=True)
class ModelConfig:
    hidden: int = 128
    num_gcm_layers: int = 3
    num_modes: int = 6
    map_layers: int = 2
    # named parts (model.registry): built-ins first, or a part of your own (--plugin)
    conv: str = "hetero"  # the graph convolution operator: hetero | homo (HomoGCN)
    gcm: str = "stack"  # the operators of one snapshot
    gate: str = "sum"  # spatio-temporal gate g(H, M): sum | max
    map_encoder: str = "sage"
    motion_encoder: str = "gru"  # gru | none (a linear embedding of the state)
    # lanes (anchored, each mode's goal drawn toward lane nodes by a pointer) | anchored
    # (agent frame, constant-velocity prior) | smooth (anchored, paths in a Bernstein
    # basis) | paper; lanes measured best (experiments/results/quality.md)
    decoder: str = "lanes"
    # decoder=lanes: how many lane nodes of its scene each agent's goal pointer weighs,
    # the nearest its constant-velocity endpoint (0, or at least graph.max_lanes: all).
    # It bounds the decoder's memory at the av2 preset's 1664 lane slots; 512 kept a
    # node near the true endpoint of every agent that had one in 300 embedded val scenes
    # (experiments/results/lane_candidates.md). Below the tiny preset's 384 slots: all
    lane_candidates: int = 512
    dynamic: bool = True  # False: HeteroGCN-static (one topology, the last snapshot's)
    recurrent: bool = True  # False: a GCM of its own per snapshot (no parameter sharing)
    norm: str = "nodes"  # LayerNorm placement: nodes | all | none (see model.hetero_conv)
    local_motion: bool = True  # motion encoder also sees each agent's own-frame motion
    # recompute each snapshot's activations in the backward pass: at av2, batch 32, XLA
    # plans 2.0 GiB of temporaries instead of 8.6, and on CPU the step is faster too
    remat: bool = False
    # which mode is given the highest probability (the @1 forecast): expected_error, the
    # one nearest the others' endpoints on average under the forecast's own probabilities
    # (a minimum-Bayes-risk choice), or probability, the most probable one (the paper's);
    # an inference-time choice (evaluation.rank_top_mode), training is the same for both
    top_mode: str = "expected_error"
    # compute dtype of the encoder (model.precision): bfloat16 runs its matmuls and
    # activations in bf16; parameters, optimizer state, decoder and loss stay float32
    dtype: str = "float32"

    def __post_init__(self) -> None:
        _check_fields("model", self)
        # switches that would be silently ignored by the variant asked for
        if not self.dynamic and not self.recurrent:
            raise ValueError(
                "model.recurrent=false needs model.dynamic=true (static passes share one GCM)"
            )
        if (not self.dynamic or self.num_gcm_layers == 0) and self.gate != "sum":
            raise ValueError(
                f"model.gate={self.gate!r} has no snapshot to gate without dynamic GCMs"
            )
        if self.num_gcm_layers == 0 and not (self.dynamic and self.recurrent):
            raise ValueError("model.num_gcm_layers=0 has no GCM: leave dynamic and recurrent on")


@dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 128
    epochs: int = 90
    lr: float = 1e-3
    lr_end: float = 1e-5
    warmup_steps: int = 500
    weight_decay: float = 0.0
    grad_clip: float = 5.0
    lambda_goal: float = 1.0
    lambda_reg: float = 1.0
    lambda_score: float = 1.0
    # weight of the on-road term for the modes winner-takes-all leaves untrained
    # (losses.road_loss); 0 is the paper's loss
    lambda_road: float = 0.5
    # the lanes the on-road term judges a goal against: reachable, the agent's E1 lane
    # nodes at the last snapshot (its depth-limited search), or all, every lane piece of
    # the scene's crop (the off-road metric's own lanes)
    road_lanes: str = "reachable"
    score_margin: float = 0.2
    loss: str = "hgcrn"  # named part (model.registry): the loss function
    # cross_entropy on the best mode (HiVT/QCNet style), or the paper's max_margin
    score_loss: str = "cross_entropy"
    loss_agents: str = "dynamic"  # agents in the loss: dynamic AV2 types | all
    seed: int = 0
    checkpoint_every: int = 200  # steps
    max_steps: int = 0  # 0: no limit beyond epochs
    eval_max_batches: int = 0  # 0: whole validation split
    # memory: the training split loaded whole; stream: read shard by shard in a background
    # thread (input_pipeline.py), memory bounded by 2 x shuffle_shards shards
    input: str = "memory"
    shuffle_shards: int = 4  # stream: shards whose scenes are shuffled together
    budget_scenes: int = 2048  # stream: scenes the batch budgets are fitted on
    # data-parallel devices (jax.sharding mesh axis "data"); 0: all local devices. The
    # batch is split evenly: batch_size scenes per step in all
    devices: int = 0

    def __post_init__(self) -> None:
        _check_fields("train", self)


def graph_settings_hash(graph: GraphConfig) -> str:
    """16 hex digits of the sha256 of the graph settings (the preset name is not part)."""
    blob = json.dumps(dataclasses.asdict(graph), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


@dataclass(frozen=True)
class Config:
    preset: str = "av2"
    graph: GraphConfig = field(default_factory=GraphConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    # modules or .py files that register parts of the user's own (model.registry); a
    # run directory keeps copies of the files, so its model can always be rebuilt
    plugins: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        t = self.train
        _check_memory(
            f"train.batch_size={t.batch_size}", t.batch_size, self.graph, "use a smaller batch"
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def graph_hash(self) -> str:
        """Hash of the graph settings: preprocessed data is valid for one hash."""
        return graph_settings_hash(self.graph)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Config:
        return Config(
            preset=d["preset"],
            graph=GraphConfig(**d["graph"]),
            model=ModelConfig(**d["model"]),
            train=TrainConfig(**d["train"]),
            plugins=tuple(d.get("plugins", ())),
        )


PRESETS: dict[str, Config] = {
    "av2": Config("av2", model=ModelConfig(remat=True)),
    "av1": Config(
        "av1",
        graph=GraphConfig(num_observed=20, num_future=30, max_e1=1408),
        model=ModelConfig(num_gcm_layers=2),
        train=TrainConfig(epochs=40),
    ),
    "tiny": Config(
        "tiny",
        graph=GraphConfig(
            agent_radius=50.0,
            lane_radius=60.0,
            lane_spacing=6.0,
            k_nearest=4,
            delta_aa=30.0,
            # the 99th percentile of the embedded training split (600 scenes)
            max_agents=48,
            max_lanes=384,
            max_e0=384,
            max_e1=576,
            max_e3=512,
            max_map_edges=384,
        ),
        # 128 lane candidates: 99% of focal agents keep a node near their true endpoint
        # (experiments/results/lane_candidates.md) at 0.86x the step time of all 384
        model=ModelConfig(hidden=32, num_gcm_layers=2, lane_candidates=128),
        train=TrainConfig(batch_size=32, epochs=8, lr=2e-3, warmup_steps=50, checkpoint_every=100),
    ),
}
# The standard recipe: the tiny preset's graphs (the same preprocessed data), a model
# twice as wide with the paper's three operators, trained three times as long: about
# two hours on 2 CPU cores (``make standard`` trains it, evaluates it and packages it).
PRESETS["standard"] = replace(
    PRESETS["tiny"],
    preset="standard",
    model=replace(PRESETS["tiny"].model, hidden=64, num_gcm_layers=3),
    train=replace(PRESETS["tiny"].train, epochs=24, lr=1e-3, warmup_steps=200),
)


def preset(name: str) -> Config:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
    return PRESETS[name]


def _coerce(value: str, typ: Any) -> Any:
    typ = str(typ)
    if "bool" in typ:
        if value.lower() in ("1", "true", "yes"):
            return True
        if value.lower() in ("0", "false", "no"):
            return False
        raise ValueError(f"not a boolean: {value!r}")
    if "int" in typ:
        return int(value)
    if "float" in typ:
        return float(value)
    return value


def override(cfg: Config, assignments: list[str]) -> Config:
    """Apply ``section.field=value`` assignments (sections: graph, model, train)."""
    for item in assignments:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ValueError(f"override {item!r} is not section.field=value")
        key, value = item.split("=", 1)
        section, name = key.split(".", 1)
        if section not in ("graph", "model", "train"):
            raise ValueError(f"unknown section {section!r} in {item!r}")
        sub = getattr(cfg, section)
        types = {f.name: f.type for f in fields(sub)}
        if name not in types:
            raise ValueError(f"unknown field {section}.{name}; fields: {sorted(types)}")
        try:
            typed = _coerce(value, types[name])
        except ValueError:
            raise ValueError(f"{key}={value!r} is not of type {types[name]}") from None
        cfg = replace(cfg, **{section: replace(sub, **{name: typed})})
    return cfg


def add_config_args(ap: argparse.ArgumentParser, default_preset: str = "tiny") -> None:
    ap.add_argument(
        "--preset",
        default=default_preset,
        choices=sorted(PRESETS),
        help=f"configuration preset ({default_preset})",
    )
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override a config field, e.g. --set model.hidden=64 (repeatable)",
    )
    _add_plugin_arg(ap, "import parts of your own (model.registry) before building (repeatable)")


def _add_plugin_arg(ap: argparse.ArgumentParser, h: str) -> None:
    ap.add_argument(
        "--plugin", dest="plugins", action="append", default=[], metavar="FILE.py|MODULE", help=h
    )


def add_trust_args(ap: argparse.ArgumentParser) -> None:
    """The flags of a command that opens a run or model folder: a folder's plugins (code
    it holds) are imported only with ``--trust-plugins`` (``runs.load_run_plugins``)."""
    ap.add_argument(
        "--trust-plugins",
        action="store_true",
        help="import the plugin files the run or model folder holds (its own code: read them "
        "first); without it such a folder is refused",
    )
    _add_plugin_arg(
        ap,
        "a plugin of yours to import first (repeatable): a module the folder's config names, "
        "or your copy of a plugin file it holds (same sha256; no --trust-plugins needed)",
    )


def config_from_args(args: argparse.Namespace) -> Config:
    cfg = override(preset(args.preset), args.overrides)
    plugins = tuple(getattr(args, "plugins", ()) or ())
    return replace(cfg, plugins=plugins) if plugins else cfg
