"""The model's named, swappable parts.

Every part of HeteroGCN is registered here under a name, and the configuration picks
parts by name (``--set model.conv=homo``, ``--set model.decoder=paper``...). A part of your
own, in a file of your own, plugs in without editing this package:

    # my_parts.py
    from hgcrn_jax.model.registry import register
    from hgcrn_jax.model.hetero_conv import HeteroConv

    @register("conv", "scaled")
    class ScaledConv(HeteroConv):
        ...

    python -m hgcrn_jax.train --plugin my_parts.py --set model.conv=scaled ...

The run directory's config records the parts and keeps copies of the plugin files, so
eval, the API and exported models rebuild exactly the model that was trained; since those
copies are code, opening a folder imports them only when the user trusts it
(``--trust-plugins``; ``runs.load_run_plugins``), and a module the config names only when
the user names it too.

Parts and the interface each must have:
- ``conv``: a Flax module class ``(hidden, norm=...)`` whose instance maps
  ``(h, c, edges)`` to new ``(h_agents, h_lanes)``: one graph convolution operator;
- ``gcm``: a module class ``(hidden, num_layers, norm, conv)`` applying a stack of
  operators to one snapshot;
- ``gate``: a function ``g(H, M) -> H``, the spatio-temporal gate;
- ``map_encoder``: ``(hidden, num_layers)``, ``(lane_feat, lane_mask, relations) -> h``;
- ``motion_encoder``: ``(hidden, local)``, ``(state, type, disp, valid) -> M (P, N, d)``;
- ``decoder``: ``(hidden, num_modes, num_future)``, ``(h, agent_state) -> (traj, scores)``
  row by row over the batch's packed agent rows (N, not B x A: ``graph_batch``);
  one whose instance has ``reads_lanes`` True is called with the lane nodes as well,
  ``(h, agent_state, lanes)`` (``decoder.Lanes``: the lane nodes, each row's scene,
  and how many of them each agent may weigh, ``model.lane_candidates``); one with
  ``reads_motion`` True gets every snapshot's displacements too, ``disp=`` (P, N, TAU * 3);
- ``loss``: ``loss(traj, scores, batch, train_cfg, lane_radius) -> (total, parts)``.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

PARTS = ("conv", "gcm", "gate", "map_encoder", "motion_encoder", "decoder", "loss")
_REGISTRY: dict[str, dict[str, Any]] = {p: {} for p in PARTS}


def register(part: str, name: str, obj: Any = None) -> Callable:
    """Register ``obj`` as ``part`` ``name`` (usable as a decorator without ``obj``). A
    name can be registered again only with the same object (re-imports are harmless)."""
    if part not in _REGISTRY:
        raise ValueError(f"unknown part {part!r}; parts: {list(PARTS)}")

    def add(o: Any) -> Any:
        old = _REGISTRY[part].get(name)
        if old is not None and getattr(old, "__qualname__", old) != getattr(o, "__qualname__", o):
            raise ValueError(f"{part} {name!r} is registered already ({old!r})")
        _REGISTRY[part][name] = o
        return o

    return add if obj is None else add(obj)


def names(part: str) -> tuple[str, ...]:
    _ensure_builtin()
    return tuple(sorted(_REGISTRY[part]))


def get(part: str, name: str) -> Any:
    _ensure_builtin()
    try:
        return _REGISTRY[part][name]
    except KeyError:
        raise ValueError(
            f"no {part} named {name!r}; registered: {list(names(part))} (a part of your own "
            "needs --plugin FILE)"
        ) from None


def _ensure_builtin() -> None:
    """Import the package's own parts (they register themselves on import)."""
    if not _REGISTRY["decoder"]:
        importlib.import_module("hgcrn_jax.model.parts")


def load_plugins(paths: Iterable[str]) -> None:
    """Import plugin modules: a ``.py`` file (relative to the working directory) or an
    importable module name. Their ``register`` calls add parts."""
    for p in paths:
        if p.endswith(".py"):
            path = Path(p)
            if not path.is_file():
                raise FileNotFoundError(f"{p}: plugin file not found")
            key = f"hgcrn_plugin_{abs(hash(str(path.resolve())))}"
            if key in sys.modules:
                continue
            spec = importlib.util.spec_from_file_location(key, path)
            module = importlib.util.module_from_spec(spec)
            sys.modules[key] = module
            spec.loader.exec_module(module)
        else:
            importlib.import_module(p)


def check(cfg) -> None:
    """Every named part of ``cfg`` (a Config) is registered (plugins loaded first)."""
    resolved(cfg)


def resolved(cfg) -> tuple:
    """The registered objects behind every part name of ``cfg`` (ValueError for a name
    not registered): with the configuration, the key of a compiled program (a part
    registered anew is another program)."""
    from hgcrn_jax.config import PART_FIELDS

    return tuple(
        get(f, getattr(getattr(cfg, section), f))
        for section, fields_ in PART_FIELDS.items()
        for f in fields_
    )
