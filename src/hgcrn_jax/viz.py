"""Figures like the paper's: lanes, agents' histories, the focal agent's future and its K
forecasts with goal markers sized by confidence."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hgcrn_jax.fsutil import atomic_path  # noqa: E402
from hgcrn_jax.scenario import LaneMap, Scenario  # noqa: E402

FIG_INCHES = 8.0
DPI = 100  # 800 x 800 pixels


def plot_scenario(
    scen: Scenario,
    lmap: LaneMap,
    forecasts: np.ndarray,
    probs: np.ndarray,
    path: str | Path,
    title_metrics: dict[str, float] | None = None,
    view_radius: float = 60.0,
) -> Path:
    """forecasts (K, T, 2) and probs (K,) of the focal agent, in city coordinates."""
    fig, ax = plt.subplots(figsize=(FIG_INCHES, FIG_INCHES), dpi=DPI)
    for seg in lmap.lane_segments.values():
        for b in (x for x in (seg.left_boundary, seg.right_boundary) if x is not None):
            ax.plot(b[:, 0], b[:, 1], color="0.75", lw=0.8, zorder=1)
        ax.plot(seg.centerline[:, 0], seg.centerline[:, 1], color="0.85", lw=0.6, ls="--", zorder=1)
    for c in lmap.pedestrian_crossings.values():
        ax.fill(*np.concatenate([c.edge1, c.edge2[::-1]])[:, :2].T, color="0.93", zorder=0)
    obs = scen.num_observed
    f = scen.focal_index
    for i in range(scen.num_tracks):
        v = scen.valid[i, :obs]
        if i == f or not v.any():
            continue
        p = scen.positions[i, :obs][v]
        ax.plot(p[:, 0], p[:, 1], color="tab:blue", lw=1.0, alpha=0.6, zorder=2)
        ax.scatter(p[-1, 0], p[-1, 1], s=8, color="tab:blue", alpha=0.6, zorder=2)
    hist = scen.positions[f, :obs][scen.valid[f, :obs]]
    fut = scen.positions[f, obs:][scen.valid[f, obs:]]
    ax.plot(hist[:, 0], hist[:, 1], color="tab:orange", lw=2.0, zorder=4, label="focal history")
    if len(fut):
        ax.plot(fut[:, 0], fut[:, 1], color="tab:green", lw=2.0, zorder=4, label="ground truth")
        ax.scatter(fut[-1, 0], fut[-1, 1], color="tab:green", s=40, zorder=5)
    p = np.asarray(probs, float)
    p = p / p.sum()
    for k in np.argsort(p):
        ax.plot(
            forecasts[k, :, 0], forecasts[k, :, 1], color="tab:red", lw=1.2, alpha=0.8, zorder=3
        )
        ax.scatter(
            forecasts[k, -1, 0],
            forecasts[k, -1, 1],
            marker="*",
            color="tab:red",
            s=40 + 400 * p[k],
            edgecolors="k",
            linewidths=0.5,
            zorder=6,
        )
    ax.plot([], [], color="tab:red", label="forecasts (star size: confidence)")
    center = hist[-1]
    ax.set_xlim(center[0] - view_radius, center[0] + view_radius)
    ax.set_ylim(center[1] - view_radius, center[1] + view_radius)
    ax.set_aspect("equal")
    ax.legend(loc="lower left", fontsize=8)
    title = f"{scen.scenario_id} ({scen.city})"
    if title_metrics:
        title += "\n" + "  ".join(f"{k} {v:.2f}" for k, v in title_metrics.items())
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path, dpi=DPI)


def save_figure(fig, path: str | Path, dpi: float | None = None) -> Path:
    """Write ``fig`` as PNG atomically (nothing half-written on failure) and close it."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    return path
