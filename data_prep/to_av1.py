"""Write AV2-format scenarios (the embedded simulated data) in the Argoverse 1 layout, so
the whole AV1 path runs here without AV1 data.

    python -m data_prep.to_av1 --data data/sim --out data/sim-av1     (make data FORMAT=av1)

Each 11 s AV2 scenario becomes one 5 s AV1 sequence: the last 2 s of its history and the
first 3 s of its future (steps 30-79 of 110; the focal track is the AGENT, the AV stays
the AV, every other track observed in the window is OTHERS), in
``<out>/<split>/data/<n>.csv`` with n counting from 1 in the split's sorted order. As in
AV1, the test split keeps the 2 observed seconds only. Each split gets a
``manifest.json`` (source, count, window). Every city's lanes, the union over
its scenarios' map crops (by lane id; where crops of one lane differ, the longest
centerline is kept), become one pruned-style vector map,
``<out>/hd_maps/map_files/pruned_argoverse_<CITY>_<k>_vector_map.xml``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from hgcrn_jax.errors import InputError, InvalidValuesError, MissingFileError, UserError
from hgcrn_jax.fsutil import write_json_atomic
from hgcrn_jax.io import av1, av2
from hgcrn_jax.scenario import LaneMap, LaneSegment, Scenario

SPLITS = ("train", "val", "test")


def av1_window(scen: Scenario) -> Scenario:
    """The AV1 sequence of an AV2 scenario: 20 observed and 30 future steps around its
    last observed step; tracks not seen in the window are dropped."""
    lo = scen.num_observed - av1.NUM_OBSERVED
    hi = lo + av1.NUM_STEPS
    if lo < 0 or hi > scen.num_steps:
        raise InvalidValuesError(
            scen.scenario_id,
            f"{scen.num_observed} observed of {scen.num_steps} steps: too short for AV1's "
            f"{av1.NUM_OBSERVED} observed and {av1.NUM_STEPS - av1.NUM_OBSERVED} future",
        )
    keep = scen.valid[:, lo:hi].any(1)
    keep[scen.focal_index] = True
    if scen.av_index >= 0:  # a scenario may have no AV track (-1): then neither has the CSV
        keep[scen.av_index] = True
    idx = np.nonzero(keep)[0]
    remap = {int(old): new for new, old in enumerate(idx)}
    return replace(
        scen,
        track_ids=tuple(scen.track_ids[i] for i in idx),
        object_types=tuple(scen.object_types[i] for i in idx),
        categories=scen.categories[idx],
        positions=scen.positions[idx, lo:hi],
        headings=scen.headings[idx, lo:hi],
        velocities=scen.velocities[idx, lo:hi],
        valid=scen.valid[idx, lo:hi],
        focal_index=remap[scen.focal_index],
        av_index=remap.get(scen.av_index, -1),
        num_observed=av1.NUM_OBSERVED,
        start_timestamp_ns=scen.start_timestamp_ns + int(lo * 1e8),
    )


def _merge(into: dict[int, LaneSegment], lmap: LaneMap) -> None:
    for lid, seg in lmap.lane_segments.items():
        if lid not in into or len(seg.centerline) > len(into[lid].centerline):
            into[lid] = seg


def convert(data: Path, out: Path, log=lambda m: print(m, file=sys.stderr)) -> dict[str, int]:
    """Convert every split under ``data`` (or ``data`` itself as one split); returns the
    sequences written per split."""
    roots = {s: data / s for s in SPLITS if (data / s).is_dir()} or {data.name: data}
    cities: dict[str, dict[int, LaneSegment]] = {}
    written = {}
    for split, src in roots.items():
        # the split's CSVs are written beside its folder and replace it whole at the end:
        # no sequence of an earlier, larger conversion is left numbered after the new ones,
        # and an interrupted conversion leaves the old split (or none) with its manifest
        final, partial = out / split / "data", out / split / ".data.partial"
        shutil.rmtree(partial, ignore_errors=True)
        partial.mkdir(parents=True)
        n = 0
        for d, scen, lmap in av2.iter_split(src):
            try:
                if isinstance(scen, Exception):
                    raise scen
                seq = av1_window(scen)
            except InputError as err:
                log(f"skipped {d.name}: {err}")
                continue
            n += 1
            av1.write_sequence(seq, partial / f"{n}.csv", observed_only=split == "test")
            _merge(cities.setdefault(scen.city, {}), lmap)
        written[split] = n
        (out / split / "manifest.json").unlink(missing_ok=True)
        shutil.rmtree(final, ignore_errors=True)
        partial.rename(final)
        write_json_atomic(
            out / split / "manifest.json",
            {
                "format": "av1",
                "source": str(src),
                "sequences": n,
                "window": "AV2 steps 30-79: 20 observed, 30 future"
                + (" (future left out, as AV1's test split)" if split == "test" else ""),
            },
        )
        log(f"{split}: {n} sequences")
    for k, (city, lanes) in enumerate(sorted(cities.items()), start=1):
        name = av1.MAP_GLOB.format(city=city).replace("*", str(k))
        av1.write_vector_map(LaneMap(lanes), out / "hd_maps" / "map_files" / name)
        log(f"{city}: {len(lanes)} lanes -> {name}")
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("data/sim"), help="AV2 dataset root")
    ap.add_argument("--out", type=Path, default=Path("data/sim-av1"), help="AV1 output root")
    args = ap.parse_args(argv)
    try:
        if not args.data.is_dir():
            raise MissingFileError(args.data, "data directory does not exist")
        convert(args.data, args.out)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
