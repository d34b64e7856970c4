"""Shards -> batches (numpy, on the host).

A batch is a jraph-style disjoint union: node arrays keep a batch axis (B, A, ...) and
(B, L, ...), which the model flattens to B*A agent and B*L lane rows; edge lists of the B
scenarios are packed into one list per relation with global node indices, padded to a
per-batch budget with the global sentinel (B*A or B*L). Per-scenario budgets are sized
for the largest scenes, so a batch of B scenes rarely needs B times that: packing to a
budget fitted on the training split (mean + 4 standard deviations of a batch's total)
cuts the padded edges the model computes on. A batch over budget drops its last edges
and counts them (``overflow``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from hgcrn_jax import schema

EDGE_FIELDS = ("e0", "e1", "e3", "map_edges")
ROUND = 128


@dataclass(frozen=True)
class EdgeBudgets:
    """Edges per batch for each relation (per snapshot for e1/e3, per relation for map)."""

    batch_size: int
    e0: int
    e1: int
    e3: int
    map_edges: int

    def as_dict(self) -> dict[str, int]:
        return {"e0": self.e0, "e1": self.e1, "e3": self.e3, "map_edges": self.map_edges}


def _round(x: float) -> int:
    return int(np.ceil(max(x, 1.0) / ROUND) * ROUND)


def fit_edge_budgets(data: dict[str, np.ndarray], batch_size: int) -> EdgeBudgets:
    """Budgets from the split's per-scenario edge counts (capped at B x the scene budget)."""
    out = {}
    for f in EDGE_FIELDS:
        m = data[f + "_mask"]  # (S, [P|R,] E)
        counts = (
            m.sum(-1).reshape(len(m), -1).max(1).astype(np.float64)
            if m.ndim > 2
            else m.sum(-1).astype(np.float64)
        )
        cap = batch_size * m.shape[-1]
        want = batch_size * counts.mean() + 4.0 * np.sqrt(batch_size) * counts.std()
        out[f] = min(cap, _round(want)) if len(counts) else cap
    return EdgeBudgets(batch_size, **out)


def full_budgets(data: dict[str, np.ndarray], batch_size: int) -> EdgeBudgets:
    """Budgets that never overflow (B x the per-scenario budget)."""
    return EdgeBudgets(batch_size, *(batch_size * data[f + "_mask"].shape[-1] for f in EDGE_FIELDS))


def _pack_edges(
    e: np.ndarray,
    m: np.ndarray,
    off_src: int,
    off_tgt: int,
    budget: int,
    sent_src: int,
    sent_tgt: int,
) -> tuple[np.ndarray, np.ndarray, int]:
    """e (B, 2, E), m (B, E) -> (2, budget) global, mask (budget,), overflow count."""
    b, k = np.nonzero(m)
    src = e[b, 0, k] + b * off_src
    tgt = e[b, 1, k] + b * off_tgt
    n = len(b)
    over = max(0, n - budget)
    n = min(n, budget)
    out = np.empty((2, budget), np.int32)
    out[0].fill(sent_src)
    out[1].fill(sent_tgt)
    out[0, :n] = src[:n]
    out[1, :n] = tgt[:n]
    mask = np.zeros(budget, bool)
    mask[:n] = True
    return out, mask, over


def pack(rows: dict[str, np.ndarray], budgets: EdgeBudgets) -> dict[str, np.ndarray]:
    """Scenario-stacked arrays (B, ...) -> a packed batch for the model."""
    B, P, A = rows["agent_valid"].shape
    L = rows["lane_mask"].shape[1]
    Na, Nl = B * A, B * L
    out = {
        k: v
        for k, v in rows.items()
        if k not in schema.HOST_ONLY and k.split("_mask")[0] not in EDGE_FIELDS
    }
    over = 0
    e, m, o = _pack_edges(rows["e0"], rows["e0_mask"], L, L, budgets.e0, Nl, Nl)
    out["e0"], out["e0_mask"], over = e, m, over + o
    for name, off, sent in (("e1", (A, L), (Na, Nl)), ("e3", (A, A), (Na, Na))):
        budget = getattr(budgets, name)
        es, ms = [], []
        for p in range(P):
            e, m, o = _pack_edges(rows[name][:, p], rows[name + "_mask"][:, p], *off, budget, *sent)
            es.append(e)
            ms.append(m)
            over += o
        out[name], out[name + "_mask"] = np.stack(es), np.stack(ms)
    es, ms = [], []
    for r in range(rows["map_edges"].shape[1]):
        e, m, o = _pack_edges(
            rows["map_edges"][:, r], rows["map_edges_mask"][:, r], L, L, budgets.map_edges, Nl, Nl
        )
        es.append(e)
        ms.append(m)
        over += o
    out["map_edges"], out["map_edges_mask"] = np.stack(es), np.stack(ms)
    out["overflow"] = np.int32(over)
    return out


def take(data: dict[str, np.ndarray], idx: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[idx] for k, v in data.items()}


def pad_rows(rows: dict[str, np.ndarray], batch_size: int) -> dict[str, np.ndarray]:
    """Append empty scenarios (all masks False) so a last, short batch keeps its shape."""
    n = len(rows["agent_mask"])
    if n == batch_size:
        return rows
    out = {}
    for k, v in rows.items():
        fill = np.zeros((batch_size - n, *v.shape[1:]), v.dtype)
        out[k] = np.concatenate([v, fill])
    return out


def epoch_order(num: int, seed: int, epoch: int) -> np.ndarray:
    """The scenario order of an epoch: deterministic in (seed, epoch)."""
    return np.random.default_rng([seed, epoch]).permutation(num)


def train_batches(
    data: dict[str, np.ndarray], budgets: EdgeBudgets, seed: int, epoch: int, start: int = 0
) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """(batch index, packed batch) of one epoch from batch ``start`` on (drops the tail)."""
    B = budgets.batch_size
    order = epoch_order(len(data["agent_mask"]), seed, epoch)
    for i in range(start, len(order) // B):
        yield i, pack(take(data, order[i * B : (i + 1) * B]), budgets)


def eval_batches(
    data: dict[str, np.ndarray], budgets: EdgeBudgets
) -> Iterator[tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]]:
    """(scenario indices, host rows, packed batch) over the split in order; the last batch
    is padded with empty scenarios."""
    B = budgets.batch_size
    n = len(data["agent_mask"])
    for s in range(0, n, B):
        idx = np.arange(s, min(n, s + B))
        rows = take(data, idx)
        yield idx, rows, pack(pad_rows(rows, B), budgets)
