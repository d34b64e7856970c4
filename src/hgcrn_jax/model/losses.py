"""The training loss (section V-E), multi-agent and mask-aware.

An agent takes part when it is observed at the last history step and its final future
position is valid, and (``train.loss_agents = "dynamic"``, the default) when it is of a
dynamic AV2 type: static objects and background cannot move and only dilute the loss.
k* is the mode with the smallest smooth-L1 goal error. Goal and regression losses are
smooth-L1 on k* (regression over steps 1..T-1 that are valid); the score loss is the
cross-entropy of k* under softmax(q) (the default), or the paper's max-margin loss
pushing q_{k*} above every other q_k by epsilon. With ``train.wta = "scene"`` (the
multi-agent track) k* of a scene's scored agents is their joint best, ``joint_best``,
and ``train.lambda_marginal`` adds the goal and regression terms of each agent's own
best mode (``parts["marginal"]``) times that weight, and ``train.lambda_collision`` adds
``collision_loss``: the actors of each world kept apart where the truth keeps them apart.
Each term is averaged over participating agents of the whole batch.
``train.lambda_road`` (0.5 by default, 0 in the paper) adds ``road_loss`` for the modes
WTA leaves untrained, judged against the lanes ``train.road_lanes`` names.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hgcrn_jax.config import TrainConfig
from hgcrn_jax.model.ops import gather
from hgcrn_jax.scenario import DYNAMIC_OBJECT_TYPES, ROAD_USERS
from hgcrn_jax.world_metrics import COLLISION_THRESHOLD


def smooth_l1(x: jax.Array, beta: float = 1.0) -> jax.Array:
    ax = jnp.abs(x)
    return jnp.where(ax < beta, 0.5 * ax * ax / beta, ax - 0.5 * beta)


def loss_agents(batch: dict[str, jax.Array], cfg: TrainConfig) -> jax.Array:
    """(B, A) bool: the agents that take part in the loss (see the module docstring)."""
    agent = batch["agent_mask"] & batch["agent_valid"][:, -1] & batch["target_valid"][..., -1]
    if cfg.loss_agents == "dynamic":
        agent = agent & (batch["agent_type"] < len(DYNAMIC_OBJECT_TYPES))
    return agent


def moving_road_users(batch: dict[str, jax.Array]) -> jax.Array:
    """(B, A) bool: road users faster than ``ROAD_MIN_SPEED`` now, whom the road term
    judges (parked and waiting vehicles, and pedestrians, are left alone)."""
    state = batch["agent_state"][:, -1]  # (B, A, 6)
    moving = jnp.linalg.norm(state[..., 2:4], axis=-1) > ROAD_MIN_SPEED
    return moving & jnp.isin(batch["agent_type"], jnp.asarray(ROAD_USERS))


def loss_fn(
    traj: jax.Array,
    scores: jax.Array,
    batch: dict[str, jax.Array],
    cfg: TrainConfig,
    lane_radius: float = float("inf"),
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """traj (B, A, K, F, 2), scores (B, A, K) -> (loss, parts). ``lane_radius`` is the
    graph's lane crop: beyond it the road term knows no lane and judges nothing."""
    target = batch["target"]  # (B, A, F, 2)
    tvalid = batch["target_valid"]  # (B, A, F)
    w = loss_agents(batch, cfg).astype(traj.dtype)
    n = jnp.maximum(w.sum(), 1.0)
    K = traj.shape[2]

    goal_err = smooth_l1(traj[..., -1, :] - target[:, :, None, -1]).sum(-1)  # (B, A, K)
    k_own = jnp.argmin(goal_err, axis=-1)  # (B, A)
    k_star, scored = k_own, w  # the mode WTA trains; the agents the score term trains
    if cfg.wta == "scene":
        k_star, scored = joint_best(goal_err, k_own, batch, w)
    sv = tvalid[:, :, :-1].astype(traj.dtype)

    def goal_and_reg(k: jax.Array) -> tuple[jax.Array, jax.Array]:  # k (B, A): one mode each
        best = jnp.take_along_axis(traj, k[..., None, None, None], axis=2)[:, :, 0]  # (B,A,F,2)
        l_goal = (jnp.take_along_axis(goal_err, k[..., None], -1)[..., 0] * w).sum() / n
        step_err = smooth_l1(best[:, :, :-1] - target[:, :, :-1]).sum(-1)  # (B, A, F-1)
        per_agent = (step_err * sv).sum(-1) / jnp.maximum(sv.sum(-1), 1.0)
        return l_goal, (per_agent * w).sum() / n

    l_goal, l_reg = goal_and_reg(k_star)

    if cfg.score_loss == "cross_entropy":
        logp = jax.nn.log_softmax(scores, axis=-1)
        per = -jnp.take_along_axis(logp, k_star[..., None], axis=-1)[..., 0]
    else:  # max-margin, the paper's eq.: mean over k != k* of max(q_k - q_k* + eps, 0)
        q_star = jnp.take_along_axis(scores, k_star[..., None], axis=-1)  # (B, A, 1)
        margin = jax.nn.relu(scores - q_star + cfg.score_margin)
        others = 1.0 - jax.nn.one_hot(k_star, K, dtype=traj.dtype)
        per = (margin * others).sum(-1) / (K - 1)
    l_score = (per * scored).sum() / jnp.maximum(scored.sum(), 1.0)

    total = cfg.lambda_goal * l_goal + cfg.lambda_reg * l_reg + cfg.lambda_score * l_score
    # the count of agents in the loss, unclamped: a device whose scenes have none carries
    # no weight in across_devices (its terms are 0 over the clamped n)
    parts = {"loss": total, "goal": l_goal, "reg": l_reg, "score": l_score, "agents": w.sum()}
    if cfg.wta == "scene":
        parts["score_count"] = scored.sum()
    if cfg.lambda_marginal:  # each agent's own best mode as well as its world's
        parts["marginal"] = sum(goal_and_reg(k_own))
        total = total + cfg.lambda_marginal * parts["marginal"]
        parts["loss"] = total
    if cfg.lambda_collision:
        l_col, actors = collision_loss(traj, batch, w)
        total = total + cfg.lambda_collision * l_col
        parts = {**parts, "loss": total, "collision": l_col, "collision_count": actors}
    if cfg.lambda_road:
        l_road, judged = road_loss_and_count(traj, batch, w, k_star, lane_radius, cfg.road_lanes)
        total = total + cfg.lambda_road * l_road
        parts = {**parts, "loss": total, "road": l_road, "road_count": judged}
    if cfg.lambda_road_path:
        l_path, points = road_path_loss_and_count(traj, batch, w, k_star, lane_radius)
        total = total + cfg.lambda_road_path * l_path
        parts = {**parts, "loss": total, "road_path": l_path, "road_path_count": points}
    return total, parts


def joint_best(
    goal_err: jax.Array, k_agent: jax.Array, batch: dict[str, jax.Array], w: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """The joint winner-takes-all of the multi-agent track (``train.wta = "scene"``).
    goal_err (B, A, K), each agent's own best mode k_agent (B, A), the loss agents w
    (B, A) -> (k* (B, A), the agents the score term trains (B, A)). A scene's world k is
    mode k of each of its scored agents (focal and scored tracks, as the track scores
    them); its best world has the least mean goal error over those of them in the loss,
    and they all train on it. The other agents of the loss keep their own best mode (they
    are in no world), and only the scored ones train the scores, which rate worlds."""
    joint = (w > 0) & batch["agent_scored"]  # (B, A)
    jw = joint.astype(goal_err.dtype)
    world_err = (goal_err * jw[..., None]).sum(1) / jnp.maximum(jw.sum(1), 1.0)[:, None]
    k_world = jnp.argmin(world_err, axis=-1)  # (B,)
    return jnp.where(joint, k_world[:, None], k_agent), jw


def collision_loss(
    traj: jax.Array, batch: dict[str, jax.Array], w: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """traj (B, A, K, F, 2), the loss agents w (B, A) -> (the collision term, the actors
    it is averaged over). World k of a scene is mode k of its scored agents in the loss
    (``joint_best``'s actors). At every step where two actors of a world come nearer
    than the track's collision distance (``world_metrics.COLLISION_THRESHOLD``, what
    actorCR counts) while their true positions at that step are at least that far
    apart, the term adds how far inside it they are (metres), summed over the pairs and
    steps of each actor and averaged over the actors of all K worlds. Every world is
    judged, not only the best: each is a future of the whole scene. Pairs that the truth
    itself brings that near (people who walk together) are left alone, so the term only
    asks for what the data shows."""
    target, tvalid = batch["target"], batch["target_valid"]  # (B, A, F, 2), (B, A, F)
    actor = (w > 0) & batch["agent_scored"]  # (B, A)
    A, K = traj.shape[1], traj.shape[2]
    apart = jnp.linalg.norm(target[:, :, None] - target[:, None], axis=-1)  # (B, A, A, F)
    pair = actor[:, :, None, None] & actor[:, None, :, None] & ~jnp.eye(A, dtype=bool)[..., None]
    pair = pair & tvalid[:, :, None] & tvalid[:, None] & (apart >= COLLISION_THRESHOLD)
    rel = traj[:, :, None] - traj[:, None]  # (B, A, A, K, F, 2)
    near = jnp.sqrt(jnp.sum(rel * rel, -1) + 1e-6)  # (B, A, A, K, F); smooth at 0
    inside = jax.nn.relu(COLLISION_THRESHOLD - near) * pair[:, :, :, None, :]
    count = actor.sum() * K
    return inside.sum() / jnp.maximum(count, 1.0), actor.sum().astype(traj.dtype)


def across_devices(
    totals: jax.Array, parts: dict[str, jax.Array], cfg: TrainConfig
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The devices' losses (D,) -> the loss of the global batch, as one device would
    compute it on all the scenes: every term is a mean over its own count (agents; the
    judged modes for the road term), so the devices' terms are averaged weighted by those
    counts. A loss of one's own without the built-in terms is weighted by its agents."""
    n = parts["agents"]

    def mean(x, w):
        return (x * w).sum() / jnp.maximum(w.sum(), 1.0)

    counts = ("agents", "road_count", "road_path_count", "score_count", "collision_count")
    out = {k: mean(v, n) for k, v in parts.items() if k not in (*counts, "loss")}
    if "road" in parts:
        out["road"] = mean(parts["road"], parts["road_count"])
    if "road_path" in parts:
        out["road_path"] = mean(parts["road_path"], parts["road_path_count"])
    if "score_count" in parts:  # joint WTA: the score term is over the scored agents
        out["score"] = mean(parts["score"], parts["score_count"])
    if "collision" in parts:  # over the worlds' actors
        out["collision"] = mean(parts["collision"], parts["collision_count"])
    if cfg.loss == "hgcrn":
        total = cfg.lambda_goal * out["goal"] + cfg.lambda_reg * out["reg"]
        total = total + cfg.lambda_score * out["score"]
        if "road" in out:
            total = total + cfg.lambda_road * out["road"]
        if "road_path" in out:
            total = total + cfg.lambda_road_path * out["road_path"]
        if "marginal" in out:
            total = total + cfg.lambda_marginal * out["marginal"]
        if "collision" in out:
            total = total + cfg.lambda_collision * out["collision"]
    else:
        total = mean(totals, n)
    return total, {**out, "loss": total, "agents": n.sum()}


ROAD_MARGIN = 3.0  # metres from the nearest lane (node or piece) before a goal is "off"
ROAD_MIN_SPEED = 1.0  # m/s: parked and waiting vehicles are left alone
# metres from the nearest lane centerline piece before a path point is "off": inside the
# edge of a 3.2-3.5 m lane (the simulator's and the behaviour suite's widths)
PATH_MARGIN = 1.5
PATH_EVERY = 10  # steps between the path points the path term judges (1 s at 10 Hz)


def road_loss(
    traj: jax.Array,
    batch: dict[str, jax.Array],
    w: jax.Array,
    k_star: jax.Array,
    lane_radius: float,
    lanes: str = "reachable",
) -> jax.Array:
    """The on-road term (see ``road_loss_and_count``)."""
    return road_loss_and_count(traj, batch, w, k_star, lane_radius, lanes)[0]


def reachable_lane_distance(goals: jax.Array, batch: dict[str, jax.Array]) -> jax.Array:
    """goals (B, A, K, 2) -> (B, A, K): the distance of each goal to the nearest lane node
    its agent can reach (its E1 set at the last snapshot); inf for an agent without one."""
    B, A, K = goals.shape[:3]
    src, tgt, mask = batch["e1"][-1, 0], batch["e1"][-1, 1], batch["e1_mask"][-1]  # (E,)
    # the edges name packed agent rows: back to the B*A agent slots (B*A where none)
    src = jnp.take(batch["agent_slots"], src, axis=0, mode="fill", fill_value=B * A)
    lanes = batch["lane_coord"]  # (N_l, 2) metres
    d = jnp.linalg.norm(
        jnp.take(goals.reshape(B * A, K, 2), src, axis=0, mode="fill", fill_value=0.0)
        - jnp.take(lanes, tgt, axis=0, mode="fill", fill_value=0.0)[:, None],
        axis=-1,
    )  # (E, K)
    seg = jnp.where(mask, src, B * A)
    return jax.ops.segment_min(d, seg, num_segments=B * A).reshape(B, A, K)


def scene_lane_distance(goals: jax.Array, batch: dict[str, jax.Array]) -> jax.Array:
    """goals (B, A, K, 2) -> (B, A, K): the distance of each goal to the nearest lane piece
    of its own scene, the centerline segment mid -/+ piece / 2 (what the off-road metric
    measures, ``metrics.distance_to_lanes``); inf for a scene without lanes. The nearest
    piece is chosen without a gradient and the distance to it computed again with one, so
    the backward pass keeps no (B, A*K, L) array."""
    B, A, K = goals.shape[:3]
    rows = batch["lane_rows"]  # (B, L) packed row of each lane slot, N_l where none
    has = rows < batch["lane_coord"].shape[0]
    a = gather(batch["lane_coord"] - 0.5 * batch["lane_feat"][:, 2:4], rows)  # (B, L, 2) starts
    ab = gather(batch["lane_feat"][:, 2:4], rows)
    p = goals.reshape(B, A * K, 2)

    def dist2(p, a, ab):  # x and y apart (no trailing axis of 2): 8x faster on XLA's CPU
        dx, dy = p[..., 0] - a[..., 0], p[..., 1] - a[..., 1]
        bx, by = ab[..., 0], ab[..., 1]
        t = jnp.clip((dx * bx + dy * by) / jnp.maximum(bx * bx + by * by, 1e-12), 0.0, 1.0)
        rx, ry = dx - t * bx, dy - t * by
        return rx * rx + ry * ry

    full = dist2(jax.lax.stop_gradient(p)[:, :, None], a[:, None], ab[:, None])  # (B, A*K, L)
    near = jnp.argmin(jnp.where(has[:, None], full, jnp.inf), axis=-1)  # (B, A*K)

    def pick(x):  # (B, L, 2) -> (B, A*K, 2): each goal's nearest piece
        return jnp.take_along_axis(x, near[..., None], axis=1)

    d = jnp.sqrt(dist2(p, pick(a), pick(ab)) + 1e-12)  # a finite gradient on a centerline
    return jnp.where(has.any(-1, keepdims=True), d, jnp.inf).reshape(B, A, K)


def road_loss_and_count(
    traj: jax.Array,
    batch: dict[str, jax.Array],
    w: jax.Array,
    k_star: jax.Array,
    lane_radius: float,
    lanes: str = "reachable",
) -> tuple[jax.Array, jax.Array]:
    """How far (beyond ``ROAD_MARGIN``) the goals of the modes that winner-takes-all does
    not train (every mode but k*) of moving road users lie from the road, averaged over
    those modes. ``lanes`` says which road (``train.road_lanes``): ``reachable``, the
    nearest lane node the agent can reach (its E1 set at the last snapshot, the paper's
    depth-limited search, about as deep as constant velocity goes: 29% of the embedded
    focal agents end farther than 3 m from it, ``experiments/e1_depth.py``); ``all``, the
    nearest lane piece of the scene, as the off-road metric judges. The mode k* is left to
    the regression loss (its target may lie off the lanes), and so is a goal beyond the
    lane crop radius, where no lane is known. Returns (the mean, the number of modes
    judged)."""
    goals = traj[..., -1, :]  # (B, A, K, 2)
    if lanes == "all":
        near = scene_lane_distance(goals, batch)
    else:
        near = reachable_lane_distance(goals, batch)
    return _off_road_mean(
        goals[..., None, :], near[..., None], batch, w, k_star, lane_radius, ROAD_MARGIN
    )


def _off_road_mean(
    pts: jax.Array,
    near: jax.Array,
    batch: dict[str, jax.Array],
    w: jax.Array,
    k_star: jax.Array,
    lane_radius: float,
    margin: float,
) -> tuple[jax.Array, jax.Array]:
    """The on-road terms' shared judging: how far beyond ``margin`` the points ``pts``
    (B, A, K, P, 2) of every mode but k* of moving road users in the loss lie from their
    lanes (``near``, (B, A, K, P), inf in a scene without lanes), averaged over the points
    inside the lane crop. Returns (the mean, the number of points judged)."""
    K = pts.shape[2]
    has = jnp.isfinite(near[..., 0, 0])  # (B, A): a scene with lanes
    sel = (w > 0) & moving_road_users(batch) & has
    off = jax.nn.relu(jnp.where(has[..., None, None], near, 0.0) - margin)
    inside = jnp.linalg.norm(pts, axis=-1) < lane_radius - margin  # (B, A, K, P)
    mode = (jax.nn.one_hot(k_star, K) == 0) & sel[..., None]  # (B, A, K)
    jw = (inside & mode[..., None]).astype(pts.dtype)
    return (off * jw).sum() / jnp.maximum(jw.sum(), 1.0), jw.sum()


def road_path_loss_and_count(
    traj: jax.Array,
    batch: dict[str, jax.Array],
    w: jax.Array,
    k_star: jax.Array,
    lane_radius: float,
) -> tuple[jax.Array, jax.Array]:
    """How far beyond ``PATH_MARGIN`` the path points, one every ``PATH_EVERY`` steps
    (the goal the last of them), of the modes that winner-takes-all does not train lie
    from the nearest lane piece of the scene, averaged over the points judged. The goal
    term (``road_loss_and_count``) sees a mode's end with a margin of metres; this one sees
    the whole path within a lane's half width, so that no mode crosses a curb on its way.
    Judged as the goal term judges: moving road users in the loss, every mode but k*,
    points inside the lane crop. Returns (the mean, the number of points judged)."""
    B, A, K = traj.shape[:3]
    pts = traj[:, :, :, PATH_EVERY - 1 :: PATH_EVERY]  # (B, A, K, P, 2)
    P = pts.shape[3]
    near = scene_lane_distance(pts.reshape(B, A, K * P, 2), batch).reshape(B, A, K, P)
    return _off_road_mean(pts, near, batch, w, k_star, lane_radius, PATH_MARGIN)
