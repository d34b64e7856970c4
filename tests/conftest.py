"""Shared fixtures: the reference data in ../shared (read in place) and a tiny simulation."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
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
    from hgcrn_jax.sim.run import _network_cache, simulate
    from hgcrn_jax.sim.scenarios import WindowConfig

    work = tmp_path_factory.mktemp("sim")
    res = simulate("braunschweig", 7, work, sim_seconds=33.0, window=WindowConfig(warmup_s=40.0))
    net = _network_cache(work / "networks" / "braunschweig.net.xml")
    assert res.scenarios, "the tiny simulation produced no scenario"
    return res, net
