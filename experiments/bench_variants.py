"""Two configurations of the model, timed alternately in one process on the same batches
(the train step and batch-1 inference), so both face the same machine state; the ratio
is printed with its spread over the rounds.

    python -m experiments.bench_variants --a model.decoder=anchored --b model.decoder=lanes
        [--data data/processed/tiny] [--preset tiny] [--batch 32] [--steps 10] [--rounds 5]
        [--name TABLE]

Use ``--data`` preprocessed at ``--preset`` (the av2 preset needs its own shards).
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from experiments import harness
from hgcrn_jax.batching import fit_edge_budgets, full_budgets, pack, take
from hgcrn_jax.config import Config, override
from hgcrn_jax.configs import preset
from hgcrn_jax.shards import load_split
from hgcrn_jax.train_step import Trainer


def val_batches(
    data_root: Path, base: Config, batch: int, steps: int
) -> tuple[list[dict], dict[str, np.ndarray]]:
    """Up to ``steps`` packed val batches of ``batch`` scenes, and one scene at batch 1."""
    data = load_split(data_root / "val", base.graph, base.graph_hash())
    budgets = fit_edge_budgets(data, batch)
    n = len(data["agent_mask"]) // batch
    batches = [
        pack(take(data, np.arange(i * batch, (i + 1) * batch)), budgets)
        for i in range(min(n, steps))
    ]
    one = take(data, np.arange(1))
    return batches, pack(one, full_budgets(one, 1))


def time_alternately(
    configs: dict[str, Config], batches: list[dict], single: dict, rounds: int
) -> tuple[dict[str, list[float]], dict[str, list[float]]]:
    """Seconds per train step and per batch-1 forecast of each configuration, one value a
    round; the order of the configurations flips every round."""
    setups = {}
    for name, cfg in configs.items():
        trainer = Trainer(cfg, 10_000)
        state = trainer.init(batches[0])
        state, parts = trainer.train_step(state, batches[0])  # compile
        jax.block_until_ready((parts, trainer.predict(state["params"], single)))
        setups[name] = [trainer, state]
    return alternate(setups, batches, single, rounds)


def alternate(
    setups: dict[str, list], batches: list[dict], single: dict | None, rounds: int
) -> tuple[dict[str, list[float]], dict[str, list[float]]]:
    """The timing loop of ``time_alternately`` over compiled ``[trainer, state]`` pairs
    (each state updated in place), in ``harness.alternate``'s rounds: a turn passes over
    ``batches`` once with the setup, then (unless ``single`` is None) takes 10 batch-1
    forecasts. Returns the seconds per train step and per forecast, by setup."""

    def turn(name: str) -> dict[str, float]:
        trainer, state = setups[name]
        t = time.perf_counter()
        for b in batches:
            state, parts = trainer.train_step(state, b)
        jax.block_until_ready(parts)
        out = {"step": (time.perf_counter() - t) / len(batches)}
        setups[name][1] = state
        if single is not None:
            t = time.perf_counter()
            for _ in range(10):
                pred = trainer.predict(state["params"], single)
            jax.block_until_ready(pred)
            out["infer"] = (time.perf_counter() - t) / 10
        return out

    times = harness.alternate(setups, turn, rounds)
    none = {n: [] for n in setups}, {n: [] for n in setups}  # no round
    return times.get("step", none[0]), times.get("infer", none[1])


def summary(
    step: dict[str, list[float]], infer: dict[str, list[float]], a: str, b: str, key: str, args
) -> tuple[list[dict], dict[str, list[float]]]:
    """The table rows of ``time_alternately``'s timings (medians, in ms) and the ratio
    b / a per round (mean, std) for the train step and batch 1."""
    rows = [
        {
            key: name,
            "train step ms (median)": harness.median_ms(step[name]),
            "batch-1 ms (median)": harness.median_ms(infer[name]),
            "rounds": args.rounds,
        }
        for name in (a, b)
    ]
    ratios = {"train step": harness.mean_std(step, b, a), "batch 1": harness.mean_std(infer, b, a)}
    return rows, ratios


def main(argv: list[str] | None = None) -> int:
    ap = harness.parser(
        __doc__,
        data=Path("data/processed/tiny"),
        preset="tiny",
        batch=32,
        steps=10,
        rounds=5,
        out=harness.RESULTS,
    )
    ap.add_argument("--a", nargs="+", required=True, help="--set overrides of side A")
    ap.add_argument("--b", nargs="+", required=True, help="--set overrides of side B")
    ap.add_argument("--name", default=None, help="the table's name (variants_PRESET)")
    args = ap.parse_args(argv)
    base = override(preset(args.preset), [f"train.batch_size={args.batch}"])
    batches, single = val_batches(args.data, base, args.batch, args.steps)
    a, b = " ".join(args.a), " ".join(args.b)
    configs = {a: override(base, args.a), b: override(base, args.b)}
    step, infer = time_alternately(configs, batches, single, args.rounds)
    rows, ratio = summary(step, infer, a, b, "variant", args)
    extra = {
        "time of B over A, train step (mean, std)": ratio["train step"],
        "time of B over A, batch 1 (mean, std)": ratio["batch 1"],
        "preset": args.preset,
        "batch": args.batch,
    }
    name = args.name or f"variants_{args.preset}"
    harness.write_table(name, rows, list(rows[0]), extra, args.out)
    for row in rows:
        print(
            f"{row['variant']}: step {row['train step ms (median)']:.0f} ms, "
            f"batch 1 {row['batch-1 ms (median)']:.1f} ms"
        )
    print(
        "B / A, train step: {:.3f} +- {:.3f}".format(
            *extra["time of B over A, train step (mean, std)"]
        )
    )
    print(
        "B / A, batch 1:    {:.3f} +- {:.3f}".format(
            *extra["time of B over A, batch 1 (mean, std)"]
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
