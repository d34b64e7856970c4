"""The kinematic anchor of the top mode (``model.top_mode=kinematic``): who is free of
anything ahead that could stop it, and which mode such an agent gets first."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scenes import model_inputs as scene

from hgcrn_jax.anchor import (
    Anchor,
    anchor_for,
    comes_to_rest,
    goes_straight,
    kinematic_anchor,
    unhindered,
)
from hgcrn_jax.prediction import probabilities, rank_top_mode

F = 60


ROAD = [(x, 0.0, False) for x in range(-20, 200, 6)]


def test_only_road_users_with_nothing_ahead_in_their_reach_are_free():
    data = scene(
        [
            (0.0, 0.0, 0.0, 10.0, "vehicle"),  # 0: free, the road clear for its 60 m
            (0.0, 40.0, 0.0, 10.0, "vehicle"),  # 1: a car 30 m ahead in its lane
            (30.0, 40.5, 0.0, 0.0, "vehicle"),  # 2: 1's leader, standing: free
            (0.0, 80.0, 0.0, 10.0, "vehicle"),  # 3: a junction piece 50 m ahead
            (0.0, 120.0, 0.0, 5.0, "vehicle"),  # 4: a junction 50 m ahead, beyond its 30 m
            (0.0, 160.0, 0.0, 10.0, "vehicle"),  # 5: a junction piece behind it
            (0.0, 200.0, 0.0, 1.5, "pedestrian"),  # 6: not a road user
            (0.0, 240.0, 0.0, 10.0, "vehicle"),  # 7: a car 70 m ahead, beyond its reach
            (70.0, 243.0, 0.0, 10.0, "vehicle"),  # 8: free (7 is behind it)
        ],
        lanes=[
            (50.0, 80.0, True),
            (50.0, 120.0, True),
            (-20.0, 160.0, True),
            (50.0, 40.0, False),
        ],
    )
    free = unhindered(data, F)[0]
    assert free.tolist() == [True, False, True, False, True, True, False, True, True, False]


def test_a_junction_or_a_car_beside_the_lane_does_not_hinder():
    lateral = scene(
        [(0.0, 0.0, 0.0, 10.0, "vehicle"), (20.0, 3.5, 0.0, 10.0, "vehicle")],
        lanes=[(40.0, -12.0, True)],  # a junction piece 12 m to the side: beyond 10 m
    )
    assert unhindered(lateral, F)[0].tolist() == [True, True, False]


def test_the_anchor_is_the_constant_acceleration_endpoint():
    data = scene(
        [(0.0, 0.0, 0.0, 10.0, "vehicle"), (0.0, 20.0, np.pi / 2, 8.0, "vehicle")],
        accel={1: -2.0},
    )
    anchor = kinematic_anchor(data, F)
    np.testing.assert_allclose(anchor.end[0, 0], [60.0, 0.0], atol=1e-3)
    # braking at 2 m/s^2 from 8 m/s: it stops 16 m on
    np.testing.assert_allclose(anchor.end[0, 1], [0.0, 36.0], atol=1e-3)


def test_who_keeps_going_towards_a_junction():
    data = scene(
        [
            (0.0, 0.0, 0.0, 10.0, "vehicle"),  # 0: steady, a junction 25 m ahead: going
            (0.0, 40.0, 0.0, 10.0, "vehicle"),  # 1: braking at 2.5 m/s^2: may stop
            (0.0, 80.0, 0.0, 4.0, "vehicle"),  # 2: rolling at 4 m/s: may stop
            (0.0, 120.0, 0.0, 10.0, "vehicle"),  # 3: a car ahead of it
            (15.0, 120.5, 0.0, 8.0, "vehicle"),  # 4: 3's leader, going too
            (0.0, 160.0, 0.0, 10.0, "vehicle"),  # 5: no junction: free, not going
        ],
        lanes=[(25.0, y, True) for y in (0.0, 40.0, 80.0, 120.0)],
        accel={1: -2.5},
    )
    anchor = kinematic_anchor(data, F)
    assert anchor.going[0].tolist() == [True, False, False, False, True, False, False]
    assert anchor.free[0].tolist() == [False, False, False, False, False, True, False]
    assert not (anchor.going & anchor.free).any()


def test_a_leader_at_its_followers_pace_is_no_hindrance_under_platoon_only():
    """model.top_mode=platoon: a leader that keeps going at its follower's pace (no slower
    than the follower less LEADER_SLACK) asks it to stop no more than an empty lane; a
    slower leader, a braking one, and every leader under straight_on still do."""
    data = scene(
        [
            (0.0, 0.0, 0.0, 10.0, "vehicle"),  # 0: 20 m behind 1, at its speed
            (20.0, 0.0, 0.0, 10.0, "vehicle"),  # 1: nothing ahead
            (0.0, 40.0, 0.0, 12.0, "vehicle"),  # 2: behind 3, which is 4 m/s slower
            (20.0, 40.0, 0.0, 8.0, "vehicle"),  # 3: nothing ahead
            (0.0, 80.0, 0.0, 10.0, "vehicle"),  # 4: behind 5, which brakes
            (20.0, 80.0, 0.0, 10.0, "vehicle"),  # 5: braking at 2.5 m/s^2
            (0.0, 120.0, 0.0, 10.0, "vehicle"),  # 6: behind 7 (1 m/s slower), a junction on
            (20.0, 120.0, 0.0, 9.0, "vehicle"),  # 7: the junction 30 m ahead
        ],
        lanes=[(50.0, 120.0, True)],
        accel={5: -2.5},
    )
    before, after = kinematic_anchor(data, F), kinematic_anchor(data, F, pace=True)
    assert before.free[0, :8].tolist() == [False, True, False, True, False, True, False, False]
    assert after.free[0, :8].tolist() == [True, True, False, True, False, True, False, False]
    assert before.going[0, :8].tolist() == [False, False, False, False, False, False, False, True]
    assert after.going[0, :8].tolist() == [False, False, False, False, False, False, True, True]
    np.testing.assert_array_equal(before.end, after.end)  # the endpoints are the same
    for how, want in (("straight_on", before), ("kinematic", before), ("platoon", after)):
        got = anchor_for(how, data, F)
        assert (got.free == want.free).all() and (got.going == want.going).all(), how
    assert anchor_for("expected_error", data, F) is None


@settings(max_examples=25, deadline=None)
@given(
    yaw=st.floats(-np.pi, np.pi),
    shift=st.tuples(st.floats(-500, 500), st.floats(-500, 500)),
)
def test_who_is_free_does_not_depend_on_the_frame(yaw, shift):
    """Rotating and shifting the whole scene moves nothing relative to anything else."""
    agents = [
        (0.0, 0.0, 0.0, 10.0, "vehicle"),
        (0.0, 40.0, 0.0, 10.0, "vehicle"),
        (30.0, 40.5, 0.0, 0.0, "vehicle"),
        (0.0, 80.0, 0.3, 12.0, "vehicle"),
    ]
    lanes = [(50.0, 80.0 + 50 * np.tan(0.3), True), (10.0, 0.0, False)]
    c, s = np.cos(yaw), np.sin(yaw)

    def move(x, y):
        return c * x - s * y + shift[0], s * x + c * y + shift[1]

    moved = scene(
        [(*move(x, y), h + yaw, v, t) for x, y, h, v, t in agents],
        [(*move(x, y), j) for x, y, j in lanes],
    )
    base = unhindered(scene(agents, lanes), F)
    assert base[0].tolist() == [True, False, True, False, False]
    np.testing.assert_array_equal(unhindered(moved, F), base)


def _modes() -> np.ndarray:
    """(2, 3, F, 2): two agents' three straight modes ending 30, 45 and 60 m ahead."""
    t = np.arange(1, F + 1) / F
    ends = np.array([30.0, 45.0, 60.0])
    one = np.stack([ends[:, None] * t[None], np.zeros((3, F))], -1)
    return np.stack([one, one])


def test_a_free_agent_gets_the_mode_nearest_its_kinematics_first():
    traj = _modes()
    probs = np.array([[0.5, 0.3, 0.2], [0.45, 0.35, 0.2]])
    anchor = Anchor(end=np.array([[60.0, 0.0], [60.0, 0.0]]), free=np.array([True, False]))
    ranked = rank_top_mode(traj, probs, "kinematic", anchor=anchor)
    assert ranked[0].argmax() == 2  # free: the mode that ends where CV does
    np.testing.assert_allclose(ranked[0], [0.2, 0.3, 0.5])  # two probabilities swapped
    # hindered: the learnt ranking (the central mode under these probabilities)
    np.testing.assert_array_equal(ranked[1], rank_top_mode(traj, probs, "expected_error")[1])
    assert ranked[1].argmax() == 1
    # softmax and the calibrated ranking path give the same choice
    scores = np.log(probs)
    assert probabilities(traj, scores, 1.0, "kinematic", None, anchor)[0].argmax() == 2
    with pytest.raises(ValueError, match="kinematic needs"):
        rank_top_mode(traj, probs, "kinematic")


def _stopping(stop_at: float) -> np.ndarray:
    """(F, 2): from 10 m/s, braking evenly to rest ``stop_at`` m on within 5 s, held."""
    t = np.arange(1, F + 1) * 0.1
    a = 100.0 / (2 * stop_at)
    t_stop = 10.0 / a
    x = np.where(t < t_stop, 10.0 * t - 0.5 * a * t**2, stop_at)
    return np.stack([x, np.zeros(F)], -1)


def test_a_car_that_keeps_going_gets_no_mode_at_rest_first():
    assert comes_to_rest(_stopping(25.0)) and not comes_to_rest(_modes()[0, 0])
    # three modes of one car: at rest 25 m on (the learnt choice), 45 m and 60 m on
    traj = np.stack([_stopping(25.0), _modes()[0, 1], _modes()[0, 2]])[None]
    probs = np.array([[0.7, 0.2, 0.1]])
    end = np.array([[60.0, 0.0]])
    learnt = rank_top_mode(traj, probs, "expected_error")
    assert learnt[0].argmax() == 0

    def top(going, free=False, modes=traj):
        anchor = Anchor(end, np.array([free]), None if going is None else np.array([going]))
        return int(rank_top_mode(modes, probs, "kinematic", anchor=anchor)[0].argmax())

    assert top(None) == top(False) == 0  # not going (or not looked at): the learnt choice
    assert top(True) == 1  # going: the learnt choice among the modes that move
    assert top(True, free=True) == 2  # free as well: the kinematic end, as before
    at_rest = np.stack([_stopping(15.0), _stopping(20.0), _stopping(25.0)])[None]
    assert top(True, modes=at_rest) == rank_top_mode(at_rest, probs, "expected_error")[0].argmax()


def test_the_kinematic_ranking_follows_a_braking_cars_stop_point():
    data = scene([(0.0, 0.0, 0.0, 10.0, "vehicle")], ROAD, accel={0: -2.5})  # stops at 20 m
    anchor = kinematic_anchor(data, F).take((0, slice(0, 1)))
    traj = _modes()[:1]  # (1, 3, F, 2)
    traj = np.concatenate([traj, traj[:, :1] * (20.0 / 30.0)], 1)  # a fourth ends at 20 m
    probs = np.array([[0.1, 0.2, 0.6, 0.1]])
    assert anchor.free.tolist() == [True]
    assert rank_top_mode(traj, probs, "kinematic", anchor=anchor)[0].argmax() == 3


@settings(max_examples=20, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(-50, 50),  # x
            st.floats(-50, 50),  # y
            st.floats(-np.pi, np.pi),  # heading
            # speed, backwards too; not within 0.1 m/s of 0, where float32 rounding
            # decides whether the acceleration applies (it does only moving forwards)
            st.floats(-2.0, 25.0).filter(lambda v: abs(v) > 0.1),
            st.floats(-10.0, 6.0),  # acceleration (beyond the clip both ways)
            st.floats(-2.0, 2.0),  # lateral speed
        ),
        min_size=1,
        max_size=4,
    ),
    st.integers(0, 3),
)
def test_the_anchor_is_where_the_kinematic_decoders_prior_path_ends(agents, unseen):
    """The numpy endpoint (what an artifact ranks with) is the model's own prior path's
    (``model.follow.kinematic_paths``, from ``decoder.kinematic_path``)."""
    from hgcrn_jax.model.follow import kinematic_paths

    data = scene(
        [(x, y, yaw, v, "vehicle") for x, y, yaw, v, _, _ in agents],
        accel={i: a for i, (*_, a, _) in enumerate(agents)},
    )
    for i, (_, _, yaw, _, _, lat) in enumerate(agents):  # a sideways drift beside the heading
        data["agent_state"][0, :, i, 2:4] += lat * np.array([-np.sin(yaw), np.cos(yaw)])
    if unseen < len(agents):  # a step of one agent's history unobserved: no acceleration
        data["agent_disp_valid"][0, 0, unseen, 2] = False
    want = np.asarray(kinematic_paths(data, F))[..., -1, :]
    np.testing.assert_allclose(kinematic_anchor(data, F).end, want, atol=2e-3, rtol=1e-5)


def test_straight_on_gives_a_going_car_on_the_straight_the_mode_of_its_kinematics():
    """Three modes of a car heading +x: straight ending 40 m on (the learnt choice),
    straight ending 58 m on, and a left turn ending at (20, 20); the anchor at (60, 0)."""
    t = np.linspace(0.0, 1.0, 60)[:, None]
    short = np.concatenate([40.0 * t, 0 * t], -1)
    far = np.concatenate([58.0 * t, 0 * t], -1)
    arc = np.linspace(0.0, np.pi / 2, 60)[:, None]
    turn = np.concatenate([20.0 * np.sin(arc), 20.0 * (1 - np.cos(arc))], -1)
    traj = np.stack([short, far, turn])[None]  # (1, 3, 60, 2)
    assert goes_straight(traj).tolist() == [[True, True, False]]
    probs = np.array([[0.6, 0.3, 0.1]])

    def ranked(how, going, end=(60.0, 0.0), p=probs):
        anchor = Anchor(np.array([end]), np.array([False]), np.array([going]))
        return rank_top_mode(traj, p, how, anchor=anchor)

    def top(*args, **kwargs):
        return ranked(*args, **kwargs).argmax(-1).tolist()

    assert top("kinematic", True) == [0]  # the learnt choice, as kinematic ranks it
    assert top("straight_on", True) == [1] and top("straight_on", False) == [0]
    # a top mode that turns stays, even with the anchor nearer the turn's end
    assert top("straight_on", True, end=(20.0, 20.0), p=np.array([[0.1, 0.3, 0.6]])) == [2]
    # the set of probabilities stays
    np.testing.assert_allclose(np.sort(ranked("straight_on", True)), np.sort(probs))
