"""Where a model's six modes miss: the focal agents' best-of-K endpoint error split into
its along-track and cross-track parts (the agent's heading now), for the agents whose
true endpoint lies straight ahead and for those that turn off it.

    python -m experiments.error_breakdown --run-dir runs/default \\
        --data data/processed/tiny/test --out experiments/results/error_breakdown.md

``--run-dir`` is a run directory or a model folder (without it: the shipped standard
model). An agent "turns" when its true endpoint lies more than ``--turn-offset`` metres to
the side of the line through its current position along its heading. A table row is one
model; several ``--run-dir`` flags give several rows in one report.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments.harness import Arg, add_shared, parser, write_markdown
from hgcrn_jax import pretrained
from hgcrn_jax.prediction import predict_split
from hgcrn_jax.runs import load_model
from hgcrn_jax.shards import load_split


def breakdown(
    ends: np.ndarray, data: dict[str, np.ndarray], turn_offset: float
) -> dict[str, dict[str, float]]:
    """Focal forecast endpoints (S, K, 2), scenario frame -> per group (all, straight,
    turns): count, minFDE@K, mean |along-track| and |cross-track| error of the best
    mode, and the group's share of the summed minFDE@K."""
    ok = data["agent_valid"][:, -1, 0] & data["target_valid"][:, 0, -1]
    gt, ends = data["target"][:, 0, -1][ok], ends[ok]
    state = data["agent_state"][:, -1, 0][ok]
    pos, ahead = state[:, :2], state[:, 4:6]
    side = np.stack([-ahead[:, 1], ahead[:, 0]], -1)
    err = np.linalg.norm(ends - gt[:, None], axis=-1)  # (N, K)
    best = ends[np.arange(len(err)), err.argmin(1)] - gt  # (N, 2)
    fde = err.min(1)
    along, cross = np.abs((best * ahead).sum(-1)), np.abs((best * side).sum(-1))
    turns = np.abs(((gt - pos) * side).sum(-1)) > turn_offset
    out = {}
    for name, sel in (("all", np.ones_like(turns)), ("straight", ~turns), ("turns", turns)):
        out[name] = {
            "count": int(sel.sum()),
            "minFDE": float(fde[sel].mean()) if sel.any() else float("nan"),
            "along": float(along[sel].mean()) if sel.any() else float("nan"),
            "cross": float(cross[sel].mean()) if sel.any() else float("nan"),
            "share": float(fde[sel].sum() / max(fde.sum(), 1e-12)),
        }
    return out


def report(rows: dict[str, dict], command: str, turn_offset: float) -> str:
    lines = [
        "# Where the six modes miss: straight ahead or turning",
        "",
        f"`{command}`: focal agents; the best "
        "mode's endpoint error split along and across the agent's heading now; an agent "
        f"turns when its true endpoint lies over {turn_offset:g} m to the side of its line "
        "ahead. share: the group's part of the summed minFDE@6.",
        "",
        "| model | agents | count | minFDE@6 | along-track | cross-track | share |",
        "|---|---|---|---|---|---|---|",
    ]
    for model, groups in rows.items():
        for name, g in groups.items():
            lines.append(
                f"| {model} | {name} | {g['count']} | {g['minFDE']:.2f} | {g['along']:.2f} | "
                f"{g['cross']:.2f} | {g['share']:.2f} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = parser(
        __doc__,
        checkpoint=Arg(more=(("action", "append"),), help="a run or model folder (repeatable)"),
        data=Path("data/processed/tiny/test"),
    )
    ap.add_argument("--turn-offset", type=float, default=5.0)
    add_shared(ap, "out", Path("experiments/results/error_breakdown.md"))
    args = ap.parse_args(argv)
    rows = {}
    for ckpt in args.checkpoint or [pretrained.path()]:
        m = load_model(ckpt)
        data = load_split(args.data, m.cfg.graph, m.cfg.graph_hash())
        traj, _ = predict_split(m.predict, m.params, data, m.budgets)
        name = "shipped standard" if args.checkpoint is None else str(ckpt)
        rows[name] = breakdown(np.asarray(traj)[:, 0, :, -1], data, args.turn_offset)
    flags = "".join(f" --run-dir {c}" for c in args.checkpoint or [])
    command = f"python -m experiments.error_breakdown{flags} --data {args.data}"
    md = report(rows, command, args.turn_offset)
    write_markdown(args.out, md, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
