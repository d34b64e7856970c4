"""Make the embedded dataset: SUMO traffic on real road networks, written as AV2 scenarios.

    python -m data_prep.simulate --out data/sim [--train N --val N --test N] [--workers 2]

Splits come from different simulation seeds; the test split uses a road network (city)
that train and val never see. Each run (network, seed) is recorded under
``<split>/.runs/`` once its scenarios are written, with the settings they came from
(``run_settings``), so a rerun continues where it stopped; a run of other settings is
simulated again, and scenario folders the split does not take are removed.
A manifest per split records networks, seeds, SUMO version, counts, skipped runs and
scenarios with reasons, the map data attribution, and the split's content fingerprint
(``fingerprint.files_fingerprint``: equal exactly when the scenario files are).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from data_prep import sim as sim_package
from data_prep.pool import exit_with_parent, worker_context
from data_prep.sim.catalog import MIXES, NETWORKS, SPLIT_SEED_BASE
from data_prep.sim.run import RunResult, simulate
from data_prep.sim.scenarios import WindowConfig
from data_prep.sim.traffic import prepare_network, sumo_version
from hgcrn_jax.errors import InputError
from hgcrn_jax.fingerprint import files_fingerprint
from hgcrn_jax.fsutil import write_json_atomic
from hgcrn_jax.io.av2 import list_scenario_dirs, write_scenario_dir

MAX_FAILED_RUNS = 4
DEFAULT_COUNTS = {"train": 3000, "val": 300, "test": 300}


def run_settings(seconds: float, warmup: float) -> dict:
    """What a finished run's scenarios depend on besides its (network, seed): the run
    length, the warm-up, the SUMO version and the simulation code (a hash of the
    ``data_prep.sim`` sources, which hold the driver models and the windowing). A run
    recorded with other settings is simulated again, never reused."""
    digest = hashlib.sha256()
    for f in sorted(Path(sim_package.__file__).parent.glob("*.py")):
        digest.update(f.name.encode() + b"\0" + f.read_bytes())
    return {
        "sim_seconds": float(seconds),
        "warmup_s": float(warmup),
        "sumo_version": sumo_version(),
        "sim_code": digest.hexdigest()[:16],
    }


# what parses, resamples and windows the FCD: a one-ulp change in one of them can move a
# focal pick across a threshold, so two splits that differ can be told apart by them
NUMERIC_PACKAGES = ("numpy", "pandas", "pyarrow", "scipy")


def numeric_packages() -> dict[str, str | None]:
    """The Python version and those of ``NUMERIC_PACKAGES`` this split was made with."""
    from importlib import metadata

    def version(name: str) -> str | None:
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return None

    return {"python": platform.python_version(), **{p: version(p) for p in NUMERIC_PACKAGES}}


def _run_job(args: tuple[str, int, str, str, int, float, float]) -> dict | tuple[str, int, str]:
    """One run in a worker: simulate it, then validate and write at most ``limit`` of its
    scenarios into ``split_dir`` there, beside the other worker's run. The parent gets
    back only their ids and sources, not the scenarios (hundreds of MB pickled), and
    never writes while the workers wait. A failed simulation is reported and skipped; a
    failed write (a full disk) stops the job as it would in the parent."""
    network, seed, work, split_dir, limit, seconds, warmup = args
    try:
        res = simulate(network, seed, Path(work), seconds, window=WindowConfig(warmup_s=warmup))
    except Exception as err:  # noqa: BLE001 - a failed run is reported and skipped
        return (network, seed, f"{type(err).__name__}: {err}")
    return _write_run(res, Path(split_dir), limit)


def make_split(
    split: str,
    count: int,
    out: Path,
    work: Path,
    seconds: float,
    workers: int,
    seed: int,
    pool: ProcessPoolExecutor | None,
    warmup: float = WindowConfig().warmup_s,
    mix: str = "default",
) -> dict:
    """Write ``count`` scenarios of ``split`` under ``out/split``; return its manifest.
    Long: the runs, their quotas, resume and the manifest are one transaction."""
    split_dir = out / split
    runs_dir = split_dir / ".runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    shares = MIXES[mix][split]
    nets = tuple(shares)
    caps = _caps(count, shares)
    per_net = dict.fromkeys(nets, 0)
    runs: list[dict] = []
    skipped: list[dict] = []
    written = 0
    k = 0
    failures = 0
    bar = tqdm(total=count, desc=f"simulate {split}", unit="scen", file=sys.stderr, disable=None)

    yields: dict[str, list[int]] = {n: [] for n in nets}  # scenarios per finished run
    settings = run_settings(seconds, warmup)
    taken: set[str] = set()

    def next_batch() -> list[tuple[str, int]]:
        """Runs for the workers, network by network, so that runs of similar length share
        a batch: as many of one network as it still needs (judged by its runs so far),
        then the next network's."""
        nonlocal k
        batch: list[tuple[str, int]] = []
        for net in nets:
            need = caps[net] - per_net[net]
            if need <= 0:
                continue
            est = int(np.mean(yields[net])) if yields[net] else need
            for _ in range(max(1, -(-need // max(est, 1)))):
                if len(batch) >= max(1, workers):
                    return batch
                batch.append((net, SPLIT_SEED_BASE[split] + 1000 * seed + k))
                k += 1
        return batch

    while written < count:
        batch = next_batch()
        if not batch:
            break
        done, todo = {}, []
        # what each run of the batch may give at most: its network's need and the split's
        # before the batch (the parent takes a prefix of it below, so the same scenarios)
        limits = {
            (net, s): max(0, min(caps[net] - per_net[net], count - written)) for net, s in batch
        }
        for net, s in batch:
            marker = runs_dir / f"{net}-{s}.json"
            if marker.exists():
                rec = json.loads(marker.read_text())
                if rec.get("settings") == settings and all(
                    (split_dir / sid).is_dir() for sid in rec["scenario_ids"]
                ):
                    done[(net, s)] = rec
                    continue
            todo.append(
                (net, s, str(work / split), str(split_dir), limits[(net, s)], seconds, warmup)
            )
        results = pool.map(_run_job, todo) if pool else map(_run_job, todo)
        fresh = {(job[0], job[1]): r for job, r in zip(todo, results)}
        for net, s in batch:
            if (net, s) in done:
                rec = done[(net, s)]
            else:
                res = fresh[(net, s)]
                if isinstance(res, tuple):
                    skipped.append({"run": f"{net}-{s}", "reason": res[2]})
                    tqdm.write(f"skipped run {net} seed {s}: {res[2]}", file=sys.stderr)
                    failures += 1
                    continue
                cap = max(0, min(caps[net] - per_net[net], count - written))
                for sid in res["scenario_ids"][cap:]:  # an earlier run of the batch took them
                    shutil.rmtree(split_dir / sid)
                # the scenarios it skipped on the way to its first ``cap``
                skipped.extend(
                    {k: v for k, v in sk.items() if k != "written_before"}
                    for sk in res["skipped"]
                    if sk["written_before"] < cap
                )
                rec = {
                    "scenario_ids": res["scenario_ids"][:cap],
                    "sources": res["sources"][:cap],
                    "stats": res["stats"],
                    "settings": settings,
                }
                write_json_atomic(runs_dir / f"{net}-{s}.json", rec)
                # a run that yields nothing (too little traffic) counts towards giving up
                failures = 0 if rec["scenario_ids"] or cap <= 0 else failures + 1
            take = rec["scenario_ids"][: max(0, min(count - written, caps[net] - per_net[net]))]
            yields[net].append(len(rec["scenario_ids"]))
            taken.update(take)
            per_net[net] += len(take)
            written += len(take)
            bar.update(len(take))
            runs.append({"network": net, "seed": s, "scenarios": len(take), "stats": rec["stats"]})
        if failures >= MAX_FAILED_RUNS:
            tqdm.write(
                f"{split}: {failures} runs in a row failed or yielded no scenario, giving up",
                file=sys.stderr,
            )
            break
    bar.close()
    # the split folder holds exactly the manifest's scenarios: folders of a larger or
    # interrupted earlier run, or of other settings, would be read as this split's
    stale = [d for d in list_scenario_dirs(split_dir) if d.name not in taken]
    for d in stale:
        shutil.rmtree(d)
    if stale:
        tqdm.write(f"{split}: removed {len(stale)} scenario folders not in it", file=sys.stderr)
    return {
        "split": split,
        "count": written,
        "requested": count,
        "networks": {n: asdict_net(n) for n in nets},
        "mix": mix,
        "network_shares": shares,
        "scenarios_per_network": per_net,
        "runs": runs,
        "skipped": skipped,
        "sumo_version": sumo_version(),
        "packages": numeric_packages(),
        "sim_seconds_per_run": seconds,
        "run_settings": settings,
        "window": asdict(WindowConfig(warmup_s=warmup)),
        "fingerprint": files_fingerprint(list_scenario_dirs(split_dir), split_dir),
    }


def _caps(count: int, shares: dict[str, float]) -> dict[str, int]:
    """Scenarios per network: ``count`` split by the shares (largest remainders)."""
    total = sum(shares.values())
    raw = {n: count * w / total for n, w in shares.items()}
    caps = {n: math.floor(v) for n, v in raw.items()}
    for n in sorted(raw, key=lambda n: caps[n] - raw[n])[: count - sum(caps.values())]:
        caps[n] += 1
    return caps


def asdict_net(name: str) -> dict:
    n = NETWORKS[name]
    return {
        "file": n.file_name(),
        "city": n.city,
        "description": n.description,
        "attribution": n.attribution,
        "demand_periods_s": n.demand.periods,
    }


def _write_run(res: RunResult, split_dir: Path, cap: int) -> dict:
    """Validate and write ``res``'s scenarios in order until ``cap`` are written; an
    invalid one is skipped with its reason (and how many were written before it) and
    does not count."""
    ids, sources, skipped = [], [], []
    for sim in res.scenarios:
        if len(ids) >= cap:
            break
        sid = sim.scenario.scenario_id
        try:
            sim.scenario.validate(sid)
            sim.lane_map.validate(sid)
        except InputError as err:
            skipped.append({"scenario": sid, "reason": str(err), "written_before": len(ids)})
            continue
        write_scenario_dir(sim.scenario, sim.lane_map, split_dir)
        ids.append(sid)
        sources.append({"scenario_id": sid, **sim.source})
    return {"scenario_ids": ids, "sources": sources, "stats": res.stats, "skipped": skipped}


def main(argv: list[str] | None = None) -> int:
    """Long: the flags and their one-line checks, declared flat."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("data/sim"), help="dataset root")
    for split, n in DEFAULT_COUNTS.items():
        ap.add_argument(f"--{split}", type=int, default=n, help=f"{split} scenarios ({n})")
    ap.add_argument(
        "--sim-seconds",
        type=float,
        default=300.0,
        help="simulated seconds per run after the warm-up (300)",
    )
    ap.add_argument(
        "--warmup-seconds",
        type=float,
        default=WindowConfig().warmup_s,
        help="simulated seconds before the first window (120)",
    )
    ap.add_argument("--workers", type=int, default=2, help="parallel SUMO runs (2)")
    ap.add_argument("--seed", type=int, default=0, help="dataset seed (0)")
    ap.add_argument(
        "--mix",
        default="default",
        choices=list(MIXES),
        help="the networks of each split (data_prep/sim/catalog.py: MIXES; default)",
    )
    args = ap.parse_args(argv)

    out = args.out
    work = out / ".work"
    t0 = time.time()
    splits = [s for s in ("train", "val", "test") if getattr(args, s) > 0]
    # each split's networks once, here, where its runs read them (``simulate``), so that
    # no two workers prepare one at the same time
    for split in splits:
        for name in MIXES[args.mix][split]:
            nets = work / split / "networks"
            prepare_network(NETWORKS[name].source(nets), nets / f"{name}.net.xml")
    pool = (
        ProcessPoolExecutor(
            args.workers,
            mp_context=worker_context(),
            initializer=exit_with_parent,
            initargs=(os.getpid(),),
        )
        if args.workers > 1
        else None
    )
    try:
        for split in splits:
            manifest = make_split(
                split,
                getattr(args, split),
                out,
                work,
                args.sim_seconds,
                args.workers,
                args.seed,
                pool,
                args.warmup_seconds,
                args.mix,
            )
            manifest["seconds"] = round(time.time() - t0, 1)
            write_json_atomic(out / split / "manifest.json", manifest)
            print(
                f"{split}: {manifest['count']} scenarios, {len(manifest['skipped'])} skipped",
                file=sys.stderr,
            )
    finally:
        if pool:
            pool.shutdown()
    print(f"done in {time.time() - t0:.0f} s -> {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
