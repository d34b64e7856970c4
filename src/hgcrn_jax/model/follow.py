"""Followers stay behind their leaders (``model.follow``): a constraint on the forecast,
with no parameters, applied after the decoder at prediction time.

A decoder rates each agent's modes from learnt features, and nothing in it forbids a
mode that drives through the car ahead: winner-takes-all trains one mode per agent, and
a cruising mode learnt from free roads runs into a slower leader. The constraint is the
car-following rule every driver obeys. Each road user's leader is the nearest road user
ahead of it in its lane now (centre within ``ALIGN_LATERAL`` of the follower's heading
line, heading within ``ALIGN_ANGLE_DEG``). Wherever a mode of the follower is in the
leader's lane (within ``LANE_HALF_WIDTH`` of the leader's path) it is held at least
``FOLLOW_GAP`` behind the leader along the leader's heading, and never behind the
follower's own current position. ``follow`` says what the leader does:

- ``kinematic``: its constant-acceleration path (``decoder.kinematic_path``: the
  acceleration of its last second, held at rest once it stops), the same for every mode;
  it does not depend on the leader's learnt forecast;
- ``world``: its own mode k, for mode k of the follower (the multi-agent track, where
  world k is mode k of every agent), in ``WORLD_PASSES`` passes so that a chain of
  followers settles;
- ``yield``: ``world``, and then in each world the road users give way where two agents'
  paths come within ``YIELD_GAP`` of each other at the same step (``give_way``): crossings
  and merges, which no lane's leader covers;
- ``none``: the decoder's forecast as it is.

A clamped point moves back along the leader's heading only, so a mode that leaves the
lane (an overtake) keeps its points outside it. The probabilities are the decoder's.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from hgcrn_jax.model.decoder import (
    current_state,
    kinematic_path,
    longitudinal_accel,
    to_local,
    to_scene,
)
from hgcrn_jax.model.graph_batch import COORD_SCALE
from hgcrn_jax.scenario import ROAD_USERS, STEP_S

FOLLOWS = ("kinematic", "world", "yield", "none")
FOLLOW_GAP = 6.0  # m centre to centre: a car length (4.6 m) and a 1.4 m margin
LANE_HALF_WIDTH = 1.75  # m: half a 3.5 m lane, either side of the leader's path
ALIGN_LATERAL = 1.0  # m: a leader's centre at most this far from its follower's heading line
ALIGN_ANGLE_DEG = 30.0  # a leader heads within this of its follower
WORLD_PASSES = 3
# m centre to centre at the same step: a conflict to give way at (the multi-agent track's
# collision threshold, 1 m, and a margin)
YIELD_GAP = 1.2
YIELD_RATES = tuple(round(1.0 - 0.05 * i, 2) for i in range(1, 21))  # 0.95 .. 0: slower
YIELD_PASSES = 2


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def find_leaders(pos: jax.Array, head: jax.Array, ok: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Each agent's leader: pos, head (B, A, 2) scenario frame (head unit), ok (B, A) the
    road users observed now -> (the slot of its leader (B, A), whether it has one (B, A)).
    The leader is the nearest agent ahead whose centre lies within ``ALIGN_LATERAL`` of
    the agent's heading line and which heads within ``ALIGN_ANGLE_DEG`` of it."""
    rel = pos[:, None, :, :] - pos[:, :, None, :]  # (B, i, j, 2): j relative to i
    hi = head[:, :, None, :]
    ahead = jnp.sum(rel * hi, -1)  # (B, i, j)
    lateral = jnp.abs(_cross(hi, rel))
    aligned = jnp.sum(hi * head[:, None, :, :], -1) >= math.cos(math.radians(ALIGN_ANGLE_DEG))
    A = pos.shape[1]
    other = ~jnp.eye(A, dtype=bool)[None]
    cand = ok[:, :, None] & ok[:, None, :] & other & aligned & (ahead > 0)
    cand = cand & (lateral <= ALIGN_LATERAL)
    dist = jnp.where(cand, ahead, jnp.inf)
    return jnp.argmin(dist, -1), jnp.any(cand, -1)


def kinematic_paths(batch: dict[str, jax.Array], num_future: int) -> jax.Array:
    """(B, A, F, 2) metres, scenario frame: each agent's constant-acceleration path from
    its current state, as the kinematic decoder's prior (``decoder.kinematic_path``)."""
    state = jnp.asarray(batch["agent_state"][:, -1], jnp.float32)  # (B, A, 6)
    B, P, A = batch["agent_valid"].shape
    disp = jnp.asarray(batch["agent_disp"], jnp.float32)  # (B, P, A, TAU, 2)
    dval = jnp.asarray(batch["agent_disp_valid"], jnp.float32)[..., None]
    disp = jnp.concatenate([disp, dval], -1).reshape(B, P, A, -1)
    disp = jnp.swapaxes(disp, 0, 1).reshape(P, B * A, -1)  # (P, N, TAU * 3)
    flat = state.reshape(B * A, 6).at[:, :2].multiply(COORD_SCALE)
    pos, head, vel = current_state(flat)
    t = STEP_S * jnp.arange(1, num_future + 1, dtype=jnp.float32)
    accel = longitudinal_accel(disp, head)
    path = kinematic_path(to_local(vel, head), accel, t)  # (N, F, 2) agent frame
    return (to_scene(path, head) + pos[:, None]).reshape(B, A, num_future, 2)


def clamp_behind(
    traj: jax.Array, start: jax.Array, lead_path: jax.Array, lead_head: jax.Array
) -> jax.Array:
    """traj (..., K, F, 2) a follower's modes, start (..., 2) where it is now, lead_path
    (..., K or 1, F, 2) where its leader is at each step and lead_head (..., 2) the
    leader's unit heading -> traj with every point in the leader's lane held at least
    ``FOLLOW_GAP`` behind it along lead_head, and not behind ``start``."""
    h = lead_head[..., None, None, :]  # (..., 1, 1, 2)
    rel = traj - lead_path
    s = jnp.sum(rel * h, -1)  # (..., K, F) ahead of the leader (< 0: behind)
    in_lane = jnp.abs(_cross(h, rel)) <= LANE_HALF_WIDTH
    standing = jnp.sum((start[..., None, None, :] - lead_path) * h, -1)
    limit = jnp.maximum(-FOLLOW_GAP, standing)
    excess = jnp.where(in_lane, jnp.maximum(s - limit, 0.0), 0.0)
    return traj - excess[..., None] * h


def retime(traj: jax.Array, start: jax.Array, rates: jax.Array) -> jax.Array:
    """traj (..., F, 2) a path from ``start`` (..., 2), rates (R,) -> (..., R, F, 2): the
    same path driven at each rate x its own pace (0: standing at the start), linear
    between the steps."""
    F = traj.shape[-2]
    path = jnp.concatenate([start[..., None, :], traj], -2)  # (..., F + 1, 2); 0: now
    s = rates[:, None] * jnp.arange(1, F + 1, dtype=traj.dtype)  # (R, F) steps along it
    lo = jnp.floor(s).astype(jnp.int32)
    w = (s - lo)[..., None]
    hi = jnp.minimum(lo + 1, F)
    return path[..., lo, :] * (1 - w) + path[..., hi, :] * w


def give_way(traj: jax.Array, pos: jax.Array, road: jax.Array, ok: jax.Array) -> jax.Array:
    """traj (B, A, K, F, 2) where mode k of every agent is world k, pos (B, A, 2) where
    each is now, road (B, A) the road users, ok (B, A) the agents observed now -> traj
    with, in each world, every road user that conflicts with another agent (their
    centres within ``YIELD_GAP`` at a step) and has it more squarely ahead at the step
    of closest approach (or the other is no road user: a pedestrian does not give way)
    slowed along its own path: the fastest of ``YIELD_RATES`` clear of the nearest
    agent it gives way to, the one that keeps farthest from it where none is clear."""
    x = jnp.swapaxes(traj, 1, 2)  # (B, K, A, F, 2)
    B, K, A, F, _ = x.shape
    d2 = jnp.sum((x[:, :, :, None] - x[:, :, None]) ** 2, -1)  # (B, K, i, j, F)
    both = ok[:, None, :, None] & ok[:, None, None, :] & ~jnp.eye(A, dtype=bool)
    t = jnp.argmin(d2, -1)  # (B, K, i, j) the step of closest approach
    conflict = both & (jnp.min(d2, -1) < YIELD_GAP**2)
    prev = jnp.concatenate([jnp.broadcast_to(pos[:, None, :, None], (B, K, A, 1, 2)), x], 3)
    motion = x - prev[..., :-1, :]  # (B, K, A, F, 2) each step's motion
    at = lambda v: jnp.take_along_axis(v[:, :, :, None], t[..., None, None], 4)[..., 0, :]  # noqa: E731
    here, there = at(x), jnp.swapaxes(at(x), 2, 3)  # (B, K, i, j, 2) i's, j's point at t
    head = at(motion)
    unit = lambda v: v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), 1e-6)  # noqa: E731
    cos = jnp.sum(unit(head) * unit(there - here), -1)  # (B, K, i, j): j ahead of i
    cos_t = jnp.swapaxes(cos, 2, 3)
    first = jnp.arange(A)[:, None] > jnp.arange(A)[None, :]  # ties: the later slot
    squarely = (cos > cos_t) | ((cos == cos_t) & first)
    gives = conflict & road[:, None, :, None] & (~road[:, None, None, :] | squarely)
    near = jnp.argmin(jnp.where(gives, jnp.min(d2, -1), jnp.inf), -1)  # (B, K, i)
    must = jnp.any(gives, -1)
    other = jnp.take_along_axis(x, near[..., None, None], 2)  # (B, K, A, F, 2)
    rates = jnp.asarray(YIELD_RATES, x.dtype)
    start = jnp.broadcast_to(pos[:, None], (B, K, A, 2))
    slow = retime(x, start, rates)  # (B, K, A, R, F, 2)
    gap2 = jnp.min(jnp.sum((slow - other[:, :, :, None]) ** 2, -1), -1)  # (B, K, A, R)
    clear = gap2 >= YIELD_GAP**2
    key = jnp.where(clear, 2.0 + rates, gap2 / (gap2 + 1.0))  # clear and fastest first
    pick = jnp.take_along_axis(slow, jnp.argmax(key, -1)[..., None, None, None], 3)[:, :, :, 0]
    return jnp.swapaxes(jnp.where(must[..., None, None], pick, x), 1, 2)


def follow(traj: jax.Array, batch: dict[str, jax.Array], how: str) -> jax.Array:
    """The forecast (B, A, K, F, 2) of a packed batch's agent slots, each road user's
    modes held behind its leader (``how``: one of ``FOLLOWS``)."""
    if how == "none":
        return traj
    if how not in FOLLOWS:
        raise ValueError(f"model.follow={how!r}: one of {', '.join(FOLLOWS)}")
    state = jnp.asarray(batch["agent_state"][:, -1], jnp.float32)  # (B, A, 6)
    pos = state[..., :2]
    hn = jnp.linalg.norm(state[..., 4:6], axis=-1, keepdims=True)
    head = state[..., 4:6] / jnp.maximum(hn, 1e-6)
    road = jnp.isin(batch["agent_type"], jnp.asarray(ROAD_USERS))
    seen = jnp.asarray(batch["agent_valid"][:, -1]) & jnp.asarray(batch["agent_mask"])
    ok = seen & road & (hn[..., 0] > 1e-6)
    lead, has = find_leaders(pos, head, ok)  # (B, A)

    def of_leader(x: jax.Array) -> jax.Array:  # (B, A, ...) -> the leader's (B, A, ...)
        idx = lead.reshape(lead.shape + (1,) * (x.ndim - 2))
        return jnp.take_along_axis(x, idx, axis=1)

    lead_head = of_leader(head)
    keep = has[..., None, None, None]
    if how == "kinematic":
        path = of_leader(kinematic_paths(batch, traj.shape[-2]))[:, :, None]  # (B, A, 1, F, 2)
        return jnp.where(keep, clamp_behind(traj, pos, path, lead_head), traj)
    for _ in range(WORLD_PASSES):  # world k: behind the leader's own mode k
        traj = jnp.where(keep, clamp_behind(traj, pos, of_leader(traj), lead_head), traj)
    if how == "yield":
        for _ in range(YIELD_PASSES):
            traj = give_way(traj, pos, road, seen)
    return traj
