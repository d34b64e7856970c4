"""How often the E1 search-depth cap binds: the share of observed (agent, snapshot)
pairs whose depth by the paper's rule, ceil(speed * horizon / gap), is above the cap of
each preset, on the embedded data and on the real AV2 sample; beside the cap before
it was derived from ``graph.depth_cap_speed`` (20 at av2, 8 at tiny). With
``--processed`` (a preprocessed split), also where the true endpoints lie against the
lanes E1 reaches: what the on-road term judges with ``train.road_lanes=reachable``.

    python -m experiments.e1_depth --data data/sim/train --real ../shared/data/av2 \
        --processed data/processed/tiny/train

Writes ``experiments/results/e1_depth.md``, keeping the sections written by hand after
its own (from the first ``## `` heading on). Speeds are each snapshot's mean speed over its
observed displacements (``graph.edges.snapshot_speed``); the gap is the preset's lane
spacing (a scene's mean gap is about that).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments.harness import add_shared, parser, write_markdown
from hgcrn_jax.config import Config
from hgcrn_jax.configs import PRESETS
from hgcrn_jax.io.av2 import list_scenario_dirs, read_scenario_dir
from hgcrn_jax.metrics import distance_to_lanes
from hgcrn_jax.model.losses import ROAD_MARGIN, loss_agents, moving_road_users
from hgcrn_jax.scenario import STEP_S
from hgcrn_jax.shards import load_split, read_manifest

HEADER = """# The E1 search-depth cap: how often it binds

`python -m experiments.e1_depth --data data/sim/train --real ../shared/data/av2` (the
first {limit} training scenes). A cell is the share of observed (agent, snapshot) pairs
whose depth by the paper's rule is above the cap; in brackets, above the cap before it
was derived from `graph.depth_cap_speed`.

"""
OLD_CAPS = {"av2": 20, "av1": 20, "tiny": 8, "standard": 8}


def snapshot_speeds(dirs: list[Path], tau: int = 5, observed: int = 50) -> np.ndarray:
    out = []
    for d in dirs:
        s, _ = read_scenario_dir(d)
        pos, val = (
            s.positions[:, s.num_observed - observed : s.num_observed],
            s.valid[:, s.num_observed - observed : s.num_observed],
        )
        step = np.linalg.norm(np.diff(pos, axis=1), axis=-1)
        ok = val[:, 1:] & val[:, :-1]
        step = np.where(ok, step, 0.0)
        P = observed // tau
        # the group of snapshot p holds steps p*tau .. p*tau + tau - 1 (its first has no
        # predecessor inside the window for p = 0)
        s_ = np.concatenate([np.zeros((len(step), 1)), step], 1).reshape(len(step), P, tau)
        o_ = np.concatenate([np.zeros((len(ok), 1), bool), ok], 1).reshape(len(ok), P, tau)
        seen = val[:, tau - 1 :: tau]
        v = s_.sum(-1) / np.maximum(o_.sum(-1), 1) / STEP_S
        out.append(v[seen & (o_.sum(-1) > 0)])
    return np.concatenate(out)


def report(speeds: dict[str, np.ndarray]) -> str:
    lines = [
        "| preset | cap (nodes) | binds at | old cap | "
        + " | ".join(f"{name}: share over cap (old cap)" for name in speeds)
        + " |",
        "|---" * (4 + len(speeds)) + "|",
    ]
    for name, cfg in PRESETS.items():
        g = cfg.graph
        cells = [name, str(g.max_depth), f"{g.depth_cap_speed:.0f} m/s", str(OLD_CAPS[name])]
        for v in speeds.values():
            depth = np.ceil(v * g.horizon_s / g.lane_spacing)
            now, old = np.mean(depth > g.max_depth), np.mean(depth > OLD_CAPS[name])
            cells.append(f"{100 * now:.2f}% ({100 * old:.1f}%)")
        lines.append("| " + " | ".join(cells) + " |")
    stats = ", ".join(
        f"{n}: {len(v)} pairs, speed p50 {np.percentile(v, 50):.1f}, "
        f"p99 {np.percentile(v, 99):.1f}, max {v.max():.1f} m/s"
        for n, v in speeds.items()
    )
    return "\n".join(lines) + f"\n\n{stats}\n"


def endpoint_reach(data: dict[str, np.ndarray], lane_radius: float) -> dict[str, np.ndarray]:
    """Preprocessed scenes -> for the agents the on-road term judges (moving road users of
    a dynamic type, observed now, their true endpoint inside the lane crop): whether each
    is the focal agent, its true endpoint's distance (m) to the nearest lane node its E1
    set reaches at the last snapshot and to the nearest lane piece of the scene, and
    whether the endpoint lies ahead of the farthest reachable node along the heading."""
    out: dict[str, list] = {"focal": [], "reachable": [], "any": [], "beyond": []}
    inside = np.linalg.norm(data["target"][:, :, -1], axis=-1) < lane_radius - ROAD_MARGIN
    judged = np.asarray(loss_agents(data, PRESETS["tiny"].train) & moving_road_users(data)) & inside
    for s in range(len(data["agent_mask"])):
        e1, m = data["e1"][s, -1], data["e1_mask"][s, -1]
        lm = data["lane_mask"][s]
        coord, vec = data["lane_coord"][s], data["lane_feat"][s, :, 2:4]
        state = data["agent_state"][s, -1]
        for a in np.nonzero(judged[s])[0]:
            reach = coord[e1[1][m & (e1[0] == a)]]
            if not len(reach):
                continue
            goal, pos, heading = data["target"][s, a, -1], state[a, :2], state[a, 4:6]
            out["focal"].append(a == 0)
            out["reachable"].append(np.linalg.norm(reach - goal, axis=-1).min())
            out["any"].append(float(distance_to_lanes(goal[None], coord[lm], vec[lm])[0]))
            out["beyond"].append((goal - pos) @ heading > ((reach - pos) @ heading).max())
    return {k: np.asarray(v) for k, v in out.items()}


def reach_report(r: dict[str, np.ndarray], source: Path, scenes: int) -> str:
    lines = [
        "## Where the true endpoints lie against the lanes E1 reaches",
        "",
        f"`--processed {source}` ({scenes} scenes): the agents the on-road term judges "
        f"(moving road users, endpoint inside the lane crop). A cell is the share whose "
        f"true endpoint is farther than {ROAD_MARGIN:.0f} m (`losses.ROAD_MARGIN`) from "
        "the road as `train.road_lanes` defines it: the nearest reachable lane node "
        "(`reachable`) or the nearest lane piece of the scene (`all`). A mode placed "
        "where the truth is would be pulled back by the `reachable` term that often.",
        "",
        "| agents | count | off the reachable lanes | of which ahead of the farthest "
        "reachable node | off every lane (`all`) |",
        "|---|---|---|---|---|",
    ]
    for name, sel in (("judged agents", np.ones_like(r["focal"])), ("focal", r["focal"])):
        off = r["reachable"][sel] > ROAD_MARGIN
        ahead = off & r["beyond"][sel]
        lines.append(
            f"| {name} | {int(sel.sum())} | {100 * off.mean():.1f}% | "
            f"{100 * ahead.mean():.1f}% | {100 * np.mean(r['any'][sel] > ROAD_MARGIN):.1f}% |"
        )
    return "\n".join(lines) + "\n"


def kept_sections(path: Path) -> str:
    """What was written by hand after the generated part: from its first ``## `` heading
    that the script does not write itself."""
    if not path.is_file():
        return ""
    text = path.read_text()
    own = "## Where the true endpoints lie"
    parts = text.split("\n## ")
    rest = ["## " + p for p in parts[1:] if not ("## " + p).startswith(own)]
    return "\n" + "\n".join(rest) if rest else ""


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__, data=Path("data/sim/train"), real=None, limit=600)
    ap.add_argument(
        "--processed",
        type=Path,
        default=None,
        help="a preprocessed split (any graph settings): adds the endpoints' reach table",
    )
    add_shared(ap, "out", Path("experiments/results/e1_depth.md"))
    args = ap.parse_args(argv)
    speeds = {"embedded": snapshot_speeds(list_scenario_dirs(args.data)[: args.limit])}
    if args.real is not None:
        speeds["real AV2 sample"] = snapshot_speeds(list_scenario_dirs(args.real))
    md = HEADER.format(limit=args.limit) + report(speeds)
    if args.processed is not None:
        # the split's own graph settings (its manifest's): any preset's or crop's data
        cfg = Config.from_dict(read_manifest(args.processed)["config"])
        data = load_split(args.processed, cfg.graph, cfg.graph_hash())
        md += "\n" + reach_report(
            endpoint_reach(data, cfg.graph.lane_radius), args.processed, len(data["agent_mask"])
        )
    md += kept_sections(args.out)
    write_markdown(args.out, md, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
