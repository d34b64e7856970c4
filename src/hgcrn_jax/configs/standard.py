"""The standard recipe, the shipped model's: the tiny preset's data, ranking and loss (the
150 m lane crop, ``model.top_mode=platoon``, the on-road term along every path) with a
model twice as wide and the paper's three operators, trained three times as long (``make
standard`` preprocesses its data, trains it, evaluates it and packages it). A run of it
takes 2.3-3.2 hours on 2 CPU cores (the standard row's seeds in
``experiments/results/quality.json``)."""

from dataclasses import replace

from hgcrn_jax.config import Config
from hgcrn_jax.configs import tiny

NAME = "standard"


def get_config() -> Config:
    base = tiny.get_config()
    return replace(
        base,
        preset=NAME,
        model=replace(base.model, hidden=64, num_gcm_layers=3),
        train=replace(base.train, epochs=24, lr=1e-3, warmup_steps=200),
    )
