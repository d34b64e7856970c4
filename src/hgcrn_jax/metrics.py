"""Argoverse 2 forecasting metrics (numpy, no JAX), as the official API computes them.

Per agent, for K forecasts of T steps with probabilities p (normalised to sum 1):
ADE/FDE per mode; miss = FDE strictly over 2.0 m; brier-FDE = FDE + (1 - p)^2. The
leaderboard picks k* = argmin FDE (first index on ties) and reports minADE = ADE[k*],
minFDE = FDE[k*], MR = miss[k*], brier-minFDE = brier-FDE[k*]. K = 1 metrics use the single
most probable mode. Aggregates are means over agents.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

MISS_THRESHOLD = 2.0


def ade_fde(forecasts: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """forecasts (..., K, T, 2), gt (..., T, 2) -> ADE (..., K), FDE (..., K)."""
    err = np.linalg.norm(forecasts - gt[..., None, :, :], axis=-1)  # (..., K, T)
    return err.mean(-1), err[..., -1]


def normalise(probs: np.ndarray) -> np.ndarray:
    p = np.asarray(probs, np.float64)
    return p / p.sum(-1, keepdims=True)


def per_mode(
    forecasts: np.ndarray, gt: np.ndarray, probs: np.ndarray, miss_threshold: float = MISS_THRESHOLD
) -> dict[str, np.ndarray]:
    """The official per-mode outputs: ade, fde, is_missed, brier_fde (each (..., K))."""
    ade, fde = ade_fde(np.asarray(forecasts, np.float64), np.asarray(gt, np.float64))
    p = normalise(probs)
    return {
        "ade": ade,
        "fde": fde,
        "is_missed": fde > miss_threshold,
        "brier_fde": fde + (1.0 - p) ** 2,
    }


def per_agent(
    forecasts: np.ndarray, gt: np.ndarray, probs: np.ndarray, miss_threshold: float = MISS_THRESHOLD
) -> dict[str, np.ndarray]:
    """Leaderboard selection per agent: k*, minADE, minFDE, MR, brier-minFDE (each (...,))."""
    m = per_mode(forecasts, gt, probs, miss_threshold)
    k = np.argmin(m["fde"], axis=-1)  # first index on ties

    def pick(x: np.ndarray) -> np.ndarray:
        return np.take_along_axis(x, k[..., None], axis=-1)[..., 0]

    return {
        "best_mode": k,
        "min_ade": pick(m["ade"]),
        "min_fde": pick(m["fde"]),
        "miss": pick(m["is_missed"]),
        "brier_min_fde": pick(m["brier_fde"]),
    }


def top1(forecasts: np.ndarray, probs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The most probable mode (first on ties) as a K = 1 forecast."""
    k = np.argmax(probs, axis=-1)
    f = np.take_along_axis(forecasts, k[..., None, None, None], axis=-3)
    return f, np.ones(f.shape[:-2])


def summarize(
    forecasts: np.ndarray, probs: np.ndarray, gt: np.ndarray, miss_threshold: float = MISS_THRESHOLD
) -> dict[str, float]:
    """Means over agents: forecasts (N, K, T, 2), probs (N, K), gt (N, T, 2)."""
    n = len(gt)
    if n == 0:
        return {"count": 0}
    out: dict[str, float] = {"count": int(n)}
    f1, p1 = top1(forecasts, probs)
    a1 = per_agent(f1, gt, p1, miss_threshold)
    ak = per_agent(forecasts, gt, probs, miss_threshold)
    K = forecasts.shape[-3]
    out.update(
        {
            "minADE@1": float(a1["min_ade"].mean()),
            "minFDE@1": float(a1["min_fde"].mean()),
            "MR@1": float(a1["miss"].mean()),
        }
    )
    out.update(
        {
            f"minADE@{K}": float(ak["min_ade"].mean()),
            f"minFDE@{K}": float(ak["min_fde"].mean()),
            f"MR@{K}": float(ak["miss"].mean()),
            f"brier-minFDE@{K}": float(ak["brier_min_fde"].mean()),
        }
    )
    return out


METRIC_COLUMNS = ("minADE@1", "minFDE@1", "MR@1", "minADE@6", "minFDE@6", "MR@6", "brier-minFDE@6")
TRUST_COLUMNS = ("offroad_endpoints", "offroad_points", "DAC", "backwards_modes")


# ------------------------------------------------------------ trust metrics (not AV2's)
# What a user checks before trusting a forecast, beside the leaderboard columns.

OFFROAD_DISTANCE = 3.5  # metres from the nearest lane centerline: a lane width off the map
BACKWARDS_MIN_SPEED = 2.0  # m/s: only agents that are clearly moving can go "backwards"
BACKWARDS_MARGIN = 2.0  # metres behind the current position along the current heading


def distance_to_lanes(points: np.ndarray, mid: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """Distance of each point (..., 2) to the nearest lane piece, the centerline segment
    ``mid -/+ vec / 2`` (L, 2) each; inf without lanes."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    if len(mid) == 0:
        return np.full(np.shape(points)[:-1], np.inf)
    a = np.asarray(mid, np.float64) - 0.5 * np.asarray(vec, np.float64)  # (L, 2)
    ab = np.asarray(vec, np.float64)
    denom = np.maximum((ab * ab).sum(-1), 1e-12)
    best = np.full(len(pts), np.inf)
    for s in range(0, len(pts), 512):  # (512, L) at a time
        p = pts[s : s + 512, None]
        t = np.clip(((p - a) * ab).sum(-1) / denom, 0.0, 1.0)
        d = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)
        best[s : s + 512] = d.min(1)
    return best.reshape(np.shape(points)[:-1])


def near_lanes(points: np.ndarray, mid: np.ndarray, vec: np.ndarray, radius: float) -> np.ndarray:
    """Whether each point (..., 2) lies within ``radius`` of a lane piece: the same test as
    ``distance_to_lanes(...) <= radius``, without measuring every pair. A piece within
    ``radius`` of a point has its midpoint within ``radius`` + its half length, so a k-d
    tree of the midpoints finds the only pairs worth measuring (at the tiny preset's
    scenes a few of the lane pieces per point instead of all)."""
    shape = np.shape(points)[:-1]
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    near = np.zeros(len(pts), bool)
    if len(mid) == 0 or len(pts) == 0:
        return near.reshape(shape)
    mid, ab = np.asarray(mid, np.float64), np.asarray(vec, np.float64)
    # (and a micrometre for the rounding of the tree's distances)
    reach = radius + 0.5 * float(np.sqrt((ab * ab).sum(-1)).max()) + 1e-6
    pairs = cKDTree(mid).sparse_distance_matrix(cKDTree(pts), reach, output_type="ndarray")
    lane, pt = pairs["i"], pairs["j"]
    a = mid[lane] - 0.5 * ab[lane]
    denom = np.maximum((ab[lane] * ab[lane]).sum(-1), 1e-12)
    t = np.clip(((pts[pt] - a) * ab[lane]).sum(-1) / denom, 0.0, 1.0)
    d = np.linalg.norm(pts[pt] - (a + t[:, None] * ab[lane]), axis=-1)
    near[pt[d <= radius]] = True
    return near.reshape(shape)


def offroad(
    forecasts: np.ndarray,
    mid: np.ndarray,
    vec: np.ndarray,
    judged_radius: float,
    threshold: float = OFFROAD_DISTANCE,
) -> tuple[np.ndarray, np.ndarray]:
    """Per point of forecasts (..., T, 2): (off-road flag, judged flag). A point is judged
    where the map is known: within ``judged_radius`` of the origin (the lane crop radius
    less ``threshold``); beyond it no lane is known and the point is not counted."""
    judged = np.linalg.norm(forecasts, axis=-1) <= judged_radius
    off = ~near_lanes(forecasts, mid, vec, threshold)
    return off & judged, judged


def backwards(
    forecasts: np.ndarray,
    current: np.ndarray,
    heading: np.ndarray,
    speed: np.ndarray,
    min_speed: float = BACKWARDS_MIN_SPEED,
    margin: float = BACKWARDS_MARGIN,
) -> tuple[np.ndarray, np.ndarray]:
    """(backwards flag (N, K), judged flag (N,)): a mode of an agent moving at
    ``min_speed`` or more ends over ``margin`` behind its current position (N, 2) along
    its unit heading (N, 2); forecasts are (N, K, T, 2)."""
    along = ((forecasts[:, :, -1] - current[:, None]) * heading[:, None]).sum(-1)
    judged = speed >= min_speed
    return (along < -margin) & judged[:, None], judged
