"""Typed settings: graph construction, model and training, as frozen dataclasses that
reject an unknown, mistyped or out-of-range value when they are built (the same for a
preset, ``--set section.field=value`` and a run's config.json read back). The presets
live in ``configs``, the command-line flags in ``cli``.
"""

from __future__ import annotations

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
    """How a scenario becomes a padded dynamic heterogeneous graph (paper section IV).

    Attributes:
        num_observed: observed steps (AV2 50 at 10 Hz, AV1 20).
        num_future: forecast steps (AV2 60, AV1 30).
        tau: steps per snapshot; P = num_observed / tau snapshots.
        agent_radius: metres from the focal agent (last observed step) an agent is kept.
        lane_radius: metres from the focal agent a lane piece is kept (AV2's own crop is
            about 100 m around the AV, so a 6 s urban forecast stays on the map).
        lane_spacing: metres between lane nodes.
        k_nearest: lane nodes an agent links to in E1; with a 3 m spacing the six
            nearest cover its lane and both neighbours one node up- and downstream.
        min_depth: least search depth ahead along the lanes, so that slow and parked
            agents stay connected ahead.
        depth_cap_speed: m/s; the depth is the paper's ceil(speed x horizon / gap),
            capped at this speed's (130 km/h: it binds only for faster agents and
            bounds E1 against tracking glitches; ``experiments/e1_depth.py`` measures it).
        delta_aa: L1 metres within which two agents interact (3 s headway at 50 km/h).
        max_agents: agent slots per scene (budgets: fixed array sizes; eval reports
            every truncation).
        max_lanes: lane-node slots per scene.
        max_e0: lane -> lane edges per scene.
        max_e1: agent -> lane edges per snapshot (E2 is E1 reversed).
        max_e3: agent -> agent edges per snapshot.
        max_map_edges: edges per lane-graph relation (pre, suc, left, right).

    The av2 budgets are the 99th percentile of the embedded training split at AV2's
    density (``preprocess --fit-budgets``) times 1.5 for denser real scenes, rounded up;
    the real AV2 sample fits with room (tests check it).
    """

    num_observed: int = 50
    num_future: int = 60
    tau: int = 5
    agent_radius: float = 100.0
    lane_radius: float = 100.0
    lane_spacing: float = 3.0
    k_nearest: int = 6
    min_depth: int = 2
    depth_cap_speed: float = 36.0
    delta_aa: float = 40.0
    max_agents: int = 128
    max_lanes: int = 1664
    max_e0: int = 1856
    max_e1: int = 2432
    max_e3: int = 2176
    max_map_edges: int = 1856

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
    "model.top_mode": ("platoon", "straight_on", "kinematic", "expected_error", "probability"),
    "model.follow": ("kinematic", "world", "yield", "none"),
    "model.dtype": ("float32", "bfloat16"),
    "train.score_loss": ("max_margin", "cross_entropy"),
    "train.loss_agents": ("dynamic", "all"),
    "train.wta": ("agent", "scene"),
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
    "train.lambda_road_path": (">=", 0, None),
    "train.lambda_marginal": (">=", 0, None),
    "train.lambda_collision": (">=", 0, None),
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
    """The model (paper section V) and its named parts, swapped by name (``model.registry``:
    built-ins first, or a part of your own with ``--plugin``).

    Attributes:
        hidden: width of every embedding.
        num_gcm_layers: graph-convolution layers of the GCM applied to each snapshot.
        num_modes: K forecasts per agent.
        map_layers: layers of the lane-graph encoder.
        conv: the graph-convolution operator: hetero (the paper's) | homo (HomoGCN).
        gcm: the operators of one snapshot.
        gate: the spatio-temporal gate g(H, M): sum | max.
        map_encoder: the lane-graph encoder.
        motion_encoder: gru | none (a linear embedding of the state).
        decoder: kinematic (the default: lanes reading the acceleration too, its
            constant-acceleration path a goal candidate and the prior path) | lanes
            (anchored, each mode's goal drawn toward lane nodes by a pointer) | worlds
            (kinematic with one score per world, mode k of every agent of a scene, from
            a scene-level head: the multi-agent track, with train.wta=scene) | anchored
            (agent frame, constant-velocity prior) | smooth (anchored, paths in a
            Bernstein basis) | paper. ``experiments/results/quality.md`` and
            ``behaviour.md`` measure them.
        lane_candidates: decoder=lanes, kinematic, worlds: lane nodes of its scene each agent's goal
            pointer weighs, the nearest its constant-velocity endpoint (0, or at least
            graph.max_lanes: all); it bounds the decoder's memory at the av2 preset
            (``experiments/results/lane_candidates.md``).
        dynamic: False: HeteroGCN-static (one topology, the last snapshot's).
        recurrent: False: a GCM of its own per snapshot (no parameter sharing).
        norm: LayerNorm placement: nodes | all | none (``model.hetero_conv``).
        local_motion: the motion encoder also sees each agent's own-frame motion.
        remat: recompute each snapshot's activations in the backward pass (less memory
            for some more compute).
        top_mode: which mode gets the highest probability (the @1 forecast):
            platoon (the default): straight_on, with a leader that keeps going at
            its follower's pace no hindrance to it; straight_on: kinematic, and a
            road user that keeps going towards a junction whose top mode goes
            straight gets the straight mode nearest its constant-acceleration
            endpoint; kinematic: expected_error,
            except that a road user with no junction and no other agent ahead within
            its reach gets the mode nearest its own constant-acceleration endpoint, and
            one that keeps going towards a junction (moving, not braking, no one ahead)
            no mode at rest (``anchor``); expected_error, the
            one nearest the others' endpoints on average under the forecast's own
            probabilities (a minimum-Bayes-risk choice); or probability, the most
            probable (the paper's). An inference-time choice
            (``prediction.rank_top_mode``): training is the same for all.
        follow: what holds each road user's modes behind the car ahead of it in its lane
            (``model.follow``): kinematic (that car's constant-acceleration path), world
            (its own mode k, for the multi-agent track's worlds), yield (world, and in
            each world the road users give way where two agents come within 1.2 m at a
            step) or none. Applied to the forecast after the decoder, at prediction time
            (training's validation included): the gradient steps are the same for all.
        dtype: compute dtype of the encoder (``model.precision``): bfloat16 runs its
            matmuls and activations in bf16; parameters, optimizer state, decoder and
            loss stay float32.
    """

    hidden: int = 128
    num_gcm_layers: int = 3
    num_modes: int = 6
    map_layers: int = 2
    conv: str = "hetero"
    gcm: str = "stack"
    gate: str = "sum"
    map_encoder: str = "sage"
    motion_encoder: str = "gru"
    decoder: str = "kinematic"
    lane_candidates: int = 512
    dynamic: bool = True
    recurrent: bool = True
    norm: str = "nodes"
    local_motion: bool = True
    remat: bool = False
    top_mode: str = "platoon"
    follow: str = "kinematic"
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
    """Training: optimizer, loss and its terms, input, checkpoints and devices.

    Attributes:
        batch_size: scenes per step, over all devices.
        epochs: passes over the training split.
        lr: peak learning rate (AdamW, warmup then cosine decay).
        lr_end: learning rate at the last step.
        warmup_steps: linear warmup from 0 (at most half the steps).
        weight_decay: AdamW's decoupled weight decay.
        grad_clip: global gradient-norm clip.
        lambda_goal: weight of the goal term.
        lambda_reg: weight of the trajectory regression (winner takes all).
        lambda_score: weight of the mode-score term.
        lambda_road: weight of the on-road term for the modes winner-takes-all leaves
            untrained (``model.losses.road_loss``); 0 is the paper's loss.
        lambda_road_path: weight of the on-road term over the paths of the same modes
            (``model.losses.road_path_loss_and_count``): how far a point of a path, one
            each second, lies beyond a lane's half width from every lane piece of the
            crop; 0: none (the goal term alone).
        road_lanes: the lanes the on-road term judges a goal against: reachable (the
            agent's E1 lane nodes at the last snapshot) | all (every lane piece of the
            crop, the off-road metric's own lanes).
        score_margin: the max-margin score loss's margin.
        loss: the loss function, a named part (``model.registry``).
        score_loss: cross_entropy on the best mode (HiVT/QCNet style) | max_margin
            (the paper's).
        loss_agents: agents in the loss: dynamic (AV2's dynamic types) | all.
        wta: whose best mode winner-takes-all trains: agent (each agent's own, the
            paper's) | scene (the multi-agent track's joint loss: the world, the one
            mode index k of every scored agent of a scene, of least mean goal error;
            what ``model.decoder=worlds`` trains with).
        lambda_marginal: with wta=scene, the weight of each agent's own best mode's goal
            and regression terms beside the joint world's (the per-agent
            winner-takes-all as well as the joint one, so that an agent's modes also
            cover its own future where its world is not the scene's best); 0: the joint
            loss alone.
        lambda_collision: with wta=scene, the weight of the collision term
            (``model.losses.collision_loss``): how far actors of one world come inside
            the track's collision distance of each other where the truth keeps them
            apart; 0: none.
        seed: parameter initialisation and epoch order.
        checkpoint_every: steps between checkpoints of the latest state.
        max_steps: 0: no limit beyond epochs.
        eval_max_batches: validation batches per epoch end; 0: the whole split.
        input: memory (the training split loaded whole) | stream (read shard by shard
            in a background thread, ``input_pipeline``).
        shuffle_shards: stream: shards whose scenes are shuffled together (memory: two
            windows of them).
        budget_scenes: stream: scenes the batch budgets are fitted on.
        devices: data-parallel devices (mesh axis "data"); 0: all of them. The batch is
            split evenly over them.
    """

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
    lambda_road: float = 0.5
    lambda_road_path: float = 0.0
    road_lanes: str = "reachable"
    score_margin: float = 0.2
    loss: str = "hgcrn"
    score_loss: str = "cross_entropy"
    loss_agents: str = "dynamic"
    wta: str = "agent"
    lambda_marginal: float = 0.0
    lambda_collision: float = 0.0
    seed: int = 0
    checkpoint_every: int = 200
    max_steps: int = 0
    eval_max_batches: int = 0
    input: str = "memory"
    shuffle_shards: int = 4
    budget_scenes: int = 2048
    devices: int = 0

    def __post_init__(self) -> None:
        _check_fields("train", self)
        if self.lambda_marginal and self.wta != "scene":
            raise ValueError(
                "train.lambda_marginal weighs the per-agent terms beside the joint loss: "
                "it needs train.wta=scene"
            )
        if self.lambda_collision and self.wta != "scene":
            raise ValueError(
                "train.lambda_collision judges worlds, the mode k of every scored agent: "
                "it needs train.wta=scene"
            )


def graph_settings_hash(graph: GraphConfig) -> str:
    """16 hex digits of the sha256 of the graph settings (the preset name is not part)."""
    blob = json.dumps(dataclasses.asdict(graph), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


@dataclass(frozen=True)
class Config:
    """A whole configuration.

    Attributes:
        preset: the name of the preset it started from (``configs``).
        graph: graph construction.
        model: the model.
        train: training.
        plugins: modules or .py files that register parts of the user's own
            (``model.registry``); a run directory keeps copies of the files, so its
            model can always be rebuilt.
    """

    preset: str = "av2"
    graph: GraphConfig = field(default_factory=GraphConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    plugins: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        t = self.train
        if self.model.decoder == "worlds" and t.wta != "scene":
            raise ValueError(
                "model.decoder=worlds scores whole worlds: train it with train.wta=scene"
            )
        _check_memory(
            f"train.batch_size={t.batch_size}", t.batch_size, self.graph, "use a smaller batch"
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def graph_hash(self) -> str:
        """Hash of the graph settings: preprocessed data is valid for one hash."""
        return graph_settings_hash(self.graph)

    def trains_as(self, other: Config) -> bool:
        """Whether the two train the same run: equal but for the fields chosen at
        prediction time alone (``PREDICTION_TIME``), which no gradient step, checkpoint
        choice or batch budget depends on."""
        return _training_part(self) == _training_part(other)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Config:
        return Config(
            preset=d["preset"],
            graph=GraphConfig(**d["graph"]),
            model=ModelConfig(**d["model"]),
            train=TrainConfig(**d["train"]),
            plugins=tuple(d.get("plugins", ())),
        )


# section.field of the fields chosen at prediction time only: a run is resumed under
# another value of them (``runs.prepare_run``) and evaluated under any (eval --top-mode).
# model.follow is not one: training's validation, and so the best checkpoint, applies it.
PREDICTION_TIME = ("model.top_mode",)


def _training_part(cfg: Config) -> dict[str, Any]:
    """``cfg.to_dict()`` without the ``PREDICTION_TIME`` fields."""
    d = cfg.to_dict()
    for key in PREDICTION_TIME:
        section, name = key.split(".")
        del d[section][name]
    return d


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
    """Apply ``section.field=value`` assignments (sections: graph, model, train). The
    whole configuration is checked once, after all of them: a rule between two fields
    (``Config.__post_init__``) does not depend on the order they are given in."""
    sections = {name: getattr(cfg, name) for name in ("graph", "model", "train")}
    for item in assignments:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ValueError(f"override {item!r} is not section.field=value")
        key, value = item.split("=", 1)
        section, name = key.split(".", 1)
        if section not in ("graph", "model", "train"):
            raise ValueError(f"unknown section {section!r} in {item!r}")
        sub = sections[section]
        types = {f.name: f.type for f in fields(sub)}
        if name not in types:
            raise ValueError(f"unknown field {section}.{name}; fields: {sorted(types)}")
        try:
            typed = _coerce(value, types[name])
        except ValueError:
            raise ValueError(f"{key}={value!r} is not of type {types[name]}") from None
        sections[section] = replace(sub, **{name: typed})
    return replace(cfg, **sections) if assignments else cfg
