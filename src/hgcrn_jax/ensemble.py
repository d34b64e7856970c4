"""The self-ensemble of section VI-B: M submodels, their M x K forecasts of each agent
pooled and clustered by k-means into K, cluster centres as the forecasts and the
members' probabilities summed per cluster as the confidences.

Clustering is scikit-learn's KMeans (k-means++ seeding, ``n_init`` restarts, a fixed
``random_state``: deterministic) on either
- ``endpoints``: the 2-D final positions (the centre's trajectory is the mean of its
  members' trajectories, so its endpoint is the k-means centre), or
- ``trajectories``: whole trajectories flattened to 2F dimensions,
and with either weighting (``WEIGHTS``):
- ``probability``: each forecast weighs its probability / M in the k-means objective and
  in its cluster's mean. Confident modes pull the centres, and a distinct mode that few
  members hold, with little probability, can be merged into a larger cluster.
- ``none``: every pooled forecast counts the same in k-means and in the centre's mean,
  so the centres spread over where the members' modes lie.
Either way a cluster's probability is the sum of its members' probabilities, normalised.
Members may differ in graph settings (k nearest lanes, delta...): each predicts on the
graphs of its own configuration.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from sklearn.cluster import KMeans

from hgcrn_jax.anchor import anchor_for
from hgcrn_jax.errors import InputError, MissingFileError
from hgcrn_jax.prediction import predict_split, rank_top_mode, softmax

MODES = ("endpoints", "trajectories")
WEIGHTS = ("probability", "none")


def cluster(
    forecasts: np.ndarray,
    probs: np.ndarray,
    k: int,
    mode: str = "endpoints",
    seed: int = 0,
    weights: str = "probability",
) -> tuple[np.ndarray, np.ndarray]:
    """Pooled forecasts (N, T, 2) with probabilities (N,) (summing to M over members) ->
    K forecasts (K, T, 2) and their probabilities (K,) summing to 1."""
    if mode not in MODES:
        raise ValueError(f"clustering mode {mode!r} is not one of {MODES}")
    if weights not in WEIGHTS:
        raise ValueError(f"cluster weighting {weights!r} is not one of {WEIGHTS}")
    p = np.asarray(probs, np.float64)
    p = p / p.sum()
    # what each forecast weighs in k-means and in its centre's mean
    w = p if weights == "probability" else np.full(len(p), 1.0 / len(p))
    x = forecasts[:, -1] if mode == "endpoints" else forecasts.reshape(len(forecasts), -1)
    distinct = len(np.unique(np.round(x, 6), axis=0))
    if distinct <= k:  # identical members: nothing to cluster, keep the distinct modes
        _, first, inv = np.unique(np.round(x, 6), axis=0, return_index=True, return_inverse=True)
        out_f = forecasts[np.sort(first)]
        order = np.argsort(first)
        q = np.bincount(inv.reshape(-1), weights=p, minlength=len(first))[order]
        pad = k - len(out_f)
        if pad:
            out_f = np.concatenate([out_f, np.repeat(out_f[-1:], pad, 0)])
            q = np.concatenate([q, np.zeros(pad)])
        return out_f, q / q.sum()
    km = KMeans(n_clusters=k, n_init=4, random_state=seed).fit(x, sample_weight=w)
    labels = km.labels_
    out_f = np.zeros((k, *forecasts.shape[1:]))
    out_p = np.zeros(k)
    for c in range(k):
        m = labels == c
        wc = w[m]
        out_p[c] = p[m].sum()
        if wc.sum() > 0:
            out_f[c] = np.tensordot(wc / wc.sum(), forecasts[m], axes=1)
        else:  # a cluster of zero weight: the plain mean of its members
            out_f[c] = forecasts[m].mean(0) if m.any() else forecasts[0]
    return out_f, out_p / out_p.sum()


def combine(
    member_traj: np.ndarray,
    member_probs: np.ndarray,
    mask: np.ndarray,
    mode: str,
    seed: int = 0,
    weights: str = "probability",
) -> tuple[np.ndarray, np.ndarray]:
    """Members' forecasts (M, S, A, K, F, 2) and probabilities (M, S, A, K) -> the
    ensemble's (S, A, K, F, 2), (S, A, K) for the agents in ``mask`` (S, A); elsewhere
    the first member's (``clustered`` says which agents need the k-means)."""
    M, S, A, K = member_probs.shape
    traj = member_traj[0].copy()
    probs = member_probs[0].copy()
    for s, a in zip(*np.nonzero(mask)):
        f = member_traj[:, s, a].reshape(M * K, *member_traj.shape[-2:])
        p = member_probs[:, s, a].reshape(M * K)
        traj[s, a], probs[s, a] = cluster(f, p, K, mode, seed, weights)
    return traj, probs


def forecast(
    member_traj: np.ndarray,
    member_probs: np.ndarray,
    data: dict[str, np.ndarray],
    mode: str,
    weights: str,
    top_mode: str,
) -> tuple[np.ndarray, np.ndarray]:
    """The ensemble's forecasts of a split: the ``clustered`` agents combined, then the
    top mode chosen among the cluster centres (``model.top_mode``)."""
    traj, probs = combine(member_traj, member_probs, clustered(data), mode, weights=weights)
    anchor = anchor_for(top_mode, data, traj.shape[-2])
    return traj, rank_top_mode(traj, probs, top_mode, anchor=anchor)


def clustered(data: dict[str, np.ndarray]) -> np.ndarray:
    """The agents (S, A) an ensemble clusters: the focal and the scored tracks observed at
    the last history step, the ones the metrics and a submission read. One k-means per
    agent is the ensemble's cost, and a scene has tens of other tracks."""
    scored = data["agent_scored"].copy()
    scored[:, 0] = True  # the focal track
    return data["agent_mask"] & data["agent_valid"][:, -1] & scored


def members(paths: list[Path]) -> list[Path]:
    """Run directories of an ensemble: the runs below one folder, or the listed runs."""
    out: list[Path] = []
    for p in paths:
        if (p / "config.json").is_file():
            out.append(p)
        elif p.is_dir():
            out += sorted(q for q in p.iterdir() if (q / "config.json").is_file())
        else:
            raise MissingFileError(p, "not a run directory nor a folder of runs")
    if len(out) < 2:
        raise InputError(paths[0] if paths else "--ensemble", "an ensemble needs 2 runs or more")
    return out


def predict_members(models: list, data_for) -> tuple[np.ndarray, np.ndarray, dict]:
    """Each member's forecasts and calibrated probabilities on its own graphs:
    ``data_for(cfg)`` gives the split's arrays for a member configuration (cached by
    graph settings). Returns (M, S, A, K, F, 2), (M, S, A, K) and the first member's
    arrays (targets, masks: the same scenes for all)."""
    trajs, probs, ids, first = [], [], [], None
    for m in models:
        data = data_for(m.cfg)
        tr, sc = predict_split(m.predict, m.params, data, m.budgets)
        trajs.append(tr)
        ids.append(data["agent_track_id"])
        probs.append(softmax(sc / m.temperature))
        if first is None:
            first = data
        elif list(first["scenario_id"]) != list(data["scenario_id"]):
            raise InputError("--ensemble", "members saw different scenes")
    A = max(t.shape[1] for t in trajs)  # members may pad agents differently
    if any(t.shape[1] != A for t in trajs):
        raise InputError("--ensemble", "members differ in max_agents: give them one budget")
    if len({t.shape[2:] for t in trajs}) > 1:
        raise InputError("--ensemble", "members differ in the number of modes or future steps")
    # graph settings (the agent radius, say) decide which agent fills which row: rows are
    # pooled only where every member holds the same track in them
    for i, member_ids in enumerate(ids[1:], start=2):
        if not np.array_equal(member_ids, ids[0]):
            raise InputError(
                "--ensemble",
                f"member {i} has graph settings that put other agents in the rows than "
                "member 1's (the agent radius or budget): give them one",
            )
    return np.stack(trajs), np.stack(probs), first
