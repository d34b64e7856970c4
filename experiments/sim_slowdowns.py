"""Where the simulated traffic slows down: every car of a fresh SUMO run, not only the
mined focal agents, sampled once a second while it drives at 10-15 m/s, and what it does
in the next 6 s (the forecast horizon): keeps its speed or slows by 2 m/s or more (or
stops, under 1 m/s), whether it passes a junction then (and the junction's type in the
network: priority, traffic light, ...), and for those that slow where no junction is
passed, why: the lane's speed limit drops, another vehicle is within 40 m ahead in its
lane, or neither.

    python -m experiments.sim_slowdowns --networks berlin_adlershof ingolstadt \\
        --seconds 600 --out experiments/results/sim_slowdowns

It runs the embedded dataset's own simulation code (``data_prep.sim``: the same driver
models, demand and networks, one seed per network after the usual 120 s warm-up), so its
shares are those of the traffic the scenarios are cut from (``experiments/diagnosis.py``
measures the mined focal agents instead).
"""

from __future__ import annotations

import re
import sys
import tempfile
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from data_prep.sim.catalog import NETWORKS
from data_prep.sim.traffic import load_tracks, make_demand, prepare_network, run_sumo
from experiments.harness import RESULTS, parser, write_results

HORIZON = 60  # steps: 6 s
WARMUP = 1200  # steps: the 120 s warm-up, as the dataset's windows skip it
BAND = (10.0, 15.0)  # m/s now
SLOWER = 2.0  # m/s less after 6 s: slowed
STOPPED = 1.0  # m/s after 6 s: stopped
LEADER_AHEAD, LEADER_SIDE = 40.0, 2.0  # metres ahead, across


def _junction(lane: str) -> str | None:
    """The junction of an internal lane (":J_0_1" -> "J"), None for a road's lane."""
    return lane[1:].rsplit("_", 2)[0] if lane.startswith(":") else None


def classify(tracks, net_xml: str) -> dict[str, Counter]:
    """Counts of (outcome, junction types passed, turn) and, for slowdowns with no
    junction passed, of their cause."""
    jtype = dict(re.findall(r'<junction id="([^"]+)" type="([^"]+)"', net_xml))
    limit = {
        k: float(v)
        for k, v in re.findall(
            r'<lane id="([^"]+)" index="\d+"(?: [a-zA-Z]+="[^"]*")*? speed="([0-9.]+)"', net_xml
        )
    }
    names = tracks.lane_names
    lane_limit = np.array([limit.get(n, np.nan) for n in names])
    kinds = np.array(tracks.kinds)
    order = np.lexsort((tracks.step, tracks.agent))
    ag, st, sp = tracks.agent[order], tracks.step[order], tracks.speed[order]
    hd, ln, xy = tracks.heading[order], tracks.lane[order], tracks.xy[order]
    at_step = defaultdict(list)  # every vehicle's rows once a second: the leader search
    for i in np.flatnonzero(st % 10 == 0):
        at_step[int(st[i])].append(i)
    outcome, cause = Counter(), Counter()
    for seg in np.split(np.arange(len(ag)), np.flatnonzero(np.diff(ag)) + 1):
        if kinds[ag[seg[0]]] != "car":
            continue
        s, v = st[seg], sp[seg]
        if len(s) <= HORIZON or (np.diff(s) != 1).any():
            continue
        for i in range(0, len(s) - HORIZON):
            if s[i] < WARMUP or s[i] % 10 or not BAND[0] <= v[i] < BAND[1]:
                continue
            j = i + HORIZON
            slowed, stopped = v[j] < v[i] - SLOWER, v[j] < STOPPED
            lanes = [names[x] for x in ln[seg[i] : seg[j] + 1] if x >= 0]
            passed = sorted({jtype.get(_junction(x), "?") for x in lanes if x.startswith(":")})
            turn = abs(np.angle(np.exp(1j * (hd[seg[j]] - hd[seg[i]])))) > np.pi / 6
            what = "stops" if stopped else "slows" if slowed else "keeps its speed"
            outcome[(what, "+".join(passed) or "no junction", "turn" if turn else "straight")] += 1
            if slowed and not passed:
                cause[_cause(seg, i, j, st, ln, lane_limit, xy, hd, at_step)] += 1
    return {"outcome": outcome, "cause": cause}


def _cause(seg, i, j, st, ln, lane_limit, xy, hd, at_step) -> str:
    """Why a car slowed between rows ``seg[i]`` and ``seg[j]`` with no junction passed."""
    a, b = ln[seg[i]], ln[seg[j]]
    if a >= 0 and b >= 0 and lane_limit[b] < lane_limit[a] - 1.0:
        return "the speed limit drops"
    rows = np.asarray(at_step.get(int(st[seg[j]]), []), int)
    rows = rows[rows != seg[j]]
    fwd = np.array([np.cos(hd[seg[j]]), np.sin(hd[seg[j]])])
    d = xy[rows] - xy[seg[j]]
    along, side = d @ fwd, np.abs(d @ np.array([-fwd[1], fwd[0]]))
    if ((along > 1.0) & (along < LEADER_AHEAD) & (side < LEADER_SIDE)).any():
        return "a vehicle ahead within 40 m"
    return "neither (a junction or queue beyond the horizon)"


def table(counts: dict[str, dict[str, Counter]]) -> str:
    lines = [
        "# Where the simulated traffic slows down",
        "",
        "`python -m experiments.sim_slowdowns` (its docstring says what is counted): cars at "
        f"{BAND[0]:.0f}-{BAND[1]:.0f} m/s, sampled once a second after the warm-up, and what "
        "they do in the next 6 s; slows = 2 m/s or more slower then, stops = under 1 m/s.",
        "",
        "| network | samples | passes | goes | keeps its speed | slows | stops |",
        "|---|---|---|---|---|---|---|",
    ]
    for net, c in counts.items():
        out = c["outcome"]
        n = sum(out.values())
        groups = sorted(
            {(p, t) for _, p, t in out},
            key=lambda g: -sum(out[(w, *g)] for w in ("keeps its speed", "slows", "stops")),
        )
        for p, t in groups:
            row = [out[(w, p, t)] for w in ("keeps its speed", "slows", "stops")]
            m = sum(row)
            if m < 0.01 * n:
                continue
            shares = " | ".join(f"{100 * x / m:.0f}%" for x in row)
            lines.append(f"| {net} | {m} ({100 * m / n:.0f}%) | {p} | {t} | {shares} |")
    lines += ["", "Why cars slow where they pass no junction in the 6 s:", ""]
    lines += ["| network | slowdowns | cause | share |", "|---|---|---|---|"]
    for net, c in counts.items():
        n = sum(c["cause"].values())
        for why, k in c["cause"].most_common():
            lines.append(f"| {net} | {n} | {why} | {100 * k / n:.0f}% |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__, out=RESULTS / "sim_slowdowns")
    ap.add_argument("--networks", nargs="+", default=["berlin_adlershof", "ingolstadt"])
    ap.add_argument("--seconds", type=float, default=600.0, help="simulated after the warm-up")
    ap.add_argument("--seed", type=int, default=7, help="the runs' seed (7)")
    args = ap.parse_args(argv)
    counts = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.networks:
            net = NETWORKS[name]
            work = Path(tmp) / name
            work.mkdir()
            prepared = prepare_network(net.source(work), work / f"{name}.net.xml")
            end = WARMUP / 10 + args.seconds
            routes = make_demand(prepared, work, net.demand, args.seed, end)
            tracks = load_tracks(run_sumo(prepared, routes, work, args.seed, end))
            counts[name] = classify(tracks, prepared.read_text())
            print(f"{name}: {sum(counts[name]['outcome'].values())} samples", file=sys.stderr)
    data = {
        net: {
            "outcome": [[*k, v] for k, v in c["outcome"].items()],
            "cause": dict(c["cause"]),
        }
        for net, c in counts.items()
    }
    data["settings"] = {"networks": args.networks, "seconds": args.seconds, "seed": args.seed}
    write_results(args.out, table(counts), data, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
