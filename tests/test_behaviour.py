"""The behaviour suite's logic (hgcrn_jax.behaviour): the hand-made scenes are the AV2
scenarios they claim to be, and each check passes forecasts that do the right thing and
fails forecasts that do not. Whether a trained model passes is measured by
experiments/behaviour.py, not here."""

from __future__ import annotations

import numpy as np
import pytest

from hgcrn_jax import behaviour as bh
from hgcrn_jax.configs import preset
from hgcrn_jax.graph.build import build_graph
from hgcrn_jax.io import av2
from hgcrn_jax.scenario import FOCAL_TRACK, SCORED_TRACK, UNSCORED_TRACK

CASES = {c.name: c for c in bh.suite()}


def _road(case, track: str) -> np.ndarray:
    """A track's positions (T, 2) in the road frame."""
    return bh.POSE.to_local(case.scenario.positions[case.scenario.track_ids.index(track)])


def _speeds(xy: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(xy, axis=0), axis=1) / bh.STEP_S


def _modes(case, *paths, top: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Road-frame paths (F, 2) as a forecast in the city frame, mode ``top`` the most
    probable."""
    traj = bh.POSE.to_city(np.stack(paths))
    prob = np.full(len(paths), 0.5 / max(1, len(paths) - 1))
    prob[top] = 0.5 if len(paths) > 1 else 1.0
    return traj, prob / prob.sum()


def _result(case, traj, prob) -> dict[str, bool]:
    return {o.check: o.passed for o in bh.evaluate(case, traj, prob)}


def test_the_suite_has_every_case_of_the_issue():
    kinds = [c.kind for c in CASES.values()]
    assert [c.params["speed"] for c in CASES.values() if c.kind == "free_road"] == [
        5.0,
        10.0,
        15.0,
        20.0,
        25.0,
    ]
    for kind in ("junction", "braking", "parked", "leader", "platoon"):
        assert kind in kinds
    # every check carries its tolerance in words beside it
    for c in CASES.values():
        assert c.checks and all(ch.tolerance and ch.quantity for ch in c.checks)


@pytest.mark.parametrize("name", list(CASES))
def test_each_scene_is_an_av2_scenario_the_model_can_read(name, tmp_path):
    case = CASES[name]
    scen, lmap = case.scenario, case.lane_map
    scen.validate(name)
    lmap.validate(name)
    assert scen.num_steps == 110 and scen.num_observed == 50 and scen.valid.all()
    assert scen.focal_index == 0 and scen.categories[0] == FOCAL_TRACK
    assert (
        scen.track_ids[scen.av_index] == "AV" and scen.categories[scen.av_index] == UNSCORED_TRACK
    )
    assert case.subject in scen.track_ids
    # categories as the simulator and AV2 give them: scored = dynamic, within 30 m of the AV
    now = scen.num_observed - 1
    for i, t in enumerate(scen.object_types):
        near = np.linalg.norm(scen.positions[i, now] - scen.positions[scen.av_index, now]) < 30
        if i not in (0, scen.av_index):
            scored = t in ("vehicle", "bus", "pedestrian", "cyclist", "motorcyclist") and near
            assert (scen.categories[i] == SCORED_TRACK) == scored, (name, i)
    # velocities and headings agree with the positions (the model reads all three)
    moving = np.linalg.norm(scen.velocities, axis=-1) > 0.5
    d = np.gradient(scen.positions, bh.STEP_S, axis=1)
    assert np.allclose(
        d[:, 1:-1][moving[:, 1:-1]], scen.velocities[:, 1:-1][moving[:, 1:-1]], atol=0.2
    )
    h = np.arctan2(scen.velocities[..., 1], scen.velocities[..., 0])
    assert np.allclose(np.cos(h - scen.headings)[moving], 1.0, atol=1e-6)
    # every lane segment has boundaries a lane width apart, and mark types
    for seg in lmap.lane_segments.values():
        w = np.linalg.norm(seg.left_boundary[:, :2] - seg.right_boundary[:, :2], axis=1)
        assert np.allclose(w, bh.LANE_WIDTH) and seg.lane_type == "VEHICLE"
    assert lmap.drivable_areas
    # the standard model's graph builds from it, and it survives the AV2 files
    arrays, stats = build_graph(scen, lmap, preset("standard").graph, source=name)
    assert stats.agents == scen.num_tracks and stats.lanes > 0
    assert not any(stats.truncated.values())
    av2.write_scenario_dir(scen, lmap, tmp_path)
    back, back_map = av2.read_scenario_dir(tmp_path / scen.scenario_id)
    assert back.track_ids == scen.track_ids and np.allclose(back.positions, scen.positions)
    assert set(back_map.lane_segments) == set(lmap.lane_segments)


@pytest.mark.parametrize("v", bh.FREE_ROAD_SPEEDS)
def test_free_road_scenes_hold_a_steady_speed_with_no_junction(v):
    case = CASES[f"free_road_{v:g}"]
    xy = _road(case, "100001")
    assert np.allclose(_speeds(xy), v, atol=0.02)  # history and truth
    assert np.allclose(xy[:, 1], -bh.LANE_WIDTH / 2, atol=1e-3)  # on its lane's centre
    assert np.allclose(xy[49], [0.0, -bh.LANE_WIDTH / 2], atol=1e-3)
    assert not any(s.is_intersection for s in case.lane_map.lane_segments.values())
    # the road runs on past the truth's end and back past the history's start
    ends = np.concatenate(
        [bh.POSE.to_local(s.centerline[:, :2]) for s in case.lane_map.lane_segments.values()]
    )
    assert ends[:, 0].max() >= xy[-1, 0] + 50 and ends[:, 0].min() <= xy[0, 0] - 50
    # nothing else moves in the focal car's lane ahead of it
    for tid in case.scenario.track_ids[1:]:
        other = _road(case, tid)
        ahead = (other[:, 0] > xy[:, 0]) & (np.abs(other[:, 1] - xy[:, 1]) < bh.LANE_WIDTH / 2)
        assert not ahead.any(), tid


@pytest.mark.parametrize("v", bh.JUNCTION_SPEEDS)
def test_junction_scenes_have_a_straight_through_lane_ahead(v):
    case = CASES[f"junction_{v:g}"]
    lmap = case.lane_map
    xy = _road(case, "100001")
    assert np.allclose(_speeds(xy), v, atol=0.02)
    inter = [s for s in lmap.lane_segments.values() if s.is_intersection]
    assert len(inter) == 12  # four arms, three ways out of each
    # the focal lane's last segment before the junction leads straight through it
    here = bh.POSE.to_city(np.array([[case.params["junction_entry_m"] - 1.0, -bh.LANE_WIDTH / 2]]))
    seg = min(
        lmap.lane_segments.values(),
        key=lambda s: np.linalg.norm(s.centerline[:, :2] - here, axis=1).min(),
    )
    outs = [lmap.lane_segments[i] for i in seg.successors]
    assert len(outs) == 3 and all(o.is_intersection for o in outs)
    heads = []
    for o in outs:
        c = bh.POSE.to_local(o.centerline[:, :2])
        heads.append(np.degrees(np.arctan2(*(c[-1] - c[-2])[::-1])))
    assert np.allclose(sorted(heads), [-90.0, 0.0, 90.0], atol=6.0)  # right, straight, left
    # the junction is within the model's lane radius and the car reaches it in 2.5 s
    assert case.params["junction_entry_m"] == pytest.approx(2.5 * v)
    assert case.params["junction_entry_m"] < preset("standard").graph.lane_radius
    # the only other agent is the AV, behind
    for tid, t in zip(case.scenario.track_ids[1:], case.scenario.object_types[1:]):
        if t == "vehicle":
            assert tid == "AV" and (_road(case, tid)[:, 0] < xy[:, 0]).all()


def test_braking_scenes_brake_steadily_and_the_stop_point_is_kinematic():
    for v0, a in bh.BRAKING:
        case = CASES[f"braking_{v0:g}_{a:g}"]
        xy = _road(case, "100001")
        v = _speeds(xy[:50])
        assert np.allclose(v[:28], v0, atol=0.02)  # cruising, then braking for 2 s
        assert np.polyfit(np.arange(15) * bh.STEP_S, v[-15:], 1)[0] == pytest.approx(-a, abs=0.05)
        v_now, a_fit, stop = bh.kinematic_stop(xy[:50])
        assert v_now == pytest.approx(v0 - a * bh.BRAKE_FOR_S, abs=0.05)
        assert a_fit == pytest.approx(a, abs=0.05)
        assert stop == pytest.approx(v_now**2 / (2 * a), rel=0.01)
        assert v_now / a < bh.HORIZON_S  # it stops within the 6 s
        # the truth stops there
        assert xy[-1, 0] - xy[49, 0] == pytest.approx(stop, rel=0.02)
    # a steady track has no stop point
    assert bh.kinematic_stop(np.stack([np.arange(50.0), np.zeros(50)], -1))[2] == np.inf


def test_the_parked_car_stands_at_the_curb_and_the_leader_is_slower_ahead():
    case = CASES["parked"]
    car = _road(case, "100002")
    assert np.linalg.norm(car - car.mean(0), axis=1).max() < 0.2  # tracking noise only
    # at the curb: beside the lane, clear of it by more than half a car's width
    assert -bh.LANE_WIDTH - 1.5 < car[:, 1].mean() < -bh.LANE_WIDTH / 2 - bh.CAR_WIDTH / 2
    assert case.scenario.categories[case.scenario.track_ids.index("100002")] == SCORED_TRACK
    for v_f, v_l, gap in bh.LEADERS:
        case = CASES[f"leader_{v_f:g}_{v_l:g}"]
        fol, lead = _road(case, "100001"), _road(case, "100002")
        assert np.allclose(_speeds(fol[:50]), v_f, atol=0.02)
        assert np.allclose(_speeds(lead), v_l, atol=0.02)
        assert lead[49, 0] - fol[49, 0] == pytest.approx(gap, abs=0.01)
        assert np.allclose(lead[:, 1], fol[:, 1], atol=2e-3)  # the same lane
        # at a steady speed the follower would run into the leader within the 6 s
        assert gap - (v_f - v_l) * bh.HORIZON_S < bh.LEADER_GAP


def test_the_ground_truth_passes_every_check_and_cv_fails_only_the_braking_and_leader_cases():
    """Constant velocity is right for the steady cases (a platoon's leader keeps going, so
    its follower's CV stays a headway behind it) and wrong for the braking ones."""
    for case in CASES.values():
        truth = bh.ground_truth(case)
        oracle = np.stack([truth] + [truth + [0.0, 0.2 * k] for k in range(1, 6)])
        assert all(_result(case, oracle, np.full(6, 1 / 6)).values()), case.name
    cv = {(o.case, o.check): o.passed for o in bh.run_suite(bh.constant_velocity_forecasts)}
    for (name, check), ok in cv.items():
        kind = CASES[name].kind
        if kind in ("free_road", "junction", "parked", "platoon"):
            assert ok, (name, check)
        if kind in ("braking", "leader"):
            assert not ok, (name, check)


@pytest.mark.parametrize("v", bh.PLATOON_SPEEDS)
def test_a_platoon_keeps_going_behind_its_leader_and_braking_for_it_fails(v):
    """The issue's failure in a hand-made scene: a car at a steady v behind a leader that
    keeps going at v, two seconds ahead; a top mode that brakes behind the leader fails,
    on the free road and at the junction, and a mode through the leader fails."""
    t = np.arange(1, 61) * bh.STEP_S
    y = -bh.LANE_WIDTH / 2
    for name in (f"platoon_{v:g}", f"platoon_junction_{v:g}"):
        case = CASES[name]
        fol, lead = _road(case, "100001"), _road(case, "100002")
        assert np.allclose(_speeds(fol), v, atol=0.02) and np.allclose(_speeds(lead), v, atol=0.02)
        assert lead[49, 0] - fol[49, 0] == pytest.approx(bh.PLATOON_HEADWAY_S * v, abs=0.01)
        assert np.allclose(lead[:, 1], y, atol=1e-3) and np.allclose(fol[:, 1], y, atol=1e-3)
        junction = any(s.is_intersection for s in case.lane_map.lane_segments.values())
        assert junction is name.startswith("platoon_junction")
        truth = bh.POSE.to_local(bh.ground_truth(case))
        assert all(_result(case, *_modes(case, truth)).values())
        # brakes to a stop behind the leader's position now: fails
        stop = lead[49, 0] - bh.CAR_LENGTH
        brake = np.stack([stop * np.minimum(t / 4.0, 1.0), np.full(60, y)], -1)
        res = _result(case, *_modes(case, brake, truth))
        kept_going = case.checks[0].name  # the distance on the free road, the exit at a junction
        assert not res[kept_going], (name, res)
        # the truth on top and the braking mode beside it: passes
        assert all(_result(case, *_modes(case, brake, truth, truth + [0, 0.3], top=1)).values())
    # a mode that catches up with the leader (1.5 x its speed) runs through it
    case = CASES[f"platoon_{v:g}"]
    truth = bh.POSE.to_local(bh.ground_truth(case))
    fast = np.stack([1.5 * v * t, np.full(60, y)], -1)
    assert not _result(case, *_modes(case, truth, fast))["no mode through the leader"]


def test_the_free_road_checks_fail_a_braking_top_mode_and_modes_off_the_road():
    case = CASES["free_road_10"]
    truth = bh.POSE.to_local(bh.ground_truth(case))
    t = np.arange(1, 61) * bh.STEP_S
    y = -bh.LANE_WIDTH / 2
    # the failure the issue reports: the top mode brakes to a stop 40 m ahead
    brake = np.stack([40.0 * np.minimum(t / 6.0 * 2 - (t / 6.0) ** 2, 1.0), np.full(60, y)], -1)
    traj, prob = _modes(case, brake, truth, truth + [0, 0.5], top=0)
    res = _result(case, traj, prob)
    assert not res["top mode distance"] and res["every mode on the road"]
    assert res["every mode ahead"]
    # the same modes with the truth on top pass
    assert all(_result(case, *_modes(case, brake, truth, truth + [0, 0.5], top=1)).values())
    # ±10 %: 65 m passes, 67 m does not
    for dist, ok in ((65.0, True), (67.0, False)):
        path = np.stack([dist * t / 6.0, np.full(60, y)], -1)
        assert _result(case, *_modes(case, path))["top mode distance"] is ok
    # a mode onto the sidewalk (or over the far curb), or one that reverses, fails
    for off in (-2.0, 5.5):
        side = truth.copy()
        side[-10:, 1] = y + off
        assert not _result(case, *_modes(case, truth, side))["every mode on the road"]
    back = np.stack([-5.0 * t / 6.0, np.full(60, y)], -1)
    assert not _result(case, *_modes(case, truth, back))["every mode ahead"]


def test_the_junction_check_wants_the_top_mode_past_the_exit():
    case = CASES["junction_10"]
    y, entry = -bh.LANE_WIDTH / 2, case.params["junction_entry_m"]
    exit_at = case.params["junction_exit_m"]
    t = np.arange(1, 61) * bh.STEP_S
    truth = bh.POSE.to_local(bh.ground_truth(case))
    check = "top mode through the junction"
    assert _result(case, *_modes(case, truth))[check]
    # stops at the junction's entry, or in the middle of it: fails
    for stop in (entry - 2.0, (entry + exit_at) / 2):
        path = np.stack([stop * np.minimum(t / 4.0, 1.0), np.full(60, y)], -1)
        assert not _result(case, *_modes(case, path, truth))[check], stop
    # turns right and leaves on the south arm: goes through
    centre = entry + bh.JUNCTION_HALF
    right = np.concatenate(
        [
            np.stack([np.linspace(1.0, centre - 8.0, 30), np.full(30, y)], -1),
            np.stack([np.full(30, centre - bh.LANE_WIDTH / 2), np.linspace(-12.0, -25.0, 30)], -1),
        ]
    )
    assert _result(case, *_modes(case, right))[check]
    # ends past the junction but off every lane (in a field): fails
    field = truth + [0.0, -20.0]
    assert not _result(case, *_modes(case, field))[check]


def test_the_braking_parked_and_leader_checks_tell_right_from_wrong():
    t = np.arange(1, 61) * bh.STEP_S
    y = -bh.LANE_WIDTH / 2
    case = CASES["braking_15_2.5"]
    stop = case.params["stop_m"]
    check = "top mode stop point"
    for dist, ok in (
        (stop * 1.15, True),
        (stop * 0.85, True),
        (stop * 1.3, False),
        (stop * 0.6, False),
    ):
        path = np.stack([dist * np.minimum(t / 4.0, 1.0), np.full(60, y)], -1)
        assert _result(case, *_modes(case, path))[check] is ok, dist
    cv = np.stack([10.0 * t, np.full(60, y)], -1)  # keeps going: no stop
    assert not _result(case, *_modes(case, cv))[check]

    case = CASES["parked"]
    where = np.asarray(case.params["stands_at"])
    still = np.repeat(where[None], 60, 0) + [0.3, 0.0]
    drift = where + np.stack([1.5 * t / 6.0, np.zeros(60)], -1)
    assert _result(case, *_modes(case, still, drift))["top mode stays parked"]
    assert not _result(case, *_modes(case, drift, still))["top mode stays parked"]

    case = CASES["leader_12_8"]
    check = "no mode through the leader"
    lead = _road(case, "100002")[50:]
    behind = lead - [bh.LEADER_GAP + 1.0, 0.0]
    assert _result(case, *_modes(case, behind))[check]
    # any mode that runs into the leader fails, the top one or not
    into = np.stack([12.0 * t, np.full(60, y)], -1)
    assert not _result(case, *_modes(case, behind, into, top=0))[check]
    # overtaking in the other lane does not pass through it
    past = into + [0.0, bh.LANE_WIDTH]
    assert _result(case, *_modes(case, behind, past))[check]


def test_run_suite_scores_the_subject_of_each_case():
    seen = []

    def forecast(scen, lmap):
        seen.append(scen.scenario_id)
        return bh.constant_velocity_forecasts(scen, lmap)

    out = bh.run_suite(forecast)
    assert len(seen) == len(CASES) and len(set(seen)) == len(CASES)
    assert len(out) == sum(len(c.checks) for c in CASES.values())
    # the parked car's forecast is scored, not the focal car's driving past it
    parked = [o for o in out if o.case == "parked"][0]
    assert parked.measured < 10.0
    # a forecaster that leaves out the subject is a KeyError, not a silent pass
    with pytest.raises(KeyError):
        bh.run_suite(lambda s, m: {"AV": bh.constant_velocity_forecasts(s)["AV"]})
