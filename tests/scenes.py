"""Hand-made and random scenes for graph and model tests."""

from __future__ import annotations

import numpy as np

from hgcrn_jax.anchor import INTERSECTION_FEATURE
from hgcrn_jax.scenario import OBJECT_TYPES, STEP_S, LaneMap, LaneSegment, Scenario
from hgcrn_jax.schema import LANE_FEAT_DIM


def lane(lid, pts, succ=(), pred=(), left=None, right=None, inter=False, ltype="VEHICLE"):
    c = np.concatenate([np.asarray(pts, float), np.zeros((len(pts), 1))], 1)
    return LaneSegment(
        lid,
        c,
        c + [0, 1.75, 0],
        c - [0, 1.75, 0],
        tuple(pred),
        tuple(succ),
        left,
        right,
        inter,
        ltype,
    )


def straight_road() -> LaneMap:
    """East-bound lanes 1 -> 2 (with 3 to their left, also east-bound, 3 -> 2), a west-bound
    lane 9 across the centre line, and an intersection lane 5 after lane 2."""
    lanes = [
        lane(1, [[-60, 0], [0, 0]], succ=(2,), left=3),
        lane(2, [[0, 0], [40, 0]], succ=(5,), pred=(1, 3)),
        lane(3, [[-60, 3.5], [0, 3.5]], succ=(2,), right=1, left=9),
        lane(9, [[60, 7.0], [-60, 7.0]], left=3),
        lane(5, [[40, 0], [50, 5], [52, 15]], pred=(2,), inter=True),
    ]
    return LaneMap({seg.id: seg for seg in lanes})


def scenario(
    positions: np.ndarray,
    headings: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    types: tuple[str, ...] | None = None,
    num_observed: int = 50,
) -> Scenario:
    n, T, _ = positions.shape
    if headings is None:
        d = np.diff(positions, axis=1, append=positions[:, -1:] * 2 - positions[:, -2:-1])
        headings = np.arctan2(d[..., 1], d[..., 0])
    if valid is None:
        valid = np.ones((n, T), bool)
    vel = np.gradient(positions, 0.1, axis=1)
    cats = np.full(n, 2, np.int64)
    cats[0] = 3
    return Scenario(
        scenario_id="test-scene",
        city="test",
        track_ids=tuple(str(i) for i in range(n)),
        object_types=types or ("vehicle",) * n,
        categories=cats,
        positions=positions.astype(float),
        headings=headings.astype(float),
        velocities=vel,
        valid=valid,
        focal_index=0,
        av_index=n - 1,
        num_observed=num_observed,
    )


def moving_agents(starts, speeds, heading=0.0, T=110) -> np.ndarray:
    """(N, T, 2) agents moving in a straight line at constant speed."""
    t = np.arange(T) * 0.1
    u = np.array([np.cos(heading), np.sin(heading)])
    return np.stack([np.asarray(s, float) + (v * t)[:, None] * u for s, v in zip(starts, speeds)])


def model_inputs(agents, lanes=(), accel=None, P: int = 2, TAU: int = 5) -> dict[str, np.ndarray]:
    """One scene's model inputs (a batch of one) from agents (x, y, heading (rad), speed,
    type), each at a steady speed over its history (or changing it at ``accel[a]`` m/s^2
    between the last two snapshots), and lanes (x, y, is_intersection); a padded slot
    after the agents and after the lanes."""
    A, L = len(agents) + 1, len(lanes) + 1
    state = np.zeros((1, P, A, 6), np.float32)
    disp = np.zeros((1, P, A, TAU, 2), np.float32)
    kind = np.zeros((1, A), np.int8)
    for a, (x, y, yaw, v, typ) in enumerate(agents):
        h = np.array([np.cos(yaw), np.sin(yaw)])
        dv = (accel or {}).get(a, 0.0) * TAU * STEP_S
        state[0, :, a] = [x, y, *(v * h), *h]
        disp[0, :, a] = v * STEP_S * h
        disp[0, -2, a] = (v - dv) * STEP_S * h  # the snapshot before, dv slower
        kind[0, a] = OBJECT_TYPES.index(typ)
    mask = np.arange(A) < len(agents)
    feat = np.zeros((1, L, LANE_FEAT_DIM), np.float32)
    coord = np.zeros((1, L, 2), np.float32)
    for i, (x, y, inter) in enumerate(lanes):
        coord[0, i] = x, y
        feat[0, i, INTERSECTION_FEATURE] = float(inter)
    return {
        "agent_state": state,
        "agent_disp": disp,
        "agent_disp_valid": np.broadcast_to(mask[None, None, :, None], (1, P, A, TAU)).copy(),
        "agent_valid": np.broadcast_to(mask[None, None], (1, P, A)).copy(),
        "agent_mask": mask[None],
        "agent_type": kind,
        "lane_coord": coord,
        "lane_feat": feat,
        "lane_mask": (np.arange(L) < len(lanes))[None],
    }
