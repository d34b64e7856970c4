"""Cut simulated tracks into AV2-style scenarios (11 s windows) with cropped maps.

Per window of ``T`` steps, focal agents are fully observed moving vehicles, picked in a
seeded random order and kept at least ``focal_separation`` apart so scenarios of one window
don't repeat each other. Each scenario gets an ``AV`` (the nearest other fully observed
car) and every agent seen within ``agent_radius`` of the focal agent. Track categories
follow AV2: 3 focal; 2 scored (fully observed, dynamic, within ``scored_radius`` of the
focal agent at the last observed step); 1 unscored (fully observed otherwise, the AV
included); 0 fragment (not observed at every step).
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from hgcrn_jax.scenario import (
    FOCAL_TRACK,
    SCORED_TRACK,
    TRACK_FRAGMENT,
    UNSCORED_TRACK,
    LaneMap,
    Scenario,
)
from hgcrn_jax.sim.network import SumoNetwork
from hgcrn_jax.sim.traffic import AGENT_CLASSES, STEP, VEHICLE_CLASSES, Tracks

NAMESPACE = uuid.UUID("6c1f2d1e-3b7a-4f59-9d0e-2a5b8c7e4f10")


@dataclass(frozen=True)
class WindowConfig:
    num_steps: int = 110
    num_observed: int = 50
    warmup_s: float = 120.0
    max_focal_per_window: int = 16
    focal_separation: float = 60.0
    min_focal_path: float = 10.0  # metres travelled in the window
    agent_radius: float = 150.0
    scored_radius: float = 50.0
    av_radius: float = 60.0
    map_radius: float = 80.0
    map_path_margin: float = 25.0


@dataclass(frozen=True)
class SimScenario:
    scenario: Scenario
    lane_map: LaneMap
    source: dict  # network, seed, window start, SUMO ids of focal and AV


@dataclass(frozen=True)
class Window:
    """The agents present in one window of T steps, dense over time."""

    t0: int  # first simulation step
    agents: np.ndarray  # (n,) indices into Tracks.ids
    xy: np.ndarray  # (n, T, 2)
    heading: np.ndarray  # (n, T)
    speed: np.ndarray  # (n, T)
    valid: np.ndarray  # (n, T)


@dataclass(frozen=True)
class RunInfo:
    """Where a simulation's scenarios come from."""

    city: str
    network: str
    seed: int
    map_id: int = 0


def dense_window(tracks: Tracks, t0: int, T: int) -> Window:
    lo, hi = np.searchsorted(tracks.step, [t0, t0 + T])
    agents = np.unique(tracks.agent[lo:hi])
    col = np.searchsorted(agents, tracks.agent[lo:hi])
    tt = tracks.step[lo:hi] - t0
    n = len(agents)
    xy = np.zeros((n, T, 2))
    hd = np.zeros((n, T))
    sp = np.zeros((n, T))
    valid = np.zeros((n, T), bool)
    xy[col, tt] = tracks.xy[lo:hi]
    hd[col, tt] = tracks.heading[lo:hi]
    sp[col, tt] = tracks.speed[lo:hi]
    valid[col, tt] = True
    return Window(t0, agents, xy, hd, sp, valid)


def window_scenarios(
    tracks: Tracks, net: SumoNetwork, run: RunInfo, cfg: WindowConfig = WindowConfig()
) -> Iterator[SimScenario]:
    """Yield the scenarios of one simulation, window by window, deterministically."""
    T, obs = cfg.num_steps, cfg.num_observed
    rng = np.random.default_rng(run.seed)
    first = int(round(cfg.warmup_s / STEP))
    last = int(tracks.step.max()) + 1 if len(tracks.step) else 0
    kinds = np.array(tracks.kinds)
    for t0 in range(first, last - T + 1, T):
        win = dense_window(tracks, t0, T)
        xy, valid = win.xy, win.valid
        full = valid.all(1)
        kind = kinds[win.agents]
        path = np.linalg.norm(np.diff(xy, axis=1), axis=2).sum(1)
        cand = np.nonzero(full & np.isin(kind, VEHICLE_CLASSES) & (path >= cfg.min_focal_path))[0]
        cand = cand[rng.permutation(len(cand))]
        chosen: list[np.ndarray] = []
        for f in cand:
            if len(chosen) >= cfg.max_focal_per_window:
                break
            here = xy[f, obs - 1]
            if any(np.linalg.norm(here - c) < cfg.focal_separation for c in chosen):
                continue
            dist_now = np.linalg.norm(xy[:, obs - 1] - here, axis=1)
            av_ok = full & (kind == "car") & (dist_now < cfg.av_radius)
            av_ok[f] = False
            if not av_ok.any():
                continue
            av = int(np.argmin(np.where(av_ok, dist_now, np.inf)))
            d_any = np.where(valid, np.linalg.norm(xy - here, axis=2), np.inf).min(1)
            members = np.nonzero(d_any < cfg.agent_radius)[0]
            members = np.concatenate([[f], members[members != f]])
            chosen.append(here)
            yield _make(tracks, net, win, members, av, dist_now, run, cfg)


def _make(
    tracks: Tracks,
    net: SumoNetwork,
    win: Window,
    members: np.ndarray,
    av: int,
    dist_now: np.ndarray,
    run: RunInfo,
    cfg: WindowConfig,
) -> SimScenario:
    """One scenario: ``members`` are window rows, the focal agent first; ``av`` a row."""
    f, t0 = int(members[0]), win.t0
    kinds = [tracks.kinds[win.agents[m]] for m in members]
    full = win.valid[members].all(1)
    cats = np.where(full, UNSCORED_TRACK, TRACK_FRAGMENT).astype(np.int64)
    scored = full & (dist_now[members] < cfg.scored_radius)
    cats[scored] = SCORED_TRACK
    cats[0] = FOCAL_TRACK
    av_pos = int(np.nonzero(members == av)[0][0])
    cats[av_pos] = UNSCORED_TRACK
    track_ids = tuple(
        "AV" if i == av_pos else str(100000 + int(win.agents[m])) for i, m in enumerate(members)
    )
    pos = np.round(win.xy[members], 3)
    head = win.heading[members]
    vel = win.speed[members, :, None] * np.stack([np.cos(head), np.sin(head)], -1)
    v = win.valid[members]
    pos[~v] = 0.0
    head = np.where(v, head, 0.0)
    vel[~v] = 0.0
    focal_id = tracks.ids[win.agents[f]]
    sid = str(uuid.uuid5(NAMESPACE, f"{run.network}/{run.seed}/{t0}/{focal_id}"))
    start_ns = int(round(t0 * STEP * 1e9))
    scen = Scenario(
        scenario_id=sid,
        city=run.city,
        track_ids=track_ids,
        object_types=tuple(AGENT_CLASSES[k].av2_type for k in kinds),
        categories=cats,
        positions=pos,
        headings=head,
        velocities=np.round(vel, 3),
        valid=v,
        focal_index=0,
        av_index=av_pos,
        num_observed=cfg.num_observed,
        start_timestamp_ns=start_ns,
        end_timestamp_ns=start_ns + int((cfg.num_steps - 1) * STEP * 1e9),
        map_id=run.map_id,
        slice_id=f"{run.network}-seed{run.seed}",
    )
    focal_xy = win.xy[f]
    lmap = net.crop(
        focal_xy[cfg.num_observed - 1],
        cfg.map_radius,
        extra=focal_xy,
        extra_radius=cfg.map_path_margin,
    )
    src = {
        "network": run.network,
        "seed": run.seed,
        "window_start_s": round(t0 * STEP, 1),
        "focal_sumo_id": focal_id,
        "av_sumo_id": tracks.ids[win.agents[av]],
    }
    return SimScenario(scen, lmap, src)
