"""Where a fast car's modes leave a free road, measured: the lateral end of the training
split's moving vehicles by speed (the prior a model learns), and each model's modes on the
behaviour suite's free roads, split into what the lane pointer and the goal head put there.

    python -m experiments.fast_drift --data data/processed/tiny \\
        --runs runs/quality/kinematic-s0 runs/quality/kinematic-s1 runs/quality/kinematic-s2

1. The prior. For every vehicle of ``--data``'s ``train`` split that moves faster than
   ``MIN_SPEED`` at the last observed step and is seen 6 s later: its end in its own frame
   then (x along its heading, y to its left). By speed now: the mean and median lateral
   end, the shares that end more than ``SIDE_M`` to the right and to the left (a lane
   change, a turn or a bend), and the share whose end lies beyond the lane crop of each
   model (``graph.lane_radius`` from the focal agent): there the map says nothing.
2. The models (``--runs``, and the shipped model unless ``--no-shipped``). On each
   ``free_road_<v>`` scene of ``hgcrn_jax.behaviour`` (a straight road, a steady car, no
   junction), each mode's lateral offset at 6 s from the focal lane's centre is split into
   the decoder's parts: the lane pointer's anchor (``LaneAnchor``, on the lane or on the
   kinematic endpoint) and the goal head's learnt offset from it, which add up to the
   mode's end on a road with no one ahead (a test holds them so). The row gives the mode
   that ends farthest right, and the right curb's margin (``LANE_WIDTH / 2``): a negative
   margin fails the suite's "every mode on the road" (which reads every point of every
   mode; this table reads the ends). Only decoders with lane goals (``lanes``,
   ``kinematic``, ``worlds``) have the parts; others show their total alone.

Writes ``experiments/results/fast_drift.md`` and ``.json``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from experiments.harness import Arg, add_shared, machine, markdown, parser, write_results
from hgcrn_jax.anchor import frames_now
from hgcrn_jax.checkpoints import quiet_checkpoint_logs
from hgcrn_jax.errors import UserError
from hgcrn_jax.model.graph_batch import COORD_SCALE  # the network's units: 10 m
from hgcrn_jax.scenario import OBJECT_TYPES

MIN_SPEED = 3.0  # m/s: the slowest vehicle the prior's table counts
SIDE_M = 1.5  # metres left or right of the heading line at 6 s: it left its line
SPEED_BINS = (3.0, 8.0, 12.0, 15.0, 18.0, 22.0, np.inf)  # m/s, the speed now
SPEEDS = (5.0, 10.0, 15.0, 20.0, 25.0)  # the behaviour suite's free roads
PARTS = ("lane_anchor", "goal_head")  # the decoder modules whose outputs are the parts


def lateral_ends(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per moving vehicle (seen at the last observed step and 6 s later): its speed now
    (m/s), its end at 6 s in its own frame (m), and that end's distance from the focal
    agent (m: where it stands against a lane crop)."""
    pos, vel, head, side, headed = frames_now(data)  # each agent's frame now
    speed = np.linalg.norm(vel, axis=-1)
    keep = (
        data["agent_mask"]
        & data["agent_valid"][:, -1]
        & data["target_valid"][..., -1]
        & (data["agent_type"] == OBJECT_TYPES.index("vehicle"))
        & (speed > MIN_SPEED)
        & headed
    )
    end = data["target"][..., -1, :][keep]  # (n, 2) scenario frame
    rel = end - pos[keep]
    x, y = np.sum(rel * head[keep], -1), np.sum(rel * side[keep], -1)
    # the scenario frame is centred on the focal agent now
    return {"speed": speed[keep], "x": x, "y": y, "from_focal": np.linalg.norm(end, axis=-1)}


def prior_table(r: dict[str, np.ndarray], crops: list[float]) -> list[dict]:
    """By speed now: the lateral ends and the share beyond each crop (metres)."""
    rows = []
    for lo, hi in zip(SPEED_BINS[:-1], SPEED_BINS[1:], strict=True):
        m = (r["speed"] >= lo) & (r["speed"] < hi)
        if not m.any():
            continue
        y = r["y"][m]
        rows.append(
            {
                "speed now (m/s)": f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">= {lo:g}",
                "vehicles": int(m.sum()),
                "lateral end, mean (m)": float(y.mean()),
                "lateral end, median (m)": float(np.median(y)),
                f"ends > {SIDE_M:g} m right": float((y < -SIDE_M).mean()),
                f"ends > {SIDE_M:g} m left": float((y > SIDE_M).mean()),
                **{f"ends beyond {c:g} m": float((r["from_focal"][m] > c).mean()) for c in crops},
            }
        )
    return rows


def decoder_parts(fc, case) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The subject's modes (K, F, 2), city frame, and the outputs of the decoder's parts
    for it (the focal agent: row 0), in metres in its own frame, eagerly (no jit) so that
    each part's call is seen."""
    import flax.linen as nn
    import jax

    seen: dict[str, np.ndarray] = {}

    def record(next_fun, args, kwargs, context):
        out = next_fun(*args, **kwargs)
        if context.method_name == "__call__" and context.module.name in PARTS:
            seen[context.module.name] = np.asarray(out)[0] / COORD_SCALE
        return out

    with nn.intercept_methods(record), jax.disable_jit():
        traj, _ = fc.forecast_scenario(case.scenario, case.lane_map, all_agents=True)[case.subject]
    return traj, seen


def model_rows(label: str, fc) -> list[dict]:
    from hgcrn_jax import behaviour as bh

    rows = []
    for v in SPEEDS:
        case = bh.free_road(v)
        traj, parts = decoder_parts(fc, case)
        # road frame: x along the road, y to the left; the focal lane's centre at -W/2
        lateral = bh.POSE.to_local(traj[:, -1])[:, 1] + bh.LANE_WIDTH / 2  # (K,)
        k = int(np.argmin(lateral))
        row = {
            "model": label,
            "lane crop (m)": fc.cfg.graph.lane_radius,
            "v (m/s)": v,
            "rightmost mode's lateral at 6 s (m)": float(lateral[k]),
            "its anchor (m)": None,
            "its goal head offset (m)": None,
            "right curb margin (m)": float(lateral.min() + bh.LANE_WIDTH / 2),
            "modes' lateral, mean (m)": float(lateral.mean()),
        }
        if set(PARTS) <= set(parts) and parts["goal_head"].shape[-1:] == (2,):
            row["its anchor (m)"] = float(parts["lane_anchor"][k, 1])
            row["its goal head offset (m)"] = float(parts["goal_head"][k, 1])
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    quiet_checkpoint_logs()
    ap = parser(__doc__)
    add_shared(ap, "data", Arg(Path("data/processed/tiny"), help="holds train/ (preprocessed)"))
    add_shared(ap, "preset", "tiny")
    add_shared(ap, "models", Arg([], help="run or model folders", aliases=("--runs",)))
    ap.add_argument("--no-shipped", action="store_true", help="leave the shipped model out")
    add_shared(ap, "out", Path("experiments/results/fast_drift"))
    args = ap.parse_args(argv)
    from hgcrn_jax.api import Forecaster
    from hgcrn_jax.configs import preset
    from hgcrn_jax.scoring import load_data

    try:
        cfg = preset(args.preset)
        data, _, _ = load_data(args.data / "train", cfg)
        models = [] if args.no_shipped else [("shipped standard", Forecaster.pretrained())]
        models += [(str(r), Forecaster.from_run(Path(r))) for r in args.models]
        crops = sorted({fc.cfg.graph.lane_radius for _, fc in models} or {cfg.graph.lane_radius})
        prior = prior_table(lateral_ends(data), crops)
        rows = [row for label, fc in models for row in model_rows(label, fc)]
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    cmd = f"python -m experiments.fast_drift --data {args.data} --preset {args.preset}"
    if args.models:
        cmd += " --runs " + " ".join(map(str, args.models))
    cmd += " --no-shipped" * args.no_shipped
    md = [
        "# Where a fast car's modes leave a free road\n",
        f"`{cmd}`. What each column is: the script's docstring.\n",
        f"## The training split's moving vehicles ({args.data / 'train'})\n",
        markdown(prior, list(prior[0]) if prior else []),
        "\n## The models' modes on the behaviour suite's free roads\n",
        markdown(rows, list(rows[0]) if rows else []),
    ]
    write_results(
        args.out,
        "\n".join(md),
        {"command": cmd, "machine": machine(), "prior": prior, "models": rows},
        echo=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
