"""The kinematic anchor of the top mode (``model.top_mode=kinematic``): where nothing
ahead asks a road user to stop, its own kinematics say where it goes.

Under winner-takes-all training the scores learn the simulator's prior, and in its towns
most cars are near junctions with signals that stop them: a steady car on a free road
gets a braking top mode (``experiments/results/diagnosis.md``). A forecast's other modes
usually hold one that follows the car's own kinematics. So for a road user that is
*unhindered* now — no intersection lane piece and no other agent ahead of it in its lane
within the distance constant velocity takes it in the forecast (at least
``REACH_MIN_M``) — the top mode is the mode whose endpoint is nearest its
constant-acceleration endpoint (the kinematic decoder's prior, ``decoder.kinematic_path``:
held at rest once a braking car stops). Everyone else keeps the learnt ranking
(``expected_error``), with one exception: a road user that *keeps going* — moving at
``GOING_SPEED`` or more, not braking (``GOING_ACCEL``), no agent ahead, a junction in
reach — never gets a top mode that comes to rest (``comes_to_rest``) where one of its
modes does not. Nothing in its history or ahead of it asks it to stop, and in the
simulator too such cars rarely stop (``experiments/results/diagnosis.md``: 0-15 % by
speed); the junction is why they may slow, for a turn, so the learnt ranking chooses
among the modes that move. ``model.top_mode=straight_on`` goes one step further: where a
going road user's top mode goes straight through (``goes_straight``), it becomes the
straight mode whose endpoint is nearest the constant-acceleration endpoint. The junction
may slow a car for a turn, but nothing it sees asks it to slow on the straight, and the
scene gives no signal states. ``model.top_mode=platoon`` is ``straight_on`` with one
agent ahead no hindrance: a leader that keeps going itself (``GOING_SPEED`` or more, not
braking) at its follower's pace (along the follower's heading no slower than its speed
less ``LEADER_SLACK``) asks the follower to stop no more than an empty lane does. It
looks only at what the model sees: the history now and
the lane crop (``graph.lane_radius``); nothing beyond the crop counts as ahead. Numpy
only, so that an artifact ranks as the live model does without the model's code.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from hgcrn_jax.scenario import ROAD_USERS, STEP_S

ACCEL_RANGE = (-8.0, 4.0)  # m/s^2: a car's hardest braking and strongest acceleration
REACH_MIN_M = 30.0  # the least distance ahead looked at, for slow and standing agents
BEHIND_M = -5.0  # a junction piece this far behind the agent's centre still counts
JUNCTION_LATERAL_M = 10.0  # either side of the heading line: a junction "ahead"
LANE_HALF_M = 2.5  # either side of the heading line: an agent ahead "in its lane"
INTERSECTION_FEATURE = 4  # lane_feat column (graph.lanes.LaneNodes.features)
GOING_SPEED = 5.0  # m/s along the heading: at least this, a road user that keeps going
GOING_ACCEL = -0.5  # m/s^2: braking harder than this, it may be stopping
REST_SPEED = 1.0  # m/s over the last REST_STEPS of a mode: it comes to rest
REST_STEPS = 5
STRAIGHT_DEG = 20.0  # a mode's heading at its end within this of its heading at its start
STRAIGHT_LATERAL_M = 4.0  # and its end within this of the line it starts on


# the model.top_mode rankings that read an Anchor
LEADER_SLACK = 2.0  # m/s: a leader this much slower than its follower still keeps pace
ANCHORED = ("kinematic", "straight_on", "platoon")


class Anchor(NamedTuple):
    """Per agent: ``end`` (..., 2) its constant-acceleration endpoint (scenario frame,
    metres), ``free`` (...) whether nothing ahead of it asks it to stop and ``going``
    (...) whether it keeps going through the junction in its reach (None: not looked at,
    as the ranking was before)."""

    end: np.ndarray
    free: np.ndarray
    going: np.ndarray | None = None

    def take(self, index) -> Anchor:
        """The anchor of the agents ``index`` selects (as the forecasts are indexed)."""
        going = None if self.going is None else self.going[index]
        return Anchor(self.end[index], self.free[index], going)


def comes_to_rest(traj: np.ndarray) -> np.ndarray:
    """traj (..., F, 2) metres -> (...): the path's speed over its last ``REST_STEPS``
    (all its steps where it has fewer) is below ``REST_SPEED``."""
    steps = min(REST_STEPS, traj.shape[-2] - 1)
    last = traj[..., -1, :] - traj[..., -1 - steps, :]
    return np.linalg.norm(last, axis=-1) < REST_SPEED * steps * STEP_S


def goes_straight(traj: np.ndarray) -> np.ndarray:
    """traj (..., F, 2) metres -> (...): the path ends heading within ``STRAIGHT_DEG`` of
    where its first 0.5 s heads, within ``STRAIGHT_LATERAL_M`` of that line (a path at
    rest at its end counts as straight)."""
    n = min(5, traj.shape[-2] - 1)  # 0.5 s at 10 Hz, all of a shorter path
    first = traj[..., n, :] - traj[..., 0, :]
    last = traj[..., -1, :] - traj[..., -1 - n, :]
    unit = first / np.maximum(np.linalg.norm(first, axis=-1, keepdims=True), 1e-6)
    rel = traj[..., -1, :] - traj[..., 0, :]
    lateral = np.abs(rel[..., 0] * unit[..., 1] - rel[..., 1] * unit[..., 0])
    norm = np.linalg.norm(last, axis=-1)
    cos = np.sum(last * unit, -1) / np.maximum(norm, 1e-6)
    turned = (cos < np.cos(np.radians(STRAIGHT_DEG))) & (norm > 0.5)
    return ~turned & (lateral <= STRAIGHT_LATERAL_M)


def kinematic_ends(data: dict[str, np.ndarray], num_future: int) -> np.ndarray:
    """(S, A, 2) scenario frame: each agent's constant-acceleration endpoint, from the
    model inputs of S scenes (unpacked rows, ``schema``'s per-scene arrays): the end of
    the kinematic decoder's prior path (``model.decoder.kinematic_path`` from
    ``longitudinal_accel``; a test holds the two equal). The speed along the heading
    changes at the acceleration of the last snapshot against the one before (0 where a
    step of them is unobserved) and is held at 0 once it gets there; the lateral speed
    is held."""
    frame = frames_now(data)
    return _ends(frame, accel_now(data, frame[2]), num_future)


def _ends(frame: tuple[np.ndarray, ...], accel: np.ndarray, num_future: int) -> np.ndarray:
    """``kinematic_ends`` from the agents' frames now (``frames_now``) and their
    accelerations (``accel_now``)."""
    pos, vel, head, side, _ = frame
    v, v_lat = np.sum(vel * head, -1), np.sum(vel * side, -1)
    t = num_future * STEP_S
    a = np.where(v > 0, accel, 0.0)
    with np.errstate(divide="ignore"):
        t_stop = np.where(a < 0, v / np.maximum(-a, 1e-6), np.inf)
    tt = np.minimum(t, t_stop)
    along = v * tt + 0.5 * a * tt**2
    return pos + along[..., None] * head + (v_lat * t)[..., None] * side


def accel_now(data: dict[str, np.ndarray], head: np.ndarray) -> np.ndarray:
    """(S, A) m/s^2: each agent's acceleration along its unit heading ``head`` (S, A, 2),
    the last snapshot's mean velocity against the one before's (``ACCEL_RANGE``-clipped;
    0 where a step of them is unobserved or there is one snapshot)."""
    disp = np.asarray(data["agent_disp"], np.float64)  # (S, P, A, TAU, 2)
    if disp.shape[1] < 2:
        return np.zeros(head.shape[:-1])
    span = disp.shape[3] * STEP_S
    snap = disp[:, -2:].sum(3) / span  # (S, 2, A, 2): mean velocity of each snapshot
    acc = np.sum((snap[:, 1] - snap[:, 0]) * head, -1) / span
    ok = np.asarray(data["agent_disp_valid"])[:, -2:].all((1, 3))
    return np.where(ok, np.clip(acc, *ACCEL_RANGE), 0.0)


def frames_now(
    data: dict[str, np.ndarray],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each agent's frame at the last observed step, from the model inputs of S scenes:
    position (S, A, 2) and velocity (S, A, 2) in the scenario frame, the unit heading
    (S, A, 2; +x where the state has none), the unit vector to its left (S, A, 2) and
    whether the state has a heading (S, A)."""
    state = np.asarray(data["agent_state"][:, -1], np.float64)  # (S, A, 6)
    pos, vel, head = state[..., :2], state[..., 2:4], state[..., 4:6]
    hn = np.linalg.norm(head, axis=-1, keepdims=True)
    head = np.where(hn > 1e-6, head / np.maximum(hn, 1e-6), np.array([1.0, 0.0]))
    side = np.stack([-head[..., 1], head[..., 0]], -1)
    return pos, vel, head, side, hn[..., 0] > 1e-6


def what_is_ahead(
    data: dict[str, np.ndarray],
    pos: np.ndarray,
    head: np.ndarray,
    reach: np.ndarray,
    seen: np.ndarray,
    junctions: bool = True,
    chunk: int = 64,
    pace: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(S, A) bool each: whether an intersection lane piece (x in [``BEHIND_M``, reach],
    |y| <= ``JUNCTION_LATERAL_M``; none without ``junctions``) and whether another agent
    of ``seen`` (0 < x <= reach, |y| <= ``LANE_HALF_M``) lie ahead of each agent, in the
    frame of its position ``pos`` and unit heading ``head`` (S, A, 2), ``reach`` (S, A)
    metres. With ``pace`` = (velocities (S, A, 2), keeps going (S, A) bool), an agent
    ahead that keeps going at the agent's pace (``keeps_pace``) does not count."""
    side = np.stack([-head[..., 1], head[..., 0]], -1)
    inter = np.asarray(data["lane_mask"]) & (data["lane_feat"][..., INTERSECTION_FEATURE] > 0.5)
    inter &= junctions
    junction = np.zeros(seen.shape, bool)
    ahead = np.zeros(seen.shape, bool)
    A = seen.shape[1]
    for i in range(0, len(seen), chunk):  # (c, A, L, 2) at a time
        sl = slice(i, i + chunk)
        r = reach[sl, :, None]
        rel = data["lane_coord"][sl, None] - pos[sl, :, None]  # (c, A, L, 2)
        x = np.einsum("cald,cad->cal", rel, head[sl])
        y = np.einsum("cald,cad->cal", rel, side[sl])
        near = (x >= BEHIND_M) & (x <= r) & (np.abs(y) <= JUNCTION_LATERAL_M)
        junction[sl] = (inter[sl, None] & near).any(-1)
        rel = pos[sl, None] - pos[sl, :, None]  # (c, A, A, 2): j relative to i
        x = np.einsum("cijd,cid->cij", rel, head[sl])
        y = np.einsum("cijd,cid->cij", rel, side[sl])
        other = seen[sl, None] & ~np.eye(A, dtype=bool)[None]
        if pace is not None:
            other &= ~keeps_pace(pace[0][sl], head[sl], pace[1][sl])
        ahead[sl] = (other & (x > 0) & (x <= r) & (np.abs(y) <= LANE_HALF_M)).any(-1)
    return junction, ahead


def keeps_pace(vel: np.ndarray, head: np.ndarray, going: np.ndarray) -> np.ndarray:
    """(c, A, A) bool [., i, j]: agent j keeps going (``going`` (c, A)) and, along agent
    i's unit heading ``head`` (c, A, 2), moves at ``GOING_SPEED`` or more and no slower
    than i's own speed less ``LEADER_SLACK`` (velocities ``vel`` (c, A, 2))."""
    along = np.einsum("cjd,cid->cij", vel, head)  # j's speed along i's heading
    own = np.einsum("cid,cid->ci", vel, head)[..., None]
    return going[:, None, :] & (along >= np.maximum(GOING_SPEED, own - LEADER_SLACK))


def hindrances(
    data: dict[str, np.ndarray], num_future: int, junctions: bool = True, chunk: int = 64
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S, A) bool each: the road users observed now with a heading, whether an
    intersection lane piece and whether another agent observed now lie ahead of each
    (``what_is_ahead``; junctions not looked for without ``junctions``) within reach =
    max(speed x the forecast's span, ``REACH_MIN_M``)."""
    return _hindrances(data, frames_now(data), num_future, junctions, chunk)


def _hindrances(
    data: dict[str, np.ndarray],
    frame: tuple[np.ndarray, ...],
    num_future: int,
    junctions: bool = True,
    chunk: int = 64,
    going: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``hindrances`` with the agents' frames now (``frames_now``) given; with ``going``
    (S, A: the agents that keep going), a leader of them at its follower's pace is no
    hindrance (``keeps_pace``)."""
    pos, vel, head, _, headed = frame
    reach = np.maximum(np.linalg.norm(vel, axis=-1) * num_future * STEP_S, REACH_MIN_M)
    seen = np.asarray(data["agent_mask"]) & np.asarray(data["agent_valid"][:, -1])
    road = np.isin(data["agent_type"], ROAD_USERS)
    pace = None if going is None else (vel, going & seen & road)
    junction, ahead = what_is_ahead(data, pos, head, reach, seen, junctions, chunk, pace)
    return seen & road & headed, junction, ahead


def unhindered(
    data: dict[str, np.ndarray], num_future: int, junctions: bool = True, chunk: int = 64
) -> np.ndarray:
    """(S, A) bool: the road users with neither a junction nor an agent ahead in reach
    (``hindrances``)."""
    road, junction, ahead = hindrances(data, num_future, junctions, chunk)
    return road & ~junction & ~ahead


def kinematic_anchor(data: dict[str, np.ndarray], num_future: int, pace: bool = False) -> Anchor:
    """The anchor (S, A) of the model inputs of S scenes; with ``pace``, a leader that
    keeps going at its follower's pace is no hindrance (``model.top_mode=platoon``)."""
    frame = frames_now(data)  # each agent's frame and acceleration, once for all three
    _, vel, head, _, _ = frame
    accel = accel_now(data, head)
    moving = (np.sum(vel * head, -1) >= GOING_SPEED) & (accel >= GOING_ACCEL)
    road, junction, ahead = _hindrances(data, frame, num_future, going=moving if pace else None)
    going = road & junction & ~ahead & moving
    return Anchor(_ends(frame, accel, num_future), road & ~junction & ~ahead, going)


def anchor_for(how: str, data: dict[str, np.ndarray], num_future: int) -> Anchor | None:
    """The anchor ``model.top_mode=how`` needs of these scenes, None where it needs none."""
    return kinematic_anchor(data, num_future, how == "platoon") if how in ANCHORED else None
