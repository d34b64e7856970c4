"""Goal-based decoders (section V-D): goal, regression and score branches (MLPs).

Six are registered (``model.parts``) under the names ``model.decoder`` takes:

- ``paper``: the paper's decoder as written. The goal branch maps H_P^0 to K goals, as
  offsets from the agent's current position along the scenario frame's axes; the
  regression branch completes steps 1..T-1 from an embedding of each goal and H_P^0 (as
  a residual on the straight line from the current position to the goal); the score
  branch rates each trajectory.
- ``anchored``: the same three branches, expressed in each agent's own
  frame (origin at its current position, +x along its current heading) and anchored on
  its constant-velocity extrapolation: a goal is a learned offset from where the agent
  would be at its current velocity, a path a learned residual on the constant-velocity
  path bent to reach that goal. The scenario frame is the focal agent's, so every other
  agent's future otherwise has to be learnt at every heading, and a decoder that does not
  see the current velocity must learn it back from features to extrapolate at all (the
  paper's decoder put the most probable goal at a third of the distance a car would
  actually drive). The branches see the agent's local velocity and heading besides H_P^0.
- ``lanes``: ``anchored`` with each mode's goal anchored on the lane graph instead of
  on the constant-velocity endpoint alone: mode k points, by a softmax over the lane
  nodes of the agent's own scene and the constant-velocity endpoint (one more
  candidate), at where it goes, and the goal head adds an offset to that point. A
  goal placed by regression alone from the agent's embedding has to learn the shape of
  every junction back from features; a pointer can put a mode on the lane the agent
  turns into (the turning agents make half of the anchored decoder's endpoint error,
  ``experiments/error_breakdown.py``). Each candidate's logit starts as its squared
  distance from the constant-velocity endpoint (a learnt width per mode), so an
  untrained pointer sits near that endpoint, pulled towards the lane nodes around it; a
  pair MLP of the agent's embedding, the lane node's and their offset learns the rest.
- ``kinematic`` (the default): ``lanes`` that also reads the agent's acceleration. Its longitudinal
  acceleration over the last second (the mean velocity of the last snapshot's steps
  against the one before, from the observed displacements) is a feature of every
  branch; the constant-acceleration extrapolation (held at rest once a braking agent
  stops, ``kinematic_path``) is one more goal candidate beside the constant-velocity
  endpoint, and the prior path the residuals start from. A decoder that sees only the
  current velocity extrapolates a braking car past its stop point and must learn a
  cruising car's steadiness back from the encoder's features; with the acceleration
  beside the velocity the history's own kinematics can decide both.
- ``worlds``: ``kinematic`` for the multi-agent track (train it with ``train.wta=scene``):
  world k of a scene is mode k of every agent in it, and one score per world comes from
  a scene-level head over the agents' mode-k embeddings (``AnchoredDecoder.world_head``),
  so all the agents of a scene share its K probabilities. Per-agent scores joined by
  index rate a world by the mean of marginals that were never trained to agree.
- ``smooth``: ``anchored`` with the path residual in a Bernstein basis of degree
  ``PATH_DEGREE`` that vanishes at both ends, instead of a free offset per step. A mode
  that winner-takes-all rarely trains then still draws a smooth path (free per-step
  residuals of such modes zigzag); the basis fits the embedded val futures' residuals to
  1.7 cm on average (0.47 m at the 99th percentile of an agent's worst step).
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from hgcrn_jax.anchor import ACCEL_RANGE
from hgcrn_jax.model.graph_batch import COORD_SCALE
from hgcrn_jax.model.layers import MLP
from hgcrn_jax.model.ops import gather
from hgcrn_jax.scenario import STEP_S

PATH_DEGREE = 8


def bernstein_interior(num_future: int, degree: int) -> jnp.ndarray:
    """(F - 1, degree - 1): the Bernstein polynomials b_1..b_{n-1} of degree n at steps
    1..F-1 over s = t / T; each is 0 at s = 0 and s = 1 (the start and the goal)."""
    from math import comb

    s = jnp.arange(1, num_future, dtype=jnp.float32) / num_future
    return jnp.stack(
        [comb(degree, j) * s**j * (1 - s) ** (degree - j) for j in range(1, degree)], -1
    )


def current_state(agent_state: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """From the last snapshot's states (N, 6): position (N, 2) in metres, unit heading
    (N, 2) (+x where unknown) and velocity (N, 2) in m/s, all in the scenario frame."""
    pos = agent_state[:, :2] / COORD_SCALE
    head = agent_state[:, 4:6]
    norm = jnp.linalg.norm(head, axis=-1, keepdims=True)
    head = jnp.where(norm > 1e-6, head / jnp.maximum(norm, 1e-6), jnp.array([1.0, 0.0]))
    return pos, head, agent_state[:, 2:4]


def longitudinal_accel(disp: jax.Array, head: jax.Array) -> jax.Array:
    """(N,) m/s^2 along each agent's current heading (N, 2): the mean velocity over the
    last snapshot's steps against the snapshot's before, from ``disp`` (P, N, TAU * 3),
    each step's displacement in metres and its validity (``graph_batch``). 0 where a
    step of the two is unobserved, clipped to ``ACCEL_RANGE``."""
    P, N = disp.shape[:2]
    d = disp.reshape(P, N, -1, 3)[-2:]  # (2, N, TAU, 3)
    tau = d.shape[2]
    if P < 2:
        return jnp.zeros((N,), disp.dtype)
    vel = jnp.sum(d[..., :2], axis=2) / (tau * STEP_S)  # (2, N, 2) m/s
    ok = jnp.all(d[..., 2] > 0, axis=(0, 2))  # (N,)
    acc = jnp.sum((vel[1] - vel[0]) * head, -1) / (tau * STEP_S)
    return jnp.where(ok, jnp.clip(acc, *ACCEL_RANGE), 0.0)


def kinematic_path(v_loc: jax.Array, accel: jax.Array, t: jax.Array) -> jax.Array:
    """(N, F, 2) metres in each agent's frame: the longitudinal speed v_loc[:, 0] changed at
    ``accel`` (N,) m/s^2 and held at rest once it reaches 0 (a braking car stops, it does
    not reverse), the lateral speed held; at ``t`` (F,) seconds. An agent moving backwards
    keeps its velocity."""
    v = v_loc[:, :1]  # (N, 1)
    a = jnp.where(v > 0, accel[:, None], 0.0)
    t_stop = jnp.where(a < 0, v / jnp.maximum(-a, 1e-6), jnp.inf)
    tt = jnp.minimum(t[None, :], t_stop)  # (N, F)
    s = v * tt + 0.5 * a * tt**2
    return jnp.stack([s, v_loc[:, 1:] * t[None, :]], -1)


def to_local(v: jax.Array, head: jax.Array) -> jax.Array:
    """Rotate scenario-frame vectors (N, ..., 2) into each agent's frame (heading (N, 2))."""
    c, s = head[:, 0], head[:, 1]
    c = c.reshape(c.shape + (1,) * (v.ndim - 2))
    s = s.reshape(s.shape + (1,) * (v.ndim - 2))
    return jnp.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)


def to_scene(v: jax.Array, head: jax.Array) -> jax.Array:
    """Rotate agent-frame vectors (N, ..., 2) back into the scenario frame (``to_local``'s
    inverse)."""
    c, s = head[:, 0], head[:, 1]
    c = c.reshape(c.shape + (1,) * (v.ndim - 2))
    s = s.reshape(s.shape + (1,) * (v.ndim - 2))
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


class PaperDecoder(nn.Module):
    hidden: int
    num_modes: int
    num_future: int

    @nn.compact
    def __call__(self, h: jax.Array, agent_state: jax.Array) -> tuple[jax.Array, jax.Array]:
        """h (N, d), agent_state (N, 6) of the last snapshot -> trajectories (N, K, F, 2)
        in metres in the scenario frame, scores (N, K)."""
        d, K, F = self.hidden, self.num_modes, self.num_future
        goals = MLP((d, d, K * 2), name="goal_head")(h).reshape(-1, K, 2)  # in 10 m units
        goal_emb = MLP((d,), final_act=True, name="goal_embed")(goals)
        hk = jnp.broadcast_to(h[:, None], (h.shape[0], K, d))
        z = jnp.concatenate([hk, goal_emb], -1)
        body = MLP((d, d, (F - 1) * 2), name="reg_head")(z).reshape(-1, K, F - 1, 2)
        # the regression branch completes the path as a residual on the straight line to the
        # goal: a prior that makes steps 1..T-1 learnable as fast as the goal itself
        ramp = (jnp.arange(1, F, dtype=h.dtype) / F)[None, None, :, None]
        body = body + ramp * goals[:, :, None]
        traj = jnp.concatenate([body, goals[:, :, None]], axis=2)  # (N, K, F, 2)
        traj_emb = MLP((d,), final_act=True, name="traj_embed")(traj.reshape(-1, K, F * 2))
        scores = MLP((d, d, 1), name="score_head")(jnp.concatenate([z, traj_emb], -1))[..., 0]
        pos, _, _ = current_state(agent_state)
        return traj / COORD_SCALE + pos[:, None, None], scores


class Lanes(NamedTuple):
    """The lane nodes a decoder may read: the encoder's final lane states and where the
    nodes are, packed (``batching.pack``), the packed row of each scene's lane slots, and
    how many of its scene's nodes each agent may consider (``model.lane_candidates``)."""

    h: jax.Array  # (N_l, d) lane node states after the last snapshot
    coord: jax.Array  # (N_l, 2) positions in 10 m units, scenario frame
    mask: jax.Array  # (N_l,) real lane nodes
    rows: jax.Array  # (B, L) packed row of each scene's lane slots; N_l where none
    candidates: int = 0  # the C nodes nearest each agent's CV endpoint; 0: all L
    # (N,) the scene of each agent row (B where none); None: rows are the B*A slots
    scene: jax.Array | None = None

    def row_scenes(self, n: int) -> jax.Array:
        """(n,) the scene of each of the decoder's n agent rows."""
        B = self.rows.shape[0]
        return jnp.arange(n) // (n // B) if self.scene is None else self.scene


class LaneAnchor(nn.Module):
    """Each mode's anchor (N, K, 2) in the agent's frame, 10 m units: a softmax-weighted
    mean over the candidates of its scene, its lane nodes (or the ``lanes.candidates``
    nearest its constant-velocity endpoint) and that endpoint. Logits: -|c - cv|^2 /
    (2 w_k^2), w_k a learnt width per mode (10 m at the start), plus a pair MLP of the
    agent, the lane node and their offset (zero at the start); the constant-velocity
    endpoint's own logit is learnt from the agent alone. The pair MLP's (N, C, hidden)
    tensor is the decoder's largest: the restriction bounds it by C instead of L."""

    hidden: int
    num_modes: int

    @nn.compact
    def __call__(self, x, pos, head, cv_end, lanes: Lanes, extra=None) -> jax.Array:
        """x (N, w) agent features, pos (N, 2) metres and head (N, 2) scenario frame,
        cv_end (N, 2) local in 10 m units (and ``extra`` (N, E, 2), more candidates the
        same way, each with a logit learnt from the agent alone) -> anchors (N, K, 2)
        local, 10 m units."""
        d, K = self.hidden, self.num_modes
        B, L = lanes.rows.shape
        N, Nl = x.shape[0], lanes.h.shape[0]
        scene = lanes.row_scenes(N)  # (N,)
        # the packed lane row of each slot of each agent's own scene (N_l: empty slot, or
        # no scene), which reads zeros and False
        rows = jnp.take(lanes.rows, scene, axis=0, mode="fill", fill_value=Nl)  # (N, L)
        lane_xy = gather(lanes.coord, rows) / COORD_SCALE  # (N, L, 2) metres
        keep = gather(lanes.mask, rows)  # (N, L)
        rel = to_local((lane_xy - pos[:, None]) * COORD_SCALE, head)  # (N, L, 2) 10 m
        # per lane node once, then gathered per agent
        lane_term = nn.Dense(d, use_bias=False, name="pair_lane")(lanes.h.astype(x.dtype))
        C = lanes.candidates
        if 0 < C < L:  # the C real nodes nearest each agent's CV endpoint (N, C)
            d2 = jnp.where(keep, jnp.sum((rel - cv_end[:, None]) ** 2, -1), jnp.inf)
            _, idx = jax.lax.top_k(-jax.lax.stop_gradient(d2), C)
            rel = jnp.take_along_axis(rel, idx[..., None], 1)  # (N, C, 2)
            keep = jnp.take_along_axis(keep, idx, 1)
            rows = jnp.take_along_axis(rows, idx, 1)
        lane_term = gather(lane_term, rows)  # (N, C, d), C = L without a restriction
        to_cv = rel - cv_end[:, None]  # (N, C, 2)
        feats = jnp.concatenate([rel, to_cv, jnp.linalg.norm(to_cv, axis=-1, keepdims=True)], -1)
        pair = nn.Dense(d, name="pair_agent")(x)[:, None] + lane_term
        pair = pair + nn.Dense(d, use_bias=False, name="pair_offset")(feats)  # (N, C, d)
        # zero-initialised: the untrained pointer follows the prior alone
        zero = nn.initializers.zeros
        learnt = nn.Dense(K, kernel_init=zero, name="pair_logit")(nn.relu(pair))  # (N, C, K)
        cv_logit = nn.Dense(K, kernel_init=zero, name="cv_logit")(x)  # (N, K)
        log_w = self.param("log_width", nn.initializers.zeros, (K,))  # width 10 m at start
        prior = -jnp.sum(to_cv**2, -1, keepdims=True) / (2 * jnp.exp(2 * log_w))  # (N, C, K)
        logits = jnp.where(keep[..., None], learnt + prior, -1e9)
        own, cand_own = [cv_logit[:, None]], [cv_end[:, None]]
        if extra is not None:
            E = extra.shape[1]
            own.append(nn.Dense(E * K, kernel_init=zero, name="extra_logit")(x).reshape(N, E, K))
            cand_own.append(extra)
        logits = jnp.concatenate([logits, *own], 1)  # (N, C + 1 [+ E], K)
        w = jax.nn.softmax(logits, axis=1)
        cand = jnp.concatenate([rel, *cand_own], 1)  # (N, C + 1 [+ E], 2)
        return jnp.einsum("nlk,nlc->nkc", w, cand)


class AnchoredDecoder(nn.Module):
    hidden: int
    num_modes: int
    num_future: int
    path_degree: int = 0  # 0: a free residual per step; n: a Bernstein basis of degree n
    lane_goals: bool = False  # anchor each mode's goal on the lane graph (``LaneAnchor``)
    kinematic: bool = False  # read the acceleration too (``longitudinal_accel``)
    world_scores: bool = False  # one score per world of each scene (``world_head``)

    @property
    def reads_lanes(self) -> bool:
        """Whether the model must pass the lane nodes (``lanes``) to this decoder."""
        return self.lane_goals

    @property
    def reads_motion(self) -> bool:
        """Whether the model must pass the snapshots' displacements (``disp``)."""
        return self.kinematic

    @nn.compact
    def __call__(
        self,
        h: jax.Array,
        agent_state: jax.Array,
        lanes: Lanes | None = None,
        disp: jax.Array | None = None,
    ) -> tuple[jax.Array, jax.Array]:
        """h (N, d), agent_state (N, 6) of the last snapshot (and with ``lane_goals`` the
        lane nodes; N = B * A, or any agent rows with ``lanes.scene``; with ``kinematic``
        every snapshot's displacements ``disp`` (P, N, TAU * 3)) -> trajectories
        (N, K, F, 2) in metres in the scenario frame, scores (N, K)."""
        d, K, F = self.hidden, self.num_modes, self.num_future
        pos, head, vel = current_state(agent_state)
        v_loc = to_local(vel, head)  # (N, 2) m/s: forward and lateral speed
        t = STEP_S * jnp.arange(1, F + 1, dtype=h.dtype)  # (F,)
        cv = v_loc[:, None, :] * t[None, :, None] * COORD_SCALE  # (N, F, 2) in 10 m units
        kin = [v_loc * COORD_SCALE, head]  # what a local decoder needs
        base = cv  # the path the goal offsets and the residuals start from
        if self.kinematic:
            if disp is None:
                raise ValueError("a kinematic decoder needs the displacements (disp=)")
            accel = longitudinal_accel(disp, head)  # (N,)
            base = kinematic_path(v_loc, accel, t) * COORD_SCALE  # (N, F, 2) 10 m units
            kin += [accel[:, None] * COORD_SCALE, base[:, -1]]
        x = jnp.concatenate([h, *kin], -1)
        xk = jnp.broadcast_to(x[:, None], (x.shape[0], K, x.shape[-1]))
        if self.lane_goals:
            if lanes is None:
                raise ValueError("a decoder with lane_goals needs the lane nodes (lanes=)")
            extra = base[:, None, -1] if self.kinematic else None
            anchor = LaneAnchor(d, K, name="lane_anchor")(x, pos, head, cv[:, -1], lanes, extra)
            mode = jnp.broadcast_to(jnp.eye(K, dtype=x.dtype), (x.shape[0], K, K))
            # offsets start within a metre or so: the pointer places the untrained goals
            off = MLP((d, d, 2), last_scale=1e-2, name="goal_head")(xk, mode, anchor)
            goals = anchor + off
        else:
            goals = base[:, None, -1] + MLP((d, d, K * 2), name="goal_head")(x).reshape(-1, K, 2)
        goal_emb = MLP((d,), final_act=True, name="goal_embed")(goals)
        z = jnp.concatenate([xk, goal_emb], -1)
        if self.path_degree:
            n = self.path_degree - 1
            coef = MLP((d, d, n * 2), name="reg_head")(z).reshape(-1, K, n, 2)
            basis = bernstein_interior(F, self.path_degree).astype(coef.dtype)  # (F-1, n)
            body = jnp.einsum("fn,aknc->akfc", basis, coef)
        else:
            body = MLP((d, d, (F - 1) * 2), name="reg_head")(z).reshape(-1, K, F - 1, 2)
        # prior path: the constant-velocity (kinematic: constant-acceleration) path bent
        # linearly in time to end at the goal
        ramp = (t[:-1] / t[-1])[None, None, :, None]
        prior = base[:, None, :-1] + ramp * (goals - base[:, None, -1])[:, :, None]
        traj = jnp.concatenate([prior + body, goals[:, :, None]], axis=2)  # (N, K, F, 2)
        traj_emb = MLP((d,), final_act=True, name="traj_embed")(traj.reshape(-1, K, F * 2))
        zt = jnp.concatenate([z, traj_emb], -1)
        if self.world_scores:
            scores = self.world_head(zt, lanes)
        else:
            scores = MLP((d, d, 1), name="score_head")(zt)[..., 0]
        scene = to_scene(traj / COORD_SCALE, head)  # (N, K, F, 2) metres
        return scene + pos[:, None, None], scores

    def world_head(self, zt: jax.Array, lanes: Lanes) -> jax.Array:
        """The scores of the multi-agent track's worlds: world k of a scene is mode k of
        each of its agents, and its score comes from the max over those agents of an
        embedding of their mode k (zt (N, K, w): agent, goal and path), so every agent of a
        scene gets the same K scores (N, K)."""
        d = self.hidden
        B = lanes.rows.shape[0]
        N = zt.shape[0]
        scene = lanes.row_scenes(N)  # (N,)
        e = MLP((d, d), final_act=True, name="world_embed")(zt)  # (N, K, d), >= 0
        pooled = jax.ops.segment_max(e, scene, num_segments=B + 1)  # (B + 1, K, d)
        pooled = jnp.where(jnp.isfinite(pooled), pooled, 0.0)  # a scene without agents
        world = MLP((d, 1), name="world_head")(pooled)[..., 0]  # (B + 1, K)
        return jnp.take(world, scene, axis=0)
