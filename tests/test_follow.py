"""The followers' constraint (``model.follow``): who leads whom, and no mode through the
leader."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scenes import model_inputs

from hgcrn_jax.model.follow import (
    FOLLOW_GAP,
    LANE_HALF_WIDTH,
    YIELD_GAP,
    clamp_behind,
    find_leaders,
    follow,
    kinematic_paths,
    retime,
)
from hgcrn_jax.scenario import STEP_S

P, TAU, F, K = 2, 5, 60, 2
T = STEP_S * np.arange(1, F + 1)


def scene(agents: list[tuple[float, float, float, float, str]]) -> dict[str, np.ndarray]:
    """One scene's model inputs from (x, y, heading (rad), speed, type) per agent, each
    at a steady speed over its history; one padded slot after them."""
    return model_inputs(agents, P=P, TAU=TAU)


def cv(x: float, y: float, vx: float, vy: float = 0.0) -> np.ndarray:
    """(F, 2) constant-velocity path."""
    return np.stack([x + vx * T, y + vy * T], -1)


def forecast(paths: list[list[np.ndarray]]) -> np.ndarray:
    """(1, A + 1, K, F, 2) from each agent's K paths (the padded slot all zeros)."""
    out = np.zeros((1, len(paths) + 1, K, F, 2), np.float32)
    for a, modes in enumerate(paths):
        out[0, a] = np.stack(modes)
    return out


def leaders_of(batch):
    state = jnp.asarray(batch["agent_state"][:, -1])
    ok = jnp.asarray(batch["agent_valid"][:, -1])
    lead, has = find_leaders(state[..., :2], state[..., 4:6], ok)
    return np.where(np.asarray(has), np.asarray(lead), -1)[0]


def test_the_leader_is_the_nearest_car_ahead_in_the_lane_heading_the_same_way():
    batch = scene(
        [
            (0.0, 0.0, 0.0, 12.0, "vehicle"),  # 0: follower
            (20.0, 0.3, 0.0, 8.0, "vehicle"),  # 1: its leader
            (45.0, 0.0, 0.0, 8.0, "vehicle"),  # 2: farther ahead, 1's leader
            (10.0, -2.85, 0.0, 0.0, "vehicle"),  # 3: parked at the curb
            (30.0, 3.5, np.pi, 10.0, "vehicle"),  # 4: oncoming in the other lane
            (60.0, 0.5, np.pi, 0.0, "vehicle"),  # 5: in the lane, heading the other way
        ]
    )
    assert leaders_of(batch).tolist() == [1, 2, -1, -1, -1, -1, -1]


def test_no_mode_drives_through_the_slower_leader():
    batch = scene([(0.0, 0.0, 0.0, 12.0, "vehicle"), (20.0, 0.0, 0.0, 8.0, "vehicle")])
    straight, overtake = cv(0, 0, 12), cv(0, 0, 12, 0.6)  # the overtake ends 3.6 m left
    traj = forecast([[straight, overtake], [cv(20, 0, 8), cv(20, 0, 9)]])
    out = np.asarray(jax.jit(follow, static_argnums=2)(traj, batch, "kinematic"))
    lead = cv(20, 0, 8)
    gap = lead[:, 0] - out[0, 0, 0, :, 0]
    assert gap.min() >= FOLLOW_GAP - 1e-4
    assert np.all(np.diff(out[0, 0, 0, :, 0]) >= -1e-5)  # held back, never reversing
    assert np.allclose(out[0, 0, 0, :, 1], 0.0)  # only along the leader's heading
    # before it reaches the leader the straight mode is as the decoder drew it
    free = straight[:, 0] <= lead[:, 0] - FOLLOW_GAP
    assert np.allclose(out[0, 0, 0, free], straight[free])
    # the overtake's points out of the leader's lane keep their place
    away = np.abs(overtake[:, 1]) > LANE_HALF_WIDTH
    assert away.any() and np.allclose(out[0, 0, 1, away], overtake[away])
    # the leader, with nothing ahead, and the padded slot are untouched
    assert np.array_equal(out[0, 1:], traj[0, 1:])
    # a constraint that could fail: without it the straight mode passes through
    assert (lead[:, 0] - straight[:, 0]).min() < 0


def test_a_braking_leader_is_followed_along_its_kinematic_path():
    batch = scene([(0.0, 0.0, 0.0, 10.0, "vehicle"), (25.0, 0.0, 0.0, 10.0, "vehicle")])
    # the leader braked at 2 m/s^2 over the last snapshot: 10 m/s now, 11 m/s the snapshot before
    batch["agent_disp"][0, 0, 1] = [1.1 * STEP_S * 10, 0]
    path = np.asarray(kinematic_paths(batch, F))[0, 1]
    stop = 25.0 + 10.0**2 / (2 * 2.0)
    assert abs(path[-1, 0] - stop) < 1e-3 and np.allclose(path[:, 1], 0)
    out = np.asarray(follow(forecast([[cv(0, 0, 10)] * K, [path] * K]), batch, "kinematic"))
    assert out[0, 0, :, -1, 0].max() <= stop - FOLLOW_GAP + 1e-4


def test_a_follower_too_close_already_is_never_pushed_back():
    batch = scene([(0.0, 0.0, 0.0, 3.0, "vehicle"), (3.0, 0.0, 0.0, 0.0, "vehicle")])
    traj = forecast([[cv(0, 0, 3)] * K, [cv(3, 0, 0)] * K])
    out = np.asarray(follow(traj, batch, "kinematic"))
    assert np.allclose(out[0, 0], 0.0, atol=1e-5)  # it waits where it stands


def test_in_a_world_each_mode_follows_the_leaders_same_mode():
    batch = scene([(0.0, 0.0, 0.0, 10.0, "vehicle"), (20.0, 0.0, 0.0, 10.0, "vehicle")])
    stopping = np.minimum(cv(20, 0, 10), [[30.0, 0.0]])  # leader's world 0: stops at 30 m
    traj = forecast([[cv(0, 0, 10)] * K, [stopping, cv(20, 0, 10)]])
    out = np.asarray(follow(traj, batch, "world"))
    assert out[0, 0, 0, :, 0].max() <= 30.0 - FOLLOW_GAP + 1e-4
    assert np.allclose(out[0, 0, 1], traj[0, 0, 1])  # world 1's leader drives on
    assert np.array_equal(np.asarray(follow(traj, batch, "none")), traj)


def test_pedestrians_neither_lead_nor_follow():
    batch = scene([(0.0, 0.0, 0.0, 10.0, "vehicle"), (10.0, 0.0, 0.0, 1.0, "pedestrian")])
    traj = forecast([[cv(0, 0, 10)] * K, [cv(10, 0, 1)] * K])
    assert np.array_equal(np.asarray(follow(traj, batch, "kinematic")), traj)


@settings(max_examples=40, deadline=None)
@given(
    lx=st.floats(-30, 30),
    ly=st.floats(-4, 4),
    yaw=st.floats(-0.5, 0.5),
    v=st.floats(0, 15),
    fx=st.floats(-20, 20),
    fvx=st.floats(0, 25),
    fvy=st.floats(-2, 2),
)
def test_clamped_points_are_behind_the_leader_or_at_the_start(lx, ly, yaw, v, fx, fvx, fvy):
    head = np.array([np.cos(yaw), np.sin(yaw)], np.float32)
    lead = (np.array([lx, ly]) + v * T[:, None] * head)[None].astype(np.float32)  # (1, F, 2)
    start = np.array([fx, 0.0], np.float32)
    traj = cv(fx, 0, fvx, fvy)[None].astype(np.float32)  # (1, F, 2)
    out = np.asarray(clamp_behind(jnp.asarray(traj), start, lead, head))
    rel = out - lead
    s = rel @ head
    lateral = np.abs(rel[..., 0] * head[1] - rel[..., 1] * head[0])
    standing = (start - lead) @ head
    in_lane = lateral <= LANE_HALF_WIDTH + 1e-4
    assert np.all(s[in_lane] <= np.maximum(-FOLLOW_GAP, standing[in_lane]) + 1e-3)
    moved = np.linalg.norm(out - traj, axis=-1) > 1e-6
    # a point moves only back along the leader's heading, and only if it was in the lane
    d = (traj - out)[moved]
    assert np.allclose(d - (d @ head)[:, None] * head, 0.0, atol=1e-4)
    assert np.all((d @ head) > 0)


def test_a_trained_model_keeps_every_mode_behind_a_slower_leader(trained_run, tiny_processed):
    """Through the API and eval, as a user asks: with the default ``model.follow`` the
    behaviour suite's leader case passes; the same run with ``follow=none`` fails it
    (a tiny model's modes stay near the follower's own kinematic path, through the
    leader), and eval records which it used."""
    from hgcrn_jax import behaviour as bh
    from hgcrn_jax.api import Forecaster
    from hgcrn_jax.scoring import evaluate

    case = bh.leader(12.0, 8.0, 20.0)
    gaps = {}
    for how in ("kinematic", "none"):
        fc = Forecaster.from_run(trained_run, follow=how)
        assert fc.cfg.model.follow == how
        traj, prob = fc.forecast_scenario(case.scenario, case.lane_map)[case.subject]
        (outcome,) = bh.evaluate(case, traj, prob)
        gaps[how] = (outcome.measured, outcome.passed)
    assert gaps["kinematic"][1] and gaps["kinematic"][0] >= FOLLOW_GAP - 0.5
    assert not gaps["none"][1]
    res = evaluate(trained_run, tiny_processed / "val", log=lambda _: None, follow="none")
    assert res["follow"] == "none"


def _closest(a: np.ndarray, b: np.ndarray) -> float:
    """Least distance (m) of two paths (F, 2) at the same step."""
    return float(np.linalg.norm(a - b, axis=-1).min())


def test_retimed_paths_are_the_same_path_driven_slower():
    path = cv(0, 0, 10)
    out = np.asarray(retime(jnp.asarray(path), jnp.zeros(2), jnp.asarray([1.0, 0.5, 0.0])))
    np.testing.assert_allclose(out[0], path, atol=1e-4)
    np.testing.assert_allclose(out[1], cv(0, 0, 5), atol=1e-4)  # half the pace, same line
    np.testing.assert_allclose(out[2], 0.0)  # standing where it is


def test_at_a_crossing_the_car_with_the_other_squarely_ahead_gives_way():
    """Two cars meet at the origin in 3 s: one from the west at 10 m/s, one from the south
    at 10 m/s whose path is aimed a little off the other's; the first has the other more
    squarely ahead and slows until the two stay YIELD_GAP apart; the second drives on. A
    pedestrian walking beside a car on the pavement changes nothing."""
    batch = scene(
        [
            (-30.0, 0.0, 0.0, 10.0, "vehicle"),
            (0.5, -30.0, np.pi / 2, 10.0, "vehicle"),
            (0.0, 20.0, 0.0, 1.0, "pedestrian"),
            (0.0, 21.0, 0.0, 1.0, "pedestrian"),
        ]
    )
    east, north = cv(-30, 0, 10), cv(0.5, -30, 0, 10)
    walk, walk2 = cv(0, 20, 1), cv(0, 21, 1)
    traj = forecast([[east, east], [north, north], [walk, walk], [walk2, walk2]])
    assert _closest(east, north) < 1.0  # the worlds as drawn collide
    out = np.asarray(follow(traj, batch, "yield"))
    for k in range(K):
        assert _closest(out[0, 0, k], out[0, 1, k]) >= YIELD_GAP - 1e-3
        np.testing.assert_allclose(out[0, 1, k], north)  # it had the right of way
        assert out[0, 0, k, -1, 0] < east[-1, 0]  # the other slowed on its own line
        np.testing.assert_allclose(out[0, 0, k, :, 1], 0.0, atol=1e-4)
    np.testing.assert_array_equal(out[0, 2:], traj[0, 2:])  # the walkers walk together
    assert np.array_equal(np.asarray(follow(traj, batch, "world")), traj)  # no leader here


def test_a_car_gives_way_to_a_pedestrian_crossing_its_path():
    batch = scene([(-20.0, 0.0, 0.0, 10.0, "vehicle"), (0.0, -3.0, np.pi / 2, 1.5, "pedestrian")])
    car, walker = cv(-20, 0, 10), cv(0, -3, 0, 1.5)
    assert _closest(car, walker) < 1.0
    traj = forecast([[car] * K, [walker] * K])
    out = np.asarray(follow(traj, batch, "yield"))
    assert _closest(out[0, 0, 0], walker) >= YIELD_GAP - 1e-3
    np.testing.assert_array_equal(out[0, 1], traj[0, 1])  # it does not give way
