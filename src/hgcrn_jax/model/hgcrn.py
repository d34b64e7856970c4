"""HeteroGCN assembled: map encoder, motion encoder, recurrent GCM over snapshots
(``nn.scan``, i.e. ``jax.lax.scan``), decoder. Every part is looked up by name in the
registry (``model.registry``) from the config, or passed in directly as a class or
function (``HGCRN(cfg, graph, conv=MyConv)``) for experiments in Python.

Variants (the paper's ablations, section VI-C), from ``ModelConfig``:
- ``conv="homo"``: HomoGCN, one message scheme and one max over all incoming edges;
- ``dynamic=False``: HeteroGCN-static: one common topology (the last snapshot's, the
  scene as it is when the forecast is made, as static-graph models build it) for all P
  GCM passes; the first pass takes the motion encoder's final state, each later one
  feeds on the previous, with the GCM shared across passes as in the recurrent model;
- ``recurrent=False``: one GCM per snapshot with its own parameters (P times as many);
- ``motion_encoder="none"``: agents enter the GCM with a linear embedding of their state;
- ``num_gcm_layers=0``: no GCM at all, the decoder reads the motion encoder's final
  state (table IV's first row).
"""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from hgcrn_jax.config import GraphConfig, ModelConfig
from hgcrn_jax.model import registry
from hgcrn_jax.model.decoder import Lanes
from hgcrn_jax.model.graph_batch import Edges, GraphBatch, make_graph_batch
from hgcrn_jax.model.hetero_conv import relation_edges
from hgcrn_jax.model.precision import cast_floats

Gate = Callable[[jax.Array, jax.Array], jax.Array]


class SnapshotStep(nn.Module):
    """One recurrent step: agents <- g(H_{p-1}, M_p); H_p = GCM(H_{p-1}, A_p)."""

    cfg: ModelConfig
    conv: type[nn.Module]
    gate: Gate
    gcm: type[nn.Module]

    @nn.compact
    def __call__(self, carry, xs, static):
        h_a, h_l = carry
        m_p, c_a, e1, e3 = xs
        c_l, e0 = static
        h_a = self.gate(h_a, m_p)
        gcm = self.gcm(
            self.cfg.hidden, self.cfg.num_gcm_layers, self.cfg.norm, self.conv, name="gcm"
        )
        h_a, h_l = gcm((h_a, h_l), (c_a, c_l), relation_edges(e0, Edges(*e1), Edges(*e3)))
        return (h_a, h_l), h_a


class StaticPass(nn.Module):
    """One GCM pass of HeteroGCN-static on the common topology (no gate: the passes
    feed on each other, the motion state entered once before the first)."""

    cfg: ModelConfig
    conv: type[nn.Module]
    gcm: type[nn.Module]

    @nn.compact
    def __call__(self, carry, _, static):
        c_a, c_l, e0, e1, e3 = static
        gcm = self.gcm(
            self.cfg.hidden, self.cfg.num_gcm_layers, self.cfg.norm, self.conv, name="gcm"
        )
        h_a, h_l = gcm(carry, (c_a, c_l), relation_edges(e0, Edges(*e1), Edges(*e3)))
        return (h_a, h_l), h_a


class HGCRN(nn.Module):
    """``apply(params, batch)`` -> (trajectories (B, A, K, F, 2) in the scenario frame,
    scores (B, A, K)). ``batch`` is a dict of the schema's arrays with a batch axis."""

    cfg: ModelConfig
    graph: GraphConfig
    conv: type[nn.Module] | None = None
    gate: Gate | None = None
    gcm: type[nn.Module] | None = None
    map_encoder: type[nn.Module] | None = None
    motion_encoder: type[nn.Module] | None = None
    decoder: type[nn.Module] | None = None

    def part(self, kind: str):
        """The part passed in, or the one the config names."""
        given = getattr(self, kind)
        return given if given is not None else registry.get(kind, getattr(self.cfg, kind))

    @nn.compact
    def __call__(self, batch: dict[str, jax.Array]) -> tuple[jax.Array, jax.Array]:
        """A packed batch -> trajectories (B, A, K, F, 2) and scores (B, A, K). Long on
        purpose: section V in its order (map encoder, motion encoder, the scan of the
        GCM over the snapshots, the decoder), so the paper's figure reads in one place."""
        cfg = self.cfg
        conv, gate, gcm = self.part("conv"), self.part("gate"), self.part("gcm")
        g32: GraphBatch = make_graph_batch(batch)
        # the encoder computes in the compute dtype (model.precision); the decoder reads
        # the agents' states and positions in float32
        g: GraphBatch = cast_floats(g32, cfg.dtype)
        B, P, A = batch["agent_valid"].shape
        d = cfg.hidden

        h_l = self.part("map_encoder")(d, cfg.map_layers, name="map_encoder")(
            g.lane_feat, g.lane_mask, g.map_edges
        )
        m = self.part("motion_encoder")(d, cfg.local_motion, name="motion_encoder")(
            g.agent_state, g.agent_type, g.agent_disp, g.agent_valid
        )  # (P, N_a, d)
        e1, e3 = tuple(g.e1), tuple(g.e3)
        if cfg.num_gcm_layers == 0:  # motion encoding only
            h_a, states = m[-1], m
        elif not cfg.dynamic:
            last = lambda x: x[-1]  # noqa: E731
            static = (
                g.agent_coord[-1],
                g.lane_coord,
                g.e0,
                tuple(map(last, e1)),
                tuple(map(last, e3)),
            )
            scan = nn.scan(
                StaticPass,
                variable_broadcast="params",
                split_rngs={"params": False},
                in_axes=(0, nn.broadcast),
                length=P,
            )
            (h_a, h_l), states = scan(cfg, conv, gcm, name="static")(
                (m[-1], h_l), jnp.zeros((P,)), static
            )
        else:
            # remat: keep only each snapshot's carry for the backward pass and recompute the
            # rest, trading ~1/3 more compute for activation memory that no longer grows
            # with P x layers (what batch 128 at the av2 preset needs)
            step_cls = nn.remat(SnapshotStep, prevent_cse=False) if cfg.remat else SnapshotStep
            shared = (
                {"variable_broadcast": "params", "split_rngs": {"params": False}}
                if cfg.recurrent
                else {"variable_axes": {"params": 0}, "split_rngs": {"params": True}}
            )
            scan = nn.scan(step_cls, in_axes=(0, nn.broadcast), length=P, **shared)
            h_a = jnp.zeros((g.num_agents, d), m.dtype)  # H_0^0 = 0
            (h_a, h_l), states = scan(cfg, conv, gate, gcm, name="encoder")(
                (h_a, h_l), (m, g.agent_coord, e1, e3), (g.lane_coord, g.e0)
            )
        # H_p^0 after every snapshot (or pass), per agent slot (P, B*A, d), kept when
        # "intermediates" is mutable
        self.sow("intermediates", "agent_states", g.unpack(states, axis=1))

        decoder = self.part("decoder")(d, cfg.num_modes, self.graph.num_future, name="decoder")
        h_a = h_a.astype(jnp.promote_types(h_a.dtype, jnp.float32))
        extra = {}
        if getattr(decoder, "reads_lanes", False):  # a decoder that reads the lane nodes
            scene = g.agent_slots // A  # (N_a,); B where no agent
            extra["lanes"] = Lanes(
                h_l, g32.lane_coord, g32.lane_mask, batch["lane_rows"], cfg.lane_candidates, scene
            )
        if getattr(decoder, "reads_motion", False):  # and the observed displacements
            extra["disp"] = g32.agent_disp
        traj, scores = decoder(h_a, g32.agent_state[-1], **extra)  # (N_a, K, F, 2) m, scene
        # back from the packed agent rows to the B*A agent slots (zeros where no agent)
        traj, scores = g32.unpack(traj), g32.unpack(scores)
        K, F = cfg.num_modes, self.graph.num_future
        return traj.reshape(B, A, K, F, 2), scores.reshape(B, A, K)
