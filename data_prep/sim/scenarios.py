"""Cut simulated tracks into AV2-style scenarios (11 s windows) with cropped maps.

Focal agents are mined the way AV2 mines them (Wilson et al. 2021, sec. 3.3.2: tracks
are scored on "object category, kinematics, map complexity, social context", selecting
"sharp turns or significant (de)accelerations", "paths through intersections and
lane-changes", "dense regions" and "non-vehicle object classes"): every fully observed
moving candidate of a window gets an interest score (``interest``), and focal agents are
taken best first, at least ``focal_separation`` apart so that scenarios of one window
don't repeat each other. Each scenario gets an ``AV`` (the nearest other fully observed
car), every agent seen within ``agent_radius`` of the focal agent, and the parked cars and
static objects there (``roadside``). Track categories follow AV2: 3 focal; 2 scored (fully
observed, dynamic, within ``scored_radius`` of the AV at the last observed step, as AV2
scores "fully observed tracks within 30 m of the ego-vehicle"); 1 unscored (fully observed
otherwise, the AV included); 0 fragment (not observed at every step).
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from data_prep.sim import roadside
from data_prep.sim.network import SumoNetwork
from data_prep.sim.traffic import AGENT_CLASSES, STEP, VEHICLE_CLASSES, Tracks
from hgcrn_jax.scenario import (
    DYNAMIC_OBJECT_TYPES,
    FOCAL_TRACK,
    SCORED_TRACK,
    TRACK_FRAGMENT,
    UNSCORED_TRACK,
    LaneMap,
    Scenario,
)

NAMESPACE = uuid.UUID("6c1f2d1e-3b7a-4f59-9d0e-2a5b8c7e4f10")


@dataclass(frozen=True)
class WindowConfig:
    num_steps: int = 110
    num_observed: int = 50
    warmup_s: float = 120.0
    max_focal_per_window: int = 24
    focal_separation: float = 60.0
    min_focal_path: float = 10.0  # metres travelled in the window (5 for non-vehicles)
    agent_radius: float = 150.0
    scored_radius: float = 30.0  # of the AV, as AV2
    av_radius: float = 60.0
    # the map is cropped around the focal agent's observed history only (never its
    # future): ``map_radius`` of every observed position. It covers the largest lane
    # radius of any preset plus the crop index's point spacing (tests check it).
    map_radius: float = 160.0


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
    lane: np.ndarray  # (n, T) index into Tracks.lane_names, -1 where not on a lane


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
    lane = np.full((n, T), -1, np.int64)
    xy[col, tt] = tracks.xy[lo:hi]
    hd[col, tt] = tracks.heading[lo:hi]
    sp[col, tt] = tracks.speed[lo:hi]
    valid[col, tt] = True
    if tracks.lane is not None:
        lane[col, tt] = tracks.lane[lo:hi]
    return Window(t0, agents, xy, hd, sp, valid, lane)


NON_VEHICLE_BONUS = 0.6  # AV2 "selects for non-vehicle object classes"
NON_VEHICLE_SHARE = 0.1  # AV2's focal agents: 88.6% vehicles, buses 3.4% (a third-party
# count over its val split); pedestrians and cyclists make most of the rest
FOCAL_KINDS = (*VEHICLE_CLASSES, "bicycle", "pedestrian")


def interest(win: Window, junction: np.ndarray, edge: np.ndarray, kind: np.ndarray, obs: int):
    """AV2-style interest of every agent of a window, (n,), and its parts (dict of (n,)):
    turn (heading change over the window, full at 60 degrees), kinematics (speed range,
    full at 8 m/s), junction (passes through a junction lane), lane change (changes lane
    within a road), social (others within 30 m now, full at 10), and a bonus for
    non-vehicle classes. ``junction``/``edge``: per lane name, is it a junction lane, and
    the id of its road."""
    head = np.unwrap(np.where(win.valid, win.heading, 0.0), axis=1)
    turn = np.minimum(np.abs(head[:, -1] - head[:, 0]) / (np.pi / 3), 1.0)
    kin = np.minimum((win.speed.max(1) - win.speed.min(1)) / 8.0, 1.0)
    on = win.lane >= 0
    code = np.where(on, win.lane, 0)
    through = (on & junction[code]).any(1).astype(float)
    same_road = on[:, 1:] & on[:, :-1] & (edge[code[:, 1:]] == edge[code[:, :-1]])
    change = (same_road & (code[:, 1:] != code[:, :-1]) & ~junction[code[:, 1:]]).any(1)
    now = win.xy[:, obs - 1]
    near = (np.linalg.norm(now[:, None] - now[None], axis=-1) < 30.0) & win.valid[:, obs - 1]
    social = np.minimum((near.sum(1) - 1) / 10.0, 1.0)
    bonus = np.where(np.isin(kind, ("pedestrian", "bicycle")), NON_VEHICLE_BONUS, 0.0)
    parts = {
        "turn": turn,
        "kinematic": kin,
        "junction": through,
        "lane_change": change.astype(float),
        "social": social,
        "class": bonus,
    }
    return sum(parts.values()), parts


def window_scenarios(
    tracks: Tracks, net: SumoNetwork, run: RunInfo, cfg: WindowConfig = WindowConfig()
) -> Iterator[SimScenario]:
    """Yield the scenarios of one simulation, window by window, deterministically."""
    T, obs = cfg.num_steps, cfg.num_observed
    rng = np.random.default_rng(run.seed)
    first = int(round(cfg.warmup_s / STEP))
    last = int(tracks.step.max()) + 1 if len(tracks.step) else 0
    kinds = np.array(tracks.kinds)
    names = tracks.lane_names or [""]
    junction = np.array([n.startswith(":") for n in names])
    edge = np.array([n.rsplit("_", 1)[0] for n in names])
    side = roadside.place(net, run.seed)
    for t0 in range(first, last - T + 1, T):
        win = dense_window(tracks, t0, T)
        xy, valid = win.xy, win.valid
        full = valid.all(1)
        kind = kinds[win.agents]
        path = np.linalg.norm(np.diff(xy, axis=1), axis=2).sum(1)
        min_path = np.where(np.isin(kind, VEHICLE_CLASSES), cfg.min_focal_path, 5.0)
        ok = full & np.isin(kind, FOCAL_KINDS) & (path >= min_path)
        score, parts = interest(win, junction, edge, kind, obs)
        score = score + rng.uniform(0.0, 0.5, len(score))  # variety among equals
        vehicle = np.isin(kind, VEHICLE_CLASSES)
        order = np.argsort(-score, kind="stable")
        # vehicles first, best first; then non-vehicle focal agents (pedestrians,
        # cyclists) at about AV2's share of them (~10% of focal agents)
        cand = [f for f in order if ok[f] and vehicle[f]]
        # pedestrians before cyclists: AV2's focal agents hold five times more of them
        others = [f for f in order if ok[f] and kind[f] == "pedestrian"]
        others += [f for f in order if ok[f] and kind[f] == "bicycle"]
        chosen: list[np.ndarray] = []
        picked: list[tuple[int, int]] = []  # (focal row, AV row)
        for group, limit in ((cand, cfg.max_focal_per_window), (others, None)):
            if limit is None:
                limit = len(picked) + rng.binomial(len(picked), NON_VEHICLE_SHARE)
            for f in group:
                if len(picked) >= limit:
                    break
                here = xy[f, obs - 1]
                if any(np.linalg.norm(here - c) < cfg.focal_separation for c in chosen):
                    continue
                dist_now = np.linalg.norm(xy[:, obs - 1] - here, axis=1)
                av_ok = full & (kind == "car") & (dist_now < cfg.av_radius)
                av_ok[f] = False
                if not av_ok.any():
                    continue
                chosen.append(here)
                picked.append((int(f), int(np.argmin(np.where(av_ok, dist_now, np.inf)))))
        for f, av in picked:
            here = xy[f, obs - 1]
            d_any = np.where(valid, np.linalg.norm(xy - here, axis=2), np.inf).min(1)
            members = np.nonzero(d_any < cfg.agent_radius)[0]
            members = np.concatenate([[f], members[members != f]])
            tags = {k: round(float(v[f]), 3) for k, v in parts.items()}
            yield _make(tracks, net, win, members, av, side, run, cfg, tags)


def _make(
    tracks: Tracks,
    net: SumoNetwork,
    win: Window,
    members: np.ndarray,
    av: int,
    side: roadside.Roadside,
    run: RunInfo,
    cfg: WindowConfig,
    tags: dict[str, float],
) -> SimScenario:
    """One scenario: ``members`` are window rows, the focal agent first; ``av`` a row;
    the roadside objects within ``agent_radius`` of the focal agent join as tracks.
    Long: the tracks of a scenario are assembled in the order AV2 lists them."""
    f, t0, T, obs = int(members[0]), win.t0, cfg.num_steps, cfg.num_observed
    here = win.xy[f, obs - 1]
    near = np.nonzero(np.linalg.norm(side.xy - here, axis=1) < cfg.agent_radius)[0]
    still_xy, still_head = roadside.tracks(side, near, T, (run.seed, t0, f))
    types = [AGENT_CLASSES[tracks.kinds[win.agents[m]]].av2_type for m in members]
    types += [side.av2_type[i] for i in near]
    n_sim = len(members)
    pos = np.concatenate([win.xy[members], still_xy]).round(3)
    head = np.concatenate([win.heading[members], still_head])
    speed = np.concatenate([win.speed[members], np.zeros((len(near), T))])
    v = np.concatenate([win.valid[members], np.ones((len(near), T), bool)])
    vel = speed[:, :, None] * np.stack([np.cos(head), np.sin(head)], -1)
    av_pos = int(np.nonzero(members == av)[0][0])
    full = v.all(1)
    dynamic = np.isin(types, DYNAMIC_OBJECT_TYPES)
    near_av = np.linalg.norm(pos[:, obs - 1] - pos[av_pos, obs - 1], axis=1) < cfg.scored_radius
    cats = np.where(full, UNSCORED_TRACK, TRACK_FRAGMENT).astype(np.int64)
    cats[full & dynamic & near_av] = SCORED_TRACK
    cats[0] = FOCAL_TRACK
    cats[av_pos] = UNSCORED_TRACK
    track_ids = tuple(
        "AV" if i == av_pos else str(100000 + int(win.agents[m])) for i, m in enumerate(members)
    ) + tuple(str(900000 + int(i)) for i in near)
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
        object_types=tuple(types),
        categories=cats,
        positions=pos,
        headings=head,
        velocities=np.round(vel, 3),
        valid=v,
        focal_index=0,
        av_index=av_pos,
        num_observed=obs,
        start_timestamp_ns=start_ns,
        end_timestamp_ns=start_ns + int((T - 1) * STEP * 1e9),
        map_id=run.map_id,
        slice_id=f"{run.network}-seed{run.seed}",
    )
    history = win.xy[f, :obs]
    lmap = net.crop(history[-1], cfg.map_radius, extra=history, extra_radius=cfg.map_radius)
    src = {
        "network": run.network,
        "seed": run.seed,
        "window_start_s": round(t0 * STEP, 1),
        "focal_sumo_id": focal_id,
        "focal_kind": tracks.kinds[win.agents[f]],
        "av_sumo_id": tracks.ids[win.agents[av]],
        "simulated_tracks": n_sim,
        "roadside_tracks": len(near),
        "interest": tags,
    }
    return SimScenario(scen, lmap, src)
