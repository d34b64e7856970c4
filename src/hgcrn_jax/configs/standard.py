"""The standard recipe, the shipped model's: the tiny preset before its lane crop grew to
150 m (the 60 m crop, ``tiny.LANE_60``), with the ranking of then (``model.top_mode=
kinematic``) and the on-road term at the goals alone (``train.lambda_road_path=0``); a
model twice as wide with the paper's three operators, trained three times as long
(``make standard`` preprocesses its data, trains it, evaluates it and packages it). It
moves to the tiny preset's crop, ranking and path term when it is trained again so: a
run of it takes 1.4-2.1 hours on 2 CPU cores at 60 m, about 2 hours at 150 m (4.8 min an
epoch over a first run's first 7 epochs) before the path term, which makes a train step
of the tiny preset 1.12x as long (``experiments/results/road_path_cost.md``)."""

from dataclasses import replace

from hgcrn_jax.config import Config, override
from hgcrn_jax.configs import tiny

NAME = "standard"


def get_config() -> Config:
    base = override(
        tiny.get_config(), [*tiny.LANE_60, "model.top_mode=kinematic", "train.lambda_road_path=0"]
    )
    return replace(
        base,
        preset=NAME,
        model=replace(base.model, hidden=64, num_gcm_layers=3),
        train=replace(base.train, epochs=24, lr=1e-3, warmup_steps=200),
    )
