"""The SUMO-based dataset: AV2 format, physical plausibility, maps, determinism, resume."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from data_prep.sim.network import lane_type_of, offset_polyline, permissions
from hgcrn_jax.geometry import resample_polyline
from hgcrn_jax.io import av2
from hgcrn_jax.scenario import FOCAL_TRACK


def _written(tiny_sim, tmp_path, n=8):
    res, _ = tiny_sim
    return [av2.write_scenario_dir(s.scenario, s.lane_map, tmp_path) for s in res.scenarios[:n]]


def test_simulated_scenarios_read_through_the_av2_reader(tiny_sim, tmp_path):
    res, _ = tiny_sim
    for sim, d in zip(res.scenarios, _written(tiny_sim, tmp_path)):
        scen, lmap = av2.read_scenario_dir(d)
        assert scen.num_steps == 110 and scen.num_observed == 50
        assert scen.categories[scen.focal_index] == FOCAL_TRACK
        assert scen.track_ids.count("AV") == 1
        assert set(scen.object_types) <= {
            "vehicle",
            "bus",
            "motorcyclist",
            "cyclist",
            "pedestrian",
            "static",
            "background",
            "riderless_bicycle",
        }
        np.testing.assert_array_equal(scen.positions, sim.scenario.positions)
        assert len(lmap.lane_segments) == len(sim.lane_map.lane_segments) > 0


def test_simulated_motion_is_physically_plausible(tiny_sim):
    res, _ = tiny_sim
    for sim in res.scenarios:
        s = sim.scenario
        v = s.valid
        ok = v[:, 1:] & v[:, :-1]
        step = np.linalg.norm(np.diff(s.positions, axis=1), axis=2)
        assert step[ok].max() <= 7.0
        assert np.linalg.norm(s.velocities, axis=2)[v].max() <= 60.0
        # the heading agrees with the direction of motion for moving vehicles
        vehicle = np.isin(np.array(s.object_types), ["vehicle", "bus", "motorcyclist"])
        moving = ok & (step > 0.5) & vehicle[:, None]
        d = np.diff(s.positions, axis=1)
        motion = np.arctan2(d[..., 1], d[..., 0])
        err = np.abs((motion - s.headings[:, 1:] + np.pi) % (2 * np.pi) - np.pi)
        if moving.any():
            assert np.percentile(err[moving], 99) < 0.35


def test_focal_agents_drive_on_lanes(tiny_sim):
    res, _ = tiny_sim
    shares = []
    for sim in res.scenarios:
        pts = np.concatenate(
            [
                resample_polyline(seg.centerline[:, :2], 200)
                for seg in sim.lane_map.lane_segments.values()
            ]
        )
        dist, _ = cKDTree(pts).query(sim.scenario.positions[sim.scenario.focal_index])
        shares.append(np.mean(dist < 2.0))
    assert np.mean(shares) >= 0.95


def test_maps_are_consistent(tiny_sim):
    res, net = tiny_sim
    full = net.lane_map.lane_segments
    for sim in res.scenarios:
        lanes = sim.lane_map.lane_segments
        for seg in lanes.values():
            for other in (*seg.successors, *seg.predecessors):
                assert other in lanes or other in full  # exists, or left the crop
            for nb in (seg.left_neighbor_id, seg.right_neighbor_id):
                assert nb is None or nb in full
        for seg in full.values():
            for s2 in seg.successors:
                assert seg.id in full[s2].predecessors


def test_the_generated_quarter_is_built_the_same_with_its_speeds(sumo_available, tmp_path):
    """The free_roads mix's generated network: netgenerate builds it the same way twice
    (its seed is one of its arguments), main roads (the highest priority) at 50 km/h and
    the streets at 30 km/h, priority junctions without a signal, and once prepared it
    reads as lane segments with intersections."""
    import xml.etree.ElementTree as ET

    from data_prep.sim.catalog import MIXES, NETWORKS
    from data_prep.sim.network import read_network
    from data_prep.sim.traffic import prepare_network

    net = NETWORKS["tempo30_quarter"]
    assert all("tempo30_quarter" not in m for m in MIXES["default"].values())
    free = MIXES["free_roads"]
    assert "tempo30_quarter" in free["train"]
    assert sum(free["train"].values()) == pytest.approx(1.0)
    assert all(free[s] == MIXES["default"][s] for s in ("val", "test"))  # the same scenes
    a, b = net.source(tmp_path / "a"), net.source(tmp_path / "b")
    assert a.read_bytes() == b.read_bytes() and net.source(tmp_path / "a") == a
    root = ET.parse(a).getroot()
    speeds = {}
    for edge in root.iter("edge"):
        if edge.get("function") is None:  # a road, not a junction, crossing or walkway
            for lane in edge.iter("lane"):
                speeds.setdefault(int(edge.get("priority")), set()).add(lane.get("speed"))
    assert speeds[3] == {"13.89"} and speeds[1] == speeds[2] == {"8.33"}
    kinds = {j.get("type") for j in root.iter("junction")} - {"internal", "dead_end"}
    assert kinds == {"priority"}
    lmap = read_network(prepare_network(a, tmp_path / "quarter.net.xml")).lane_map
    inter = [s.is_intersection for s in lmap.lane_segments.values()]
    assert any(inter) and not all(inter)
    assert net.file_name().startswith("netgenerate --rand")


def test_boundaries_are_offset_by_half_the_width():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    np.testing.assert_allclose(offset_polyline(line, 1.6)[:, 1], 1.6)
    np.testing.assert_allclose(offset_polyline(line, -1.6)[:, 1], -1.6)


def test_lane_types_from_permissions():
    assert lane_type_of(permissions(None, "pedestrian bicycle")) == "VEHICLE"
    assert lane_type_of(permissions("delivery bicycle pedestrian", None)) == "VEHICLE"  # service
    assert lane_type_of(permissions("bus", None)) == "BUS"
    assert lane_type_of(permissions("bicycle", None)) == "BIKE"
    assert lane_type_of(permissions("pedestrian", None)) is None
    assert lane_type_of(permissions("tram rail_urban", None)) is None


def _digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_same_seed_gives_identical_bytes(tiny_sim, tmp_path):
    from data_prep.sim.run import simulate
    from data_prep.sim.scenarios import WindowConfig

    res, _ = tiny_sim
    again = simulate(
        "braunschweig", 7, tmp_path / "w", sim_seconds=33.0, window=WindowConfig(warmup_s=40.0)
    )
    a, b = tmp_path / "a", tmp_path / "b"
    for sim in res.scenarios:
        av2.write_scenario_dir(sim.scenario, sim.lane_map, a)
    for sim in again.scenarios:
        av2.write_scenario_dir(sim.scenario, sim.lane_map, b)
    assert _digest(a) == _digest(b) and len(_digest(a)) == 2 * len(res.scenarios)


def test_split_resumes_without_simulating_again(tiny_sim, tmp_path, monkeypatch):
    import data_prep.simulate as job

    res, _ = tiny_sim
    calls = []

    def fake_simulate(network, seed, work, seconds, window=None):
        calls.append((network, seed))
        return res

    monkeypatch.setattr(job, "simulate", fake_simulate)
    monkeypatch.setitem(job.MIXES["default"], "test", {"braunschweig": 1.0})
    n = min(3, len(res.scenarios))
    m1 = job.make_split("test", n, tmp_path, tmp_path / "work", 33.0, 1, 0, None)
    assert m1["count"] == n and len(calls) == 1
    m2 = job.make_split("test", n, tmp_path, tmp_path / "work", 33.0, 1, 0, None)
    assert m2["count"] == n and len(calls) == 1, "a finished run was simulated again"
    assert len(av2.list_scenario_dirs(tmp_path / "test")) == n


def test_a_rerun_with_other_settings_simulates_again_and_keeps_only_its_scenes(
    tiny_sim, tmp_path, monkeypatch
):
    """A finished run is reused only under the settings it was simulated with, and the
    split folder ends holding exactly the scenarios the manifest counts."""
    import data_prep.simulate as job

    res, _ = tiny_sim
    calls = []

    def fake_simulate(network, seed, work, seconds, window=None):
        calls.append(seconds)
        return res

    monkeypatch.setattr(job, "simulate", fake_simulate)
    monkeypatch.setitem(job.MIXES["default"], "test", {"braunschweig": 1.0})
    n = min(3, len(res.scenarios))
    assert n >= 2, "the tiny simulation has too few scenarios for this test"
    work = tmp_path / "work"
    m = job.make_split("test", n, tmp_path, work, 33.0, 1, 0, None)
    assert m["run_settings"]["sim_seconds"] == 33.0 and len(calls) == 1
    # the numeric libraries it was made with, which a differing split can be traced to
    assert m["packages"]["numpy"] == np.__version__ and m["packages"]["python"]
    # other run length: the marker's scenarios are not this run's
    m = job.make_split("test", n, tmp_path, work, 40.0, 1, 0, None)
    assert calls == [33.0, 40.0] and m["run_settings"]["sim_seconds"] == 40.0
    # a smaller split reuses the run but leaves no folder beyond its count
    m = job.make_split("test", n - 1, tmp_path, work, 40.0, 1, 0, None)
    assert len(calls) == 2 and m["count"] == n - 1
    assert len(av2.list_scenario_dirs(tmp_path / "test")) == n - 1
    # so is the simulation code: another driver model simulates the run again
    edited = tmp_path / "sim_code"
    edited.mkdir()
    for f in Path(job.sim_package.__file__).parent.glob("*.py"):
        (edited / f.name).write_bytes(f.read_bytes())
    (edited / "traffic.py").write_text((edited / "traffic.py").read_text() + "\n# edited\n")
    before = job.run_settings(40.0, 120.0)
    monkeypatch.setattr(job.sim_package, "__file__", str(edited / "__init__.py"))
    assert job.run_settings(40.0, 120.0)["sim_code"] != before["sim_code"]
    m = job.make_split("test", n - 1, tmp_path, work, 40.0, 1, 0, None)
    assert len(calls) == 3 and m["count"] == n - 1


def test_runs_of_one_batch_write_in_the_workers_and_the_split_takes_a_prefix(
    tiny_sim, tmp_path, monkeypatch
):
    """Two runs of one network share a batch, each writing up to the need before it: the
    second's scenarios beyond the split's count are removed, its invalid scenario is not
    listed (the split never reached it), the first's is; a rerun simulates nothing."""
    import dataclasses

    import data_prep.simulate as job
    from data_prep.sim.run import RunResult

    res, _ = tiny_sim
    base = job.SPLIT_SEED_BASE["test"]

    def scenes(seed: int, invalid_first: bool, n: int) -> list:
        out = []
        for i in range(n):
            sim = res.scenarios[i % len(res.scenarios)]
            sid = f"fake-{seed}-{i}"
            scen = dataclasses.replace(sim.scenario, scenario_id=sid)
            if invalid_first and i == 0:
                scen = dataclasses.replace(scen, focal_index=len(scen.track_ids) + 5)
            out.append(dataclasses.replace(sim, scenario=scen))
        return out

    plan = {base: (False, 1), base + 1: (True, 4), base + 2: (True, 3)}
    calls = []

    def fake_simulate(network, seed, work, seconds, window=None):
        calls.append(seed)
        return RunResult(network, seed, scenes(seed, *plan[seed]), {"agents": 1})

    monkeypatch.setattr(job, "simulate", fake_simulate)
    monkeypatch.setitem(job.MIXES["default"], "test", {"braunschweig": 1.0})
    m = job.make_split("test", 3, tmp_path, tmp_path / "work", 33.0, 2, 0, None)
    assert calls == [base, base + 1, base + 2], "the second batch holds two runs"
    dirs = sorted(d.name for d in av2.list_scenario_dirs(tmp_path / "test"))
    assert dirs == [f"fake-{base}-0", f"fake-{base + 1}-1", f"fake-{base + 1}-2"]
    assert m["count"] == 3 and [r["scenarios"] for r in m["runs"]] == [1, 2, 0]
    assert (
        m["skipped"] == [{"scenario": f"fake-{base + 1}-0", "reason": m["skipped"][0]["reason"]}]
        and "focal index" in m["skipped"][0]["reason"]
    )
    again = job.make_split("test", 3, tmp_path, tmp_path / "work", 33.0, 2, 0, None)
    assert len(calls) == 3 and again["count"] == 3
    assert sorted(d.name for d in av2.list_scenario_dirs(tmp_path / "test")) == dirs


def test_failed_run_is_skipped_and_listed(tmp_path, monkeypatch):
    import data_prep.simulate as job

    def broken(network, seed, work, seconds, window=None):
        raise RuntimeError("sumo failed (exit 1)")

    monkeypatch.setattr(job, "simulate", broken)
    monkeypatch.setattr(job, "sumo_version", lambda: "test")
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(job.MIXES["default"], "test", {"braunschweig": 1.0})
        m = job.make_split("test", 2, tmp_path, tmp_path / "work", 33.0, 1, 0, None)
    assert m["count"] == 0
    assert m["skipped"] and "sumo failed" in m["skipped"][0]["reason"]


def test_the_map_crop_covers_every_preset_and_leaks_no_future(tiny_sim):
    """The scenario map holds exactly the lane nodes the full network has within each
    preset's lane radius (so the crop loses nothing), and no lane known only from where
    the focal agent will drive."""
    from data_prep.sim.network import INDEX_SPACING
    from data_prep.sim.scenarios import WindowConfig
    from hgcrn_jax.configs import PRESETS
    from hgcrn_jax.graph.frame import focal_frame
    from hgcrn_jax.graph.lanes import lane_nodes

    res, net = tiny_sim
    radius = WindowConfig().map_radius
    assert all(radius >= c.graph.lane_radius + INDEX_SPACING for c in PRESETS.values())
    for sim in res.scenarios[:6]:
        s = sim.scenario
        obs = s.num_observed
        frame = focal_frame(s.positions, s.headings, s.focal_index, obs - 1)
        for cfg in {c.graph.lane_radius: c.graph for c in PRESETS.values()}.values():
            a = lane_nodes(sim.lane_map, frame, cfg.lane_radius, cfg.lane_spacing)
            b = lane_nodes(net.lane_map, frame, cfg.lane_radius, cfg.lane_spacing)
            assert a.num == b.num
            np.testing.assert_allclose(np.sort(a.mid, 0), np.sort(b.mid, 0))
        # every map lane comes near the observed history; none only near the future
        history = s.positions[s.focal_index, :obs]
        near_history = net.lanes_near(history, radius)
        assert set(sim.lane_map.lane_segments) <= near_history
        future_only = net.lanes_near(s.positions[s.focal_index, obs:], 20.0) - near_history
        assert not future_only & set(sim.lane_map.lane_segments)


def test_drivers_follow_published_parameters_and_drive_smoothly(tiny_sim, tmp_path):
    from data_prep.sim.traffic import write_vtypes

    write_vtypes(tmp_path / "v.xml")
    text = (tmp_path / "v.xml").read_text()
    assert text.count('carFollowModel="EIDM"') == 5 and 'sigma="0.5"' not in text
    assert 'desiredMaxSpeed="1.34"' in text  # pedestrians walk at Weidmann's 1.34 m/s
    res, _ = tiny_sim
    jerk = []
    for sim in res.scenarios:
        s = sim.scenario
        v = np.linalg.norm(s.velocities[s.focal_index], axis=1)
        jerk.append(np.abs(np.diff(v, 2)) / 0.01)
    assert np.mean(np.concatenate(jerk)) < 3.0  # Krauss with sigma 0.5 gave ~7 m/s^3


def test_parked_cars_stand_beside_the_road_and_statics_on_the_sidewalk(tiny_sim):
    from data_prep.sim.roadside import place

    _, net = tiny_sim
    a, b = place(net, 3), place(net, 3)
    np.testing.assert_array_equal(a.xy, b.xy)  # deterministic for the seed
    assert not np.array_equal(place(net, 4).xy, a.xy)
    pts = np.concatenate(
        [
            resample_polyline(seg.centerline[:, :2], 100)
            for seg in net.lane_map.lane_segments.values()
        ]
    )
    dist, _ = cKDTree(pts).query(a.xy)
    kinds = np.array(a.av2_type)
    parked = dist[kinds == "vehicle"]
    assert len(parked) > 10
    # beside the rightmost lane: off its centerline by about half a lane and half a car
    assert parked.min() > 2.0 and np.median(parked) < 4.0
    assert set(kinds) <= {"vehicle", "static", "background", "riderless_bicycle"}


def test_focal_mining_prefers_turns_junctions_and_lane_changes():
    from data_prep.sim.scenarios import Window, interest

    T, obs = 110, 50
    t = np.arange(T) * 0.1
    straight = np.stack([10 * t, np.zeros(T)], -1)
    ang = np.linspace(0, np.pi / 2, T)
    turn = np.stack([20 * np.sin(ang), 20 * (1 - np.cos(ang))], -1)
    xy = np.stack([straight, turn])
    heading = np.stack([np.zeros(T), ang])
    speed = np.full((2, T), 10.0)
    lanes = np.zeros((2, T), np.int64)
    lanes[1, 40:60] = 1  # through a junction lane
    win = Window(0, np.arange(2), xy, heading, speed, np.ones((2, T), bool), lanes)
    score, parts = interest(
        win, np.array([False, True]), np.array(["e1", ":j"]), np.array(["car", "car"]), obs
    )
    assert score[1] > score[0] + 1.5
    assert parts["turn"][1] == 1.0 and parts["junction"][1] == 1.0 and parts["turn"][0] == 0.0


@pytest.mark.slow
def test_the_dataset_is_the_same_whatever_the_hash_seed_workers_and_load(sumo_available, tmp_path):
    """Two simulations of one small configuration in separate processes, with other hash
    seeds, worker counts and a busy process beside the second: every file is the same, and
    so are the manifests' fingerprints (which change with any scenario file)."""
    from data_prep import check_determinism as dc

    sim_args = ["--train", "2", "--val", "0", "--test", "0"]
    sim_args += ["--sim-seconds", "25", "--warmup-seconds", "40"]
    copies = (dc.Copy(hash_seed=1, workers=2), dc.Copy(hash_seed=2, workers=1, load=True))
    differ, prints = dc.check(tmp_path, sim_args, copies, log=lambda _: None)
    assert differ == []
    assert prints["copy1"] == prints["copy2"] and prints["copy1"]["train"]
    assert set(prints["copy1"]) == {"train"}  # no empty val/test split was written
    # the fingerprint sees one changed byte of one scenario file
    victim = next((tmp_path / "copy2" / "train").glob("*/scenario_*.parquet"))
    victim.write_bytes(victim.read_bytes()[:-1] + b"\0")
    from hgcrn_jax.fingerprint import files_fingerprint
    from hgcrn_jax.io.av2 import list_scenario_dirs

    split = tmp_path / "copy2" / "train"
    assert files_fingerprint(list_scenario_dirs(split), split) != prints["copy1"]["train"]
    assert dc.compare(tmp_path / "copy1", tmp_path / "copy2") == [
        str(victim.relative_to(tmp_path / "copy2"))
    ]
