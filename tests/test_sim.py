"""The SUMO-based dataset: AV2 format, physical plausibility, maps, determinism, resume."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hgcrn_jax.io import av2
from hgcrn_jax.scenario import FOCAL_TRACK
from hgcrn_jax.sim.network import lane_type_of, offset_polyline, permissions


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
        assert set(scen.object_types) <= {"vehicle", "bus", "motorcyclist", "cyclist", "pedestrian"}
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
                av2.resample_polyline(seg.centerline[:, :2], 200)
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
    from hgcrn_jax.sim.run import simulate
    from hgcrn_jax.sim.scenarios import WindowConfig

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
    monkeypatch.setitem(job.SPLIT_NETWORKS, "test", ("braunschweig",))
    n = min(3, len(res.scenarios))
    m1 = job.make_split("test", n, tmp_path, tmp_path / "work", 33.0, 1, 0, None)
    assert m1["count"] == n and len(calls) == 1
    m2 = job.make_split("test", n, tmp_path, tmp_path / "work", 33.0, 1, 0, None)
    assert m2["count"] == n and len(calls) == 1, "a finished run was simulated again"
    assert len(av2.list_scenario_dirs(tmp_path / "test")) == n


def test_failed_run_is_skipped_and_listed(tmp_path, monkeypatch):
    import data_prep.simulate as job

    def broken(network, seed, work, seconds, window=None):
        raise RuntimeError("sumo failed (exit 1)")

    monkeypatch.setattr(job, "simulate", broken)
    monkeypatch.setattr(job, "sumo_version", lambda: "test")
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(job.SPLIT_NETWORKS, "test", ("braunschweig",))
        m = job.make_split("test", 2, tmp_path, tmp_path / "work", 33.0, 1, 0, None)
    assert m["count"] == 0
    assert m["skipped"] and "sumo failed" in m["skipped"][0]["reason"]
