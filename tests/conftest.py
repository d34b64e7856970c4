"""Shared fixtures: the reference data in ../shared (read in place) and a tiny simulation."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

from hgcrn_jax.config import override
from hgcrn_jax.configs import preset
from hgcrn_jax.configs.tiny import LANE_60
from hgcrn_jax.hostenv import use_xla_flags

ROOT = Path(__file__).resolve().parents[1]

# One XLA compilation cache for the whole session, subprocesses and xdist workers included
# (they inherit it): the tests build the same tiny programs many times (every train() call
# compiles its step anew). The process that made it removes it when the session ends; one
# named by the caller's JAX_COMPILATION_CACHE_DIR is the caller's and stays.
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="hgcrn-jax-cache-")
_CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"]
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")
# XLA's CPU backend compiles without LLVM's optimisation passes and emits its fusions
# with the classic LLVM emitters instead of the MLIR ones: compiling is most of what the
# tests' tiny programs cost, and both change how fast a program runs, not what it
# computes (XLA's own graph passes, fusion included, are the same).
# Subprocesses get it through ``TEST_XLA_FLAGS``.
TEST_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()
# the tests compute as the commands do: XLA's CPU flags set before the first computation
use_xla_flags()
SHARED = ROOT.parent / "shared" / "data"
AV2_SAMPLE_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"reference data not found at {path} (it ships beside the repository in CI)")
    return path


@pytest.fixture(scope="session")
def av2_sample_dir() -> Path:
    """The real Argoverse 2 scenario directory in ../shared/data/av2."""
    return _need(SHARED / "av2" / AV2_SAMPLE_ID)


@pytest.fixture(scope="session")
def metric_vectors_path() -> Path:
    return _need(SHARED / "metrics" / "av2_metric_vectors.json")


@pytest.fixture(scope="session")
def sumo_available() -> None:
    pytest.importorskip("sumo", reason="eclipse-sumo (the 'sim' extra) is not installed")


@pytest.fixture(scope="session")
def tiny_sim(sumo_available, tmp_path_factory):
    """One short simulation on the Braunschweig network: (RunResult, SumoNetwork)."""
    from data_prep.sim.run import _network_cache, simulate
    from data_prep.sim.scenarios import WindowConfig

    work = tmp_path_factory.mktemp("sim")
    res = simulate("braunschweig", 7, work, sim_seconds=33.0, window=WindowConfig(warmup_s=40.0))
    net = _network_cache(work / "networks" / "braunschweig.net.xml")
    assert res.scenarios, "the tiny simulation produced no scenario"
    return res, net


# the tests' graphs keep the 60 m lane crop (smaller arrays than the tiny preset's 150 m);
# a CLI call on the shared data passes it as SMALL_GRAPH
SMALL_GRAPH = [arg for s in LANE_60 for arg in ("--set", s)]
SMALL = override(
    preset("tiny"),
    [
        *LANE_60,
        "model.hidden=16",
        "model.num_gcm_layers=1",
        "train.batch_size=4",
        "train.checkpoint_every=2",
        "train.warmup_steps=2",
        "train.epochs=1",
    ],
)


@pytest.fixture(scope="session")
def tiny_processed(tiny_sim, tmp_path_factory):
    """The tiny simulation's scenarios preprocessed (train/val) at the SMALL config."""
    import data_prep.preprocess as prep
    from hgcrn_jax.io import av2

    res, _ = tiny_sim
    root = tmp_path_factory.mktemp("data")
    sims = res.scenarios
    split = {"train": sims[: max(8, len(sims) - 4)], "val": sims[-4:]}
    for name, items in split.items():
        for s in items:
            av2.write_scenario_dir(s.scenario, s.lane_map, root / "raw" / name)
        prep.preprocess_split(root / "raw" / name, root / "proc" / name, SMALL, 4, 1)
    return root / "proc"


@pytest.fixture(scope="session")
def trained_run(tiny_processed, tmp_path_factory):
    """A run directory trained for a few steps at the SMALL config."""
    from hgcrn_jax.training import train

    run = tmp_path_factory.mktemp("run")
    cfg = override(SMALL, ["train.max_steps=3"])
    train(cfg, tiny_processed, run, log=lambda *_: None)
    return run


# The longest tests (minutes each on 2 cores), longest first. Each pytest-xdist worker
# starts with its share of them, every ``workers``-th: worksteal hands worker i the i-th
# contiguous slice of the collection, and steals from a slice's end, so without this two
# of them could run one after the other on one worker, or one start last while the other
# worker sits idle. With two workers the two quick sweeps share one: their default-recipe
# runs are one configuration, whose programs that process then builds once
# (``train_step._step_program``, ``prediction._apply_program``). Only the order of the
# tests changes.
LONGEST_FIRST = (
    "tests/test_multihost.py::test_two_processes_train_like_one_device_and_resume",
    "tests/test_experiments.py::test_the_ab_benchmarks_time_both_sides_in_turns_and_clean_up",
    "tests/test_experiments.py::test_the_quick_modeling_sweep_writes_its_table",
    "tests/test_end_to_end.py::",
    "tests/test_experiments.py::test_the_quick_ensemble_sweep_reports_its_gain",
    "tests/test_model.py::test_kill_during_training_then_resume",
)


def _rank(item) -> int:
    nodeid = item.nodeid.replace("\\", "/")
    hits = [i for i, p in enumerate(LONGEST_FIRST) if nodeid.startswith(p)]
    return hits[0] if hits else len(LONGEST_FIRST)


def pytest_unconfigure(config):
    if _OWN_CACHE:
        shutil.rmtree(_CACHE, ignore_errors=True)


def pytest_collection_modifyitems(config, items):
    workers = max(1, getattr(config, "workerinput", {}).get("workercount", 1))
    longest = sorted((x for x in items if _rank(x) < len(LONGEST_FIRST)), key=_rank)
    rest = [x for x in items if _rank(x) == len(LONGEST_FIRST)]
    order, left = [], len(items)
    for w in range(workers):  # the slices worksteal's first distribution makes
        size = left // (workers - w)
        mine = longest[w::workers]
        take = max(0, size - len(mine)) if w < workers - 1 else len(rest)
        order += mine + rest[:take]
        rest, left = rest[take:], left - size
    items[:] = order + rest
