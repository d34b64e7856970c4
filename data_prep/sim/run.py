"""One simulation run: prepare the network, make demand, run SUMO, cut scenarios."""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

from data_prep.sim.catalog import NETWORKS
from data_prep.sim.network import read_network
from data_prep.sim.scenarios import RunInfo, SimScenario, WindowConfig, window_scenarios
from data_prep.sim.traffic import load_tracks, make_demand, prepare_network, run_sumo


@dataclass
class RunResult:
    network: str
    seed: int
    scenarios: list[SimScenario]
    stats: dict = field(default_factory=dict)


def simulate(
    network: str,
    seed: int,
    work_root: Path,
    sim_seconds: float,
    window: WindowConfig = WindowConfig(),
    keep_work: bool = False,
) -> RunResult:
    """Simulate ``sim_seconds`` (after the warm-up) on ``network`` with ``seed``."""
    net = NETWORKS[network]
    nets = work_root / "networks"
    prepared = prepare_network(net.source(nets), nets / f"{network}.net.xml")
    work = work_root / f"{network}-{seed}"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    end = window.warmup_s + sim_seconds
    routes = make_demand(prepared, work, net.demand, seed, end)
    fcd = run_sumo(prepared, routes, work, seed, end)
    tracks = load_tracks(fcd)
    sumo_net = _network_cache(prepared)
    info = RunInfo(net.city, network, seed, net.map_id)
    scen = list(window_scenarios(tracks, sumo_net, info, window))
    stats = {"agents": len(tracks.ids), "removed": tracks.removed, "scenarios": len(scen)}
    if not keep_work:
        shutil.rmtree(work)
    return RunResult(network, seed, scen, stats)


_NETS: dict[Path, object] = {}


def _network_cache(path: Path):
    if path not in _NETS:
        _NETS[path] = read_network(path)
    return _NETS[path]
