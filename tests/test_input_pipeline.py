"""The streaming input pipeline (input_pipeline.py): a deterministic plan per (seed,
epoch), resume at any batch, bounded memory, disjoint shards per process, and training
that streams."""

from __future__ import annotations

import json
import shutil

import jax
import numpy as np
import pytest
from conftest import SMALL
from hypothesis import given, settings
from hypothesis import strategies as st

from experiments.bench_memory import repeat_split
from hgcrn_jax.batching import fit_edge_budgets
from hgcrn_jax.config import override
from hgcrn_jax.errors import CorruptFileError
from hgcrn_jax.input_pipeline import ShardSource, epoch_plan, peak_shards, stream_batches


@settings(max_examples=60, deadline=None)
@given(
    counts=st.lists(st.integers(0, 40), min_size=1, max_size=30),
    seed=st.integers(0, 5),
    epoch=st.integers(0, 5),
    buffer=st.integers(1, 8),
    batch=st.integers(1, 16),
)
def test_the_plan_takes_each_scene_at_most_once_and_holds_few_shards(
    counts, seed, epoch, buffer, batch
):
    counts = tuple(counts)
    plan = epoch_plan(counts, seed, epoch, buffer, batch)
    assert plan.shape == (sum(counts) // batch, batch, 2)
    pairs = {(int(s), int(r)) for s, r in plan.reshape(-1, 2)}
    assert len(pairs) == plan.shape[0] * batch  # no scene twice
    assert all(0 <= r < counts[s] for s, r in pairs)
    np.testing.assert_array_equal(plan, epoch_plan(counts, seed, epoch, buffer, batch))
    # memory: at most the shards of two neighbouring windows at once (+ tiny batches
    # spanning a third where a window holds fewer scenes than a batch)
    big = min(c for c in counts if c) if any(counts) else 1
    if big >= batch:
        assert peak_shards(counts, seed, epoch, buffer, batch) <= 2 * buffer


def test_epochs_differ_and_the_plan_does_not_depend_on_arrays():
    counts = (16,) * 10
    a, b = epoch_plan(counts, 0, 0, 2, 4), epoch_plan(counts, 0, 1, 2, 4)
    assert not np.array_equal(a, b)
    assert len(np.unique(a[:4, :, 0])) <= 4  # the first 16 scenes come from <= 2 windows


@pytest.fixture
def source(tiny_processed):
    return ShardSource.open(tiny_processed / "train", SMALL.graph, SMALL.graph_hash())


def test_a_resumed_epoch_streams_the_same_batches(source):
    budgets = fit_edge_budgets(source.sample(64), 4)
    full = list(stream_batches(source, budgets, seed=3, epoch=1, buffer=2))
    assert [i for i, _ in full] == list(range(source.num_scenarios // 4))
    later = list(stream_batches(source, budgets, seed=3, epoch=1, start=2, buffer=2))
    assert [i for i, _ in later] == [i for i, _ in full[2:]]
    for (_, a), (_, b) in zip(full[2:], later):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    # the same batches without the background thread
    inline = list(stream_batches(source, budgets, seed=3, epoch=1, buffer=2, background=False))
    assert len(inline) == len(full)
    for (i, a), (j, b) in zip(full, inline):
        assert i == j and all(np.array_equal(a[k], b[k]) for k in a)
    # the batches hold the split's scenes: every scenario id comes from some shard
    ids = {str(x) for i in range(len(source.names)) for x in source.read(i)["scenario_id"]}
    assert source.num_scenarios == len(ids)


def test_processes_stream_disjoint_shards(tiny_processed):
    split = tiny_processed / "train"
    parts = [ShardSource.open(split, SMALL.graph, SMALL.graph_hash(), i, 2) for i in (0, 1)]
    assert not set(parts[0].names) & set(parts[1].names)
    every = json.loads((split / "manifest.json").read_text())["shards"]
    assert sorted(parts[0].names + parts[1].names) == sorted(every)
    # put together, the two processes' epochs cover the scenes one process covers
    one = ShardSource.open(split, SMALL.graph, SMALL.graph_hash())

    def seen(src):
        ids = [src.read(i)["scenario_id"] for i in range(len(src.names))]
        return {str(ids[s][r]) for s, r in epoch_plan(src.counts, 0, 0, 2, 1).reshape(-1, 2)}

    assert seen(parts[0]) | seen(parts[1]) == seen(one)


def test_a_damaged_shard_surfaces_in_the_consumer(tiny_processed, tmp_path):
    split = tmp_path / "train"
    shutil.copytree(tiny_processed / "train", split)
    src = ShardSource.open(split, SMALL.graph, SMALL.graph_hash())
    budgets = fit_edge_budgets(src.sample(16), 4)
    for name in src.names:
        (split / name).write_bytes((split / name).read_bytes()[:-10])
    with pytest.raises(CorruptFileError, match="checksum"):
        list(stream_batches(src, budgets, 0, 0))


def test_training_streams_and_resumes_to_the_same_parameters(tiny_processed, tmp_path):
    """The final training state of a run stopped after one step and resumed is that of
    the run trained straight through. (Their best checkpoints may differ: the stopped run
    also validated, and kept, its first step.)"""
    import orbax.checkpoint as ocp

    from hgcrn_jax.checkpoints import checkpoint_managers, close, restore
    from hgcrn_jax.runs import load_run_config
    from hgcrn_jax.train_step import Trainer
    from hgcrn_jax.trained import empty_batch as dummy_batch
    from hgcrn_jax.training import train

    cfg = override(
        SMALL,
        ["train.input=stream", "train.shuffle_shards=2", "train.max_steps=3", "train.epochs=3"],
    )
    straight, resumed = tmp_path / "a", tmp_path / "b"
    train(cfg, tiny_processed, straight, log=lambda *_: None)
    # stopped after one step: mid-epoch (an epoch holds at least two batches here)
    assert train(cfg, tiny_processed, resumed, log=lambda *_: None, stop_after=1)["step"] == 1
    train(cfg, tiny_processed, resumed, log=lambda *_: None)

    def final(run):
        run_cfg, budgets = load_run_config(run)
        like = Trainer(run_cfg, 1).init(dummy_batch(run_cfg, budgets))
        latest, best = checkpoint_managers(run, writable=False)
        try:
            step = latest.latest_step()
            state, _ = restore(latest, jax.tree.map(ocp.utils.to_shape_dtype_struct, like))
        finally:
            close(latest, best)
        return step, state

    (sa, a), (sb, b) = final(straight), final(resumed)
    assert sa == sb == 3
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)


RSS = """
import resource, sys
from pathlib import Path
from hgcrn_jax.config import override
from hgcrn_jax.configs import preset
from hgcrn_jax.input_pipeline import ShardSource, stream_batches
from hgcrn_jax.batching import fit_edge_budgets
from hgcrn_jax.configs.tiny import LANE_60
cfg = override(preset("tiny"), [*LANE_60, "train.batch_size=4"])
src = ShardSource.open(Path(sys.argv[1]), cfg.graph, cfg.graph_hash())
budgets = fit_edge_budgets(src.sample(16), 4)
n = sum(1 for _ in stream_batches(src, budgets, 0, 0, buffer=2))
print(n, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def test_peak_memory_does_not_grow_with_the_split(tiny_processed, tmp_path):
    import subprocess
    import sys

    split = tiny_processed / "train"
    got = {}
    for times in (1, 100):
        d = repeat_split(split, tmp_path / f"x{times}", times)
        out = subprocess.run(
            [sys.executable, "-c", RSS, str(d)], capture_output=True, text=True, check=True
        ).stdout.split()
        got[times] = (int(out[0]), int(out[1]) / 1024)  # batches, peak RSS in MB
    # what loading the larger split whole would take: its arrays, uncompressed
    one = sum(v.nbytes for p in split.glob("*.npz") for v in np.load(p).values())
    data_mb = 100 * one / 1e6
    assert got[100][0] >= 100 * got[1][0] - 100  # the whole larger split was streamed
    assert got[100][1] - got[1][1] < 0.1 * data_mb, (got, data_mb)
