"""The heterogeneous graph convolution operator (eqs. 6-10) and the GCM stack.

For each relation r and edge j -> i:
    rel  = psi_r((Q_z h_i) * h_j, c_i - c_j)          psi: linear + ReLU, Q_z per target type
    m_ji = f_r(h_j || rel)                             f: MLP 2d -> d
    msg_i = ReLU(sum_r max_{j in N_r(i)} m_ji)         max via segment_max; 0 with no neighbour
    h_i' = ReLU(W_z [nu_z(h_i) || msg_i] + h_i)        nu: linear + ReLU, W_z per node type
``HomoConv`` is HomoGCN (section VI-C): one message scheme for every node and edge type,
so one psi/f/Q/W/nu and a single max over all incoming edges of a node, whatever their
relation (the graph seen as one homogeneous graph of agents and lanes).

``norm`` places LayerNorms, which the paper's equations do not have: without any, the
Hadamard product makes the recurrent stack grow super-exponentially (with random weights
the states overflow float32 by the 5th snapshot, measured on the embedded data).
- ``"nodes"`` (the default): pre-norm, as in pre-LN transformers: each node type's state
  is normalised once per operator before it enters the messages and nu, and the update
  is normalised before the residual. Messages see bounded inputs; edges carry no norm.
- ``"all"``: LaneGCN's placement (its GroupNorm after nearly every linear layer): a
  LayerNorm inside psi, f and nu and before the residual; on every edge, so slower.
- ``"none"``: the paper's equations exactly (for tests and short recurrences).
"""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from hgcrn_jax.model.graph_batch import Edges
from hgcrn_jax.model.layers import MLP, Gathered, Norm, PartsDense
from hgcrn_jax.model.ops import gather, segment_max

AGENT, LANE = 0, 1
# relation name -> (source node type, target node type)
RELATIONS: dict[str, tuple[int, int]] = {
    "e0": (LANE, LANE),  # lane -> lane
    "e1": (AGENT, LANE),  # agent -> lane
    "e2": (LANE, AGENT),  # lane -> agent (E1 reversed)
    "e3": (AGENT, AGENT),  # agent -> agent
}


def relation_edges(e0: Edges, e1: Edges, e3: Edges) -> dict[str, Edges]:
    """The four relations of a snapshot; E2 is E1 with source and target swapped."""
    return {"e0": e0, "e1": e1, "e2": Edges(e1.tgt, e1.src, e1.mask), "e3": e3}


NORMS = ("nodes", "all", "none")


class HeteroConv(nn.Module):
    hidden: int
    norm: str = "nodes"  # one of NORMS

    @nn.compact
    def __call__(
        self,
        h: tuple[jax.Array, jax.Array],
        c: tuple[jax.Array, jax.Array],
        edges: dict[str, Edges],
    ) -> tuple[jax.Array, jax.Array]:
        d = self.hidden
        if self.norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, not {self.norm!r}")
        on_edges, on_nodes = self.norm == "all", self.norm != "none"
        made: dict[str, nn.Module] = {}

        def part(kind: str, ident: object, make: Callable[[str], nn.Module]) -> nn.Module:
            name = f"{kind}_{ident}"
            if name not in made:
                made[name] = make(name)
            return made[name]

        res = h  # the residual always adds the incoming state
        if self.norm == "nodes":
            h = tuple(part("in_norm", z, lambda n: Norm(True, name=n))(h[z]) for z in (AGENT, LANE))
        # Q_z h_i is computed once per target node and gathered per edge: the same values
        # as gathering h_i first, with a matmul over N_z rows instead of every edge's
        qh: dict[int, jax.Array] = {}
        for zt in sorted({RELATIONS[r][1] for r in edges}):
            qh[zt] = part("q", zt, lambda n: nn.Dense(d, name=n))(h[zt])
        msg = [jnp.zeros_like(h[AGENT]), jnp.zeros_like(h[LANE])]
        for r, e in edges.items():
            zs, zt = RELATIONS[r]
            psi = part("psi", r, lambda n: PartsDense(d, name=n))
            psi_norm = part("psi_norm", r, lambda n: Norm(on_edges, name=n))
            f = part("f", r, lambda n: MLP((d, d), norm=on_edges, name=n))
            qi, hj = gather(qh[zt], e.tgt), gather(h[zs], e.src)  # (E, d)
            dc = gather(c[zt], e.tgt) - gather(c[zs], e.src)  # (E, 2)
            rel = nn.relu(psi_norm(psi(qi * hj, dc)))  # psi((Q h_i) * h_j, c_i - c_j)
            # f(h_j || rel): f's first layer projects h_j on the source nodes and gathers
            # the projections where there are fewer nodes than edges (layers.Gathered)
            m = f(Gathered(h[zs], e.src), rel)
            msg[zt] = msg[zt] + segment_max(m, e.tgt, e.mask, h[zt].shape[0])
        out = []
        for z in (AGENT, LANE):
            nu = part("nu", z, lambda n: nn.Dense(d, name=n))
            nu_norm = part("nu_norm", z, lambda n: Norm(on_edges, name=n))
            w = part("w", z, lambda n: PartsDense(d, name=n))
            w_norm = part("w_norm", z, lambda n: Norm(on_nodes, name=n))
            upd = w_norm(w(nn.relu(nu_norm(nu(h[z]))), nn.relu(msg[z])))  # W_z [nu || msg]
            out.append(nn.relu(upd + res[z]))
        return out[AGENT], out[LANE]


def union_graph(
    h: tuple[jax.Array, jax.Array], c: tuple[jax.Array, jax.Array], edges: dict[str, Edges]
) -> tuple[jax.Array, jax.Array, Edges]:
    """Agents and lanes as one node set (agents first) and the relations as one edge list
    (padding at the sentinel N_a + N_l): the heterogeneous graph seen as homogeneous."""
    n_a, n_l = h[AGENT].shape[0], h[LANE].shape[0]
    n = n_a + n_l
    offset = (0, n_a)
    src, tgt, mask = [], [], []
    for r, e in edges.items():
        zs, zt = RELATIONS[r]
        for idx, z, out in ((e.src, zs, src), (e.tgt, zt, tgt)):
            out.append(jnp.where(e.mask, idx + offset[z], n))
        mask.append(e.mask)
    return (
        jnp.concatenate(h),
        jnp.concatenate(c),
        Edges(jnp.concatenate(src), jnp.concatenate(tgt), jnp.concatenate(mask)),
    )


class HomoConv(nn.Module):
    """HomoGCN's operator: eqs. 6-10 with one parameter set and one max over every
    incoming edge of a node (any relation), on the union graph."""

    hidden: int
    norm: str = "nodes"

    @nn.compact
    def __call__(self, h, c, edges):
        d = self.hidden
        if self.norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, not {self.norm!r}")
        on_edges, on_nodes = self.norm == "all", self.norm != "none"
        n_a = h[AGENT].shape[0]
        x, cc, e = union_graph(h, c, edges)
        res = x
        if self.norm == "nodes":
            x = Norm(True, name="in_norm")(x)
        qi = gather(nn.Dense(d, name="q")(x), e.tgt)
        hj = gather(x, e.src)
        dc = gather(cc, e.tgt) - gather(cc, e.src)
        rel = nn.relu(Norm(on_edges, name="psi_norm")(PartsDense(d, name="psi")(qi * hj, dc)))
        m = MLP((d, d), norm=on_edges, name="f")(Gathered(x, e.src), rel)
        msg = segment_max(m, e.tgt, e.mask, x.shape[0])
        nu = nn.relu(Norm(on_edges, name="nu_norm")(nn.Dense(d, name="nu")(x)))
        upd = Norm(on_nodes, name="w_norm")(PartsDense(d, name="w")(nu, nn.relu(msg)))
        out = nn.relu(upd + res)
        return out[:n_a], out[n_a:]


class GCM(nn.Module):
    """A stack of ``num_layers`` operators applied to one snapshot."""

    hidden: int
    num_layers: int
    norm: str = "nodes"
    conv: type[nn.Module] = HeteroConv

    @nn.compact
    def __call__(self, h, c, edges):
        for i in range(self.num_layers):
            h = self.conv(self.hidden, norm=self.norm, name=f"conv_{i}")(h, c, edges)
        return h
