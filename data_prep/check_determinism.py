"""Check that the embedded dataset is a function of its seed alone: simulate the same
configuration twice, in separate processes with other hash seeds and worker counts (and,
with ``--load``, a busy process beside the second), then compare every written file.

    python -m data_prep.check_determinism [--train N --val N --test N] [--load]

Prints each split's fingerprint from both copies and every file that differs; exit 0
when both copies are byte-identical, 1 otherwise. ``make data-check`` runs it at the
default dataset size.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class Copy:
    """One simulation of the configuration: its process settings."""

    hash_seed: int
    workers: int
    load: bool = False  # a CPU-bound process runs beside it


def file_digests(root: Path) -> dict[str, str]:
    """sha256 of every file below ``root`` but the simulation's scratch space and the
    manifests' wall-clock fields (compared apart, through ``manifest_content``)."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if not p.is_file() or rel.parts[0] == ".work":
            continue
        if p.name == "manifest.json":
            out[str(rel)] = hashlib.sha256(manifest_content(p).encode()).hexdigest()
        else:
            out[str(rel)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def manifest_content(path: Path) -> str:
    """A split manifest without ``seconds`` (how long the job took, not what it made)."""
    m = json.loads(path.read_text())
    m.pop("seconds", None)
    return json.dumps(m, sort_keys=True)


def _busy() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def simulate_copy(out: Path, copy: Copy, sim_args: list[str]) -> float:
    """Run ``data_prep.simulate`` into ``out`` in a fresh process; return its seconds."""
    env = {**os.environ, "PYTHONHASHSEED": str(copy.hash_seed)}
    cmd = [sys.executable, "-m", "data_prep.simulate", "--out", str(out)]
    cmd += ["--workers", str(copy.workers), *sim_args]
    busy = _busy() if copy.load else None
    t0 = time.time()
    try:
        subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    return time.time() - t0


def compare(a: Path, b: Path) -> list[str]:
    """Relative paths of files that differ between the two copies, or exist in one only."""
    da, db = file_digests(a), file_digests(b)
    return sorted(k for k in da.keys() | db.keys() if da.get(k) != db.get(k))


def fingerprints(root: Path) -> dict[str, str | None]:
    return {
        s: json.loads((root / s / "manifest.json").read_text()).get("fingerprint")
        for s in SPLITS
        if (root / s / "manifest.json").is_file()
    }


def check(
    work: Path, sim_args: list[str], copies: tuple[Copy, Copy], log=print
) -> tuple[list[str], dict[str, dict[str, str | None]]]:
    """Simulate both copies under ``work``; return the differing files and each copy's
    split fingerprints."""
    roots = [work / f"copy{i}" for i in (1, 2)]
    prints = {}
    for root, copy in zip(roots, copies):
        secs = simulate_copy(root, copy, sim_args)
        prints[root.name] = fingerprints(root)
        log(f"{root.name}: {copy} in {secs:.0f} s, fingerprints {prints[root.name]}")
    return compare(*roots), prints


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    for split in SPLITS:
        ap.add_argument(f"--{split}", type=int, default=None, help=f"{split} scenarios")
    ap.add_argument("--sim-seconds", type=float, default=None)
    ap.add_argument("--warmup-seconds", type=float, default=None)
    ap.add_argument("--load", action="store_true", help="a busy process beside the 2nd copy")
    ap.add_argument("--work", type=Path, default=None, help="where the copies go (a temp dir)")
    args = ap.parse_args(argv)
    sim_args = []
    for name in (*SPLITS, "sim_seconds", "warmup_seconds"):
        value = getattr(args, name)
        if value is not None:
            sim_args += [f"--{name.replace('_', '-')}", str(value)]
    copies = (Copy(hash_seed=1, workers=2), Copy(hash_seed=2, workers=1, load=args.load))
    with tempfile.TemporaryDirectory(prefix="hgcrn-data-check-") as tmp:
        work = args.work or Path(tmp)
        differ, _ = check(work, sim_args, copies)
    for rel in differ:
        print(f"differs: {rel}")
    print(f"{len(differ)} files differ" if differ else "the two copies are byte-identical")
    return 1 if differ else 0


if __name__ == "__main__":
    raise SystemExit(main())
