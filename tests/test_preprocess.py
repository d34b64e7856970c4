"""Sharded preprocessing: round trip, identical bytes, resume, skipped inputs, job arrays."""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

import data_prep.preprocess as prep
from hgcrn_jax import schema
from hgcrn_jax.config import preset
from hgcrn_jax.errors import SchemaMismatchError
from hgcrn_jax.graph.build import build_graph
from hgcrn_jax.io import av2
from hgcrn_jax.shards import load_split, read_shard

CFG = preset("tiny")


@pytest.fixture
def split(av2_sample_dir, tmp_path):
    """A split of 5 scenarios (copies of the real sample under new ids) in tmp."""
    scen, lmap = av2.read_scenario_dir(av2_sample_dir)
    d = tmp_path / "raw" / "val"
    for i in range(5):
        av2.write_scenario_dir(replace(scen, scenario_id=f"scene-{i}"), lmap, d)
    return d


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_shards_round_trip_and_bytes_are_identical(split, tmp_path):
    out1, out2 = tmp_path / "p1", tmp_path / "p2"
    m = prep.preprocess_split(split, out1, CFG, shard_size=2, workers=1)
    prep.preprocess_split(split, out2, CFG, shard_size=2, workers=1)
    assert m["count"] == 5 and m["shards"] == [
        "shard_00000.npz",
        "shard_00001.npz",
        "shard_00002.npz",
    ]
    for name in m["shards"]:
        assert _digest(out1 / name) == _digest(out2 / name)
    data = load_split(out1, CFG.graph, CFG.graph_hash())
    scen, lmap = av2.read_scenario_dir(split / "scene-3")
    direct, _ = build_graph(scen, lmap, CFG.graph)
    i = list(data["scenario_id"]).index("scene-3")
    for k in schema.FIELDS:
        np.testing.assert_array_equal(data[k][i], direct[k], err_msg=k)


def test_interrupted_run_resumes_and_only_redoes_missing_shards(split, tmp_path):
    out = tmp_path / "p"
    prep.preprocess_split(split, out, CFG, shard_size=2, workers=1)
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("shard_*.npz")}
    (out / "shard_00001.npz").unlink()  # as if killed before this shard was renamed
    (out / "manifest.json").unlink()
    (out / ".shard_00001.npz.x.tmp").write_bytes(b"partial")  # a leftover temporary
    m = prep.preprocess_split(split, out, CFG, shard_size=2, workers=1)
    after = {p.name: p.stat().st_mtime_ns for p in out.glob("shard_*.npz")}
    assert m["count"] == 5
    assert after["shard_00000.npz"] == before["shard_00000.npz"]
    assert after["shard_00002.npz"] == before["shard_00002.npz"]
    assert "shard_00001.npz" in after


def test_corrupt_input_is_skipped_and_listed(split, tmp_path):
    bad = next((split / "scene-2").glob("*.parquet"))
    bad.write_bytes(b"not a parquet file")
    m = prep.preprocess_split(split, tmp_path / "p", CFG, shard_size=2, workers=1)
    assert m["count"] == 4
    assert len(m["skipped"]) == 1
    assert m["skipped"][0]["scenario"] == "scene-2" and bad.name in m["skipped"][0]["reason"]


def test_job_array_writes_manifest_when_all_shards_exist(split, tmp_path):
    out = tmp_path / "p"
    assert prep.preprocess_split(split, out, CFG, 2, 1, num_shards=2, shard_index=0) is None
    m = prep.preprocess_split(split, out, CFG, 2, 1, num_shards=2, shard_index=1)
    assert m is not None and m["count"] == 5


def test_loader_refuses_another_config(split, tmp_path):
    out = tmp_path / "p"
    prep.preprocess_split(split, out, CFG, shard_size=8, workers=1)
    other = preset("av2")
    with pytest.raises(SchemaMismatchError, match="hash"):
        load_split(out, other.graph, other.graph_hash())
    with pytest.raises(SchemaMismatchError, match="field"):
        read_shard(out / "shard_00000.npz", other.graph)


def test_worker_pool_gives_the_same_shards(split, tmp_path):
    m1 = prep.preprocess_split(split, tmp_path / "a", CFG, shard_size=2, workers=1)
    prep.preprocess_split(split, tmp_path / "b", CFG, shard_size=2, workers=2)
    for name in m1["shards"]:
        assert _digest(tmp_path / "a" / name) == _digest(tmp_path / "b" / name)
    manifest = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert manifest["schema_version"] == schema.SCHEMA_VERSION
    assert manifest["graph_hash"] == CFG.graph_hash()
    shutil.rmtree(tmp_path / "a")


def test_packing_keeps_every_edge_within_budget_and_counts_the_rest(split, tmp_path):
    from hgcrn_jax.pipeline import EdgeBudgets, full_budgets, pack

    prep.preprocess_split(split, tmp_path / "p", CFG, shard_size=8, workers=1)
    data = load_split(tmp_path / "p", CFG.graph, CFG.graph_hash())
    B = len(data["agent_mask"])
    full = pack(data, full_budgets(data, B))
    assert int(full["overflow"]) == 0
    assert full["e1_mask"].sum() == data["e1_mask"].sum()
    # global indices: scenario b's agents are b*A .. b*A+A-1; padding is the sentinel B*A
    A = CFG.graph.max_agents
    src = full["e1"][:, 0][full["e1_mask"]]
    assert src.max() < B * A and np.all(full["e1"][:, 0][~full["e1_mask"]] == B * A)
    tight = EdgeBudgets(B, e0=50, e1=30, e3=10, map_edges=20)
    packed = pack(data, tight)
    kept = sum(int(packed[f + "_mask"].sum()) for f in ("e0", "e1", "e3", "map_edges"))
    total = sum(int(data[f + "_mask"].sum()) for f in ("e0", "e1", "e3", "map_edges"))
    assert kept + int(packed["overflow"]) == total and int(packed["overflow"]) > 0
    assert packed["e1"].shape == (CFG.graph.num_snapshots, 2, 30)


def test_lane_nodes_pack_scenario_after_scenario_and_a_lane_budget_drops_their_edges(
    split, tmp_path
):
    from hgcrn_jax.pipeline import full_budgets, pack

    prep.preprocess_split(split, tmp_path / "p", CFG, shard_size=8, workers=1)
    data = load_split(tmp_path / "p", CFG.graph, CFG.graph_hash())
    B = len(data["agent_mask"])
    n = data["lane_mask"].sum(1)
    full = pack(data, full_budgets(data, B))
    rows = full["lane_feat"][full["lane_mask"]]
    np.testing.assert_array_equal(rows, data["lane_feat"][data["lane_mask"]])
    # scenario b's lanes start at the sum of the earlier scenarios' lane counts
    b = 1
    start = int(n[:b].sum())
    np.testing.assert_array_equal(
        full["lane_coord"][start : start + n[b]], data["lane_coord"][b, : n[b]]
    )
    assert full["e0"][1][full["e0_mask"]].max() < int(n.sum())
    # a lane budget of the first scenario's lanes only: every kept edge stays inside them
    tight = replace(full_budgets(data, B), lanes=int(n[0]))
    packed = pack(data, tight)
    assert packed["lane_mask"].shape == (n[0],) and packed["lane_mask"].all()
    for f in ("e0", "map_edges"):
        e, m = packed[f], packed[f + "_mask"]
        assert np.all(e[..., 0, :][m] < n[0]) and np.all(e[..., 1, :][m] < n[0])
    kept = sum(int(packed[f + "_mask"].sum()) for f in ("e0", "e1", "e3", "map_edges"))
    total = sum(int(data[f + "_mask"].sum()) for f in ("e0", "e1", "e3", "map_edges"))
    assert kept + int(packed["overflow"]) == total and int(packed["overflow"]) > 0
