"""Sweep runner: train and evaluate every variant of a sweep over seeds, and write the
paper-style table, a JSON and a bar plot.

    python -m experiments.run modeling [--seeds 0 1 2] [--jobs 1] [--quick]
    python -m experiments.run components
    python -m experiments.run ensemble

Each (variant, seed) is a run directory ``<runs>/<sweep>/<variant>-s<seed>`` with a
``sweep_result.json`` once it is trained and evaluated; rerunning the command skips
those and resumes the interrupted ones, so a sweep can span several interrupted runs.
Every finished result (its configuration and per-scene errors included) is also kept in
``<out>/<sweep>-runs.json``, which is committed with the table: a later checkout without
the run directories rebuilds the table from it and trains only what is missing (delete
it to train everything again). A kept result whose configuration is not the variant's
any more is trained again, never reused (the ensemble sweep needs its members' run
directories: its own, or another sweep's run of exactly a member's recipe). The table,
JSON and plot are rewritten after every finished run, so a partial sweep shows what it
has. ``--jobs N`` runs N
variants at once in separate processes (each with 1/N of the cores). A variant with other
graph settings gets its data preprocessed once, from the raw splits the default data was
built from. ``--quick`` runs the whole sweep at toy size (``sweeps.QUICK``).

Results: ``<out>/<sweep>.md`` and ``.json`` with minADE/minFDE/MR at K = 1 and 6 and
brier-minFDE@6 as mean ± std over seeds, the parameter count, the training time and the
off-road rate, per split; and a paired comparison with the sweep's reference variant on
the same scenes (mean per-scene difference of focal minFDE@6 and brier-minFDE@6, and
the p-value of a paired t-test over all scenes and seeds, and the difference seed by
seed). ``--report`` rewrites the outputs from the finished runs alone, training
nothing (after an interruption, or a change of the table). The ensemble sweep also
evaluates the k-means self-ensemble of its members (on endpoints or trajectories,
weighted by probability or not) and its paired gain over the best member.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

from experiments import harness
from experiments.harness import Arg
from experiments.sweeps import QUICK, SWEEPS, Sweep, Variant
from hgcrn_jax.fsutil import write_json_atomic
from hgcrn_jax.metrics import METRIC_COLUMNS

METRICS = METRIC_COLUMNS
SPLITS = ("val", "test")  # those of them the data has
RESULT = "sweep_result.json"


def splits(root: Path) -> tuple[str, ...]:
    return tuple(s for s in SPLITS if (root / s / "manifest.json").is_file())


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in name).strip("-")


def variant_config(v: Variant, seed: int, quick: bool):
    from hgcrn_jax.config import override
    from hgcrn_jax.configs import preset

    extra = [*(QUICK if quick else ()), *v.overrides]
    if not any(o.startswith("train.seed=") for o in v.overrides):
        extra.append(f"train.seed={seed}")
    return override(preset("tiny"), extra)


def data_for(cfg, base: Path, cache: Path, workers: int = 1) -> Path:
    """Preprocessed data of ``cfg``'s graph settings: ``base`` when they match, else
    preprocessed once from the raw splits ``base`` was built from (by ``workers``
    processes)."""
    import data_prep.preprocess as prep
    from hgcrn_jax.shards import read_manifest

    m = read_manifest(base / "train")
    if m["graph_hash"] == cfg.graph_hash():
        return base
    out = cache / f"data-{cfg.graph_hash()}"
    for split in ("train", *splits(base)):
        src = Path(read_manifest(base / split)["source"])
        if not (out / split / "manifest.json").is_file():
            prep.preprocess_split(src, out / split, cfg, 64, workers, log=lambda _: None)
    return out


def per_scene(data, traj, probs) -> dict[str, list[float]]:
    """Focal minFDE@6, brier-minFDE@6 and minFDE@1 of each eligible scene, by id."""
    from hgcrn_jax import metrics
    from hgcrn_jax.scoring import eligible

    focal, _ = eligible(data)
    idx = np.nonzero(focal[:, 0])[0]
    gt = data["target"][idx, 0]
    k = metrics.per_agent(traj[idx, 0], gt, probs[idx, 0])
    f1, p1 = metrics.top1(traj[idx, 0], probs[idx, 0])
    one = metrics.per_agent(f1, gt, p1)
    return {
        "ids": [str(x) for x in data["scenario_id"][idx]],
        "minFDE@6": k["min_fde"].tolist(),
        "brier-minFDE@6": k["brier_min_fde"].tolist(),
        "minFDE@1": one["min_fde"].tolist(),
    }


def _evaluate(run: Path, data_root: Path) -> dict:
    from hgcrn_jax.anchor import anchor_for
    from hgcrn_jax.prediction import predict_split, probabilities
    from hgcrn_jax.runs import load_model
    from hgcrn_jax.scoring import load_data, score

    model = load_model(run)
    out = {}
    for split in splits(data_root):
        data, _, _ = load_data(data_root / split, model.cfg)
        traj, sc = predict_split(model.predict, model.params, data, model.budgets)
        how = model.cfg.model.top_mode
        anchor = anchor_for(how, data, traj.shape[-2])
        probs = probabilities(traj, sc, model.temperature, how, anchor=anchor)
        out[split] = {
            "metrics": score(data, traj, probs, model.cfg.graph.lane_radius),
            "scenes": per_scene(data, traj, probs),
        }
    out["parameters"] = int(sum(np.size(x) for x in _leaves(model.params)))
    return out


def _leaves(tree):
    import jax

    return jax.tree.leaves(tree)


def _folder(sweep_name: str, quick: bool) -> str:
    """A sweep's folder under --runs; the toy-size runs of --quick keep their own."""
    return f"{sweep_name}-quick" if quick else sweep_name


def _key(vname: str, seed: int) -> str:
    return f"{_slug(vname)}-s{seed}"


def _variant(sweep_name: str, vname: str) -> Variant:
    return next(x for x in SWEEPS[sweep_name].variants if x.name == vname)


def run_one(job: tuple) -> dict:
    """Train and evaluate one (variant, seed); return its result (also written)."""
    sweep_name, vname, seed, quick, data, runs = job
    from hgcrn_jax.checkpoints import quiet_checkpoint_logs
    from hgcrn_jax.errors import SchemaMismatchError
    from hgcrn_jax.provenance import read_environment
    from hgcrn_jax.runs import CONFIG_FILE, read_config, train_seconds
    from hgcrn_jax.training import train

    quiet_checkpoint_logs()
    cfg = variant_config(_variant(sweep_name, vname), seed, quick)
    run = runs / _folder(sweep_name, quick) / _key(vname, seed)
    done = run / RESULT
    if done.is_file():
        if read_config(run) != cfg:  # a result of another recipe is not this variant's
            raise SchemaMismatchError(
                run / CONFIG_FILE,
                f"the run holds another configuration than {vname!r} now builds; "
                "move it away to train the variant again",
            )
        res = json.loads(done.read_text())
        res.setdefault("config", cfg.to_dict())  # a result written before it was recorded
        return res
    root = data_for(cfg, data, runs / _folder(sweep_name, quick))
    train(cfg, root, run, log=lambda *_: None)
    res = {
        "variant": vname,
        "seed": seed,
        "train_seconds": train_seconds(run),  # summed over resumed invocations
        "config": cfg.to_dict(),
        "environment": read_environment(run),
        **_evaluate(run, root),
    }
    write_json_atomic(done, res)
    return res


def kept_result(store: dict, job: tuple) -> dict | None:
    """The result ``store`` keeps for ``job``, if it was trained with the configuration
    the variant builds now (else None: it is trained again)."""
    _, vname, seed, _, _, _ = job
    r = store.get(_key(vname, seed))
    return r if r is not None and _same_config(r, job) else None


def other_stores(out: Path, sweep_name: str, quick: bool) -> dict[str, dict]:
    """The kept results of every other sweep in ``out`` (not the ensemble's, whose
    members' run folders are read again), by sweep name; read once per invocation."""
    suffix = "-quick" if quick else ""
    files = {n: out / f"{n}{suffix}-runs.json" for n in sorted(SWEEPS)}
    return {
        n: json.loads(f.read_text())
        for n, f in files.items()
        if n not in (sweep_name, "ensemble") and f.is_file()
    }


def reused_result(others: dict[str, dict], job: tuple, folders: Path | None = None) -> dict | None:
    """A finished run of another sweep (``other_stores``) with exactly the configuration
    ``job`` builds (the components sweep's GCM-2 is the modeling sweep's HeteroGCN: the
    default recipe), renamed to this variant, with ``reused_from`` naming it: training it
    again would repeat the same recipe. As with this sweep's own kept runs, the
    configuration is compared, not the data folder. With ``folders`` (the runs root),
    only a run whose folder is still there with its result (what an ensemble member
    needs: its parameters)."""
    for other, store in others.items():
        for key, r in store.items():
            if r.get("seed") == job[2] and _same_config(r, job):
                if (
                    folders is not None
                    and not (folders / _folder(other, job[3]) / key / RESULT).is_file()
                ):
                    continue
                return {**r, "variant": job[1], "reused_from": f"{other}/{key}"}
    return None


def _same_config(r: dict, job: tuple) -> bool:
    from hgcrn_jax.config import Config

    sweep_name, vname, seed, quick, _, _ = job
    try:
        return Config.from_dict(r["config"]) == variant_config(
            _variant(sweep_name, vname), seed, quick
        )
    except (KeyError, TypeError, ValueError):  # a configuration of an older version
        return False


def _fmt(v: list[float]) -> str:
    a = np.asarray(v, float)
    sd = a.std(ddof=1) if len(a) > 1 else 0.0
    return f"{a.mean():.2f} ± {sd:.2f}"


def _differences(a: dict, b: dict, split: str, metric: str) -> list[float]:
    """Per-scene a - b of two runs (of one seed), over the scenes both have."""
    x, y = a[split]["scenes"], b[split]["scenes"]
    pos = {s: i for i, s in enumerate(y["ids"])}
    return [x[metric][i] - y[metric][pos[s]] for i, s in enumerate(x["ids"]) if s in pos]


def paired(a: list[dict], b: list[dict], split: str, metric: str) -> tuple[float, float, int]:
    """Mean per-scene difference a - b (over the scenes both have, in the runs of the
    seeds both have) and a paired t-test p-value. Scenes of different seeds are pooled as
    if independent, so the p-value is optimistic where seeds vary much."""
    from scipy import stats

    by_seed = {r["seed"]: r for r in b}
    # only runs of the same seed are a pair
    d = np.asarray(
        [
            x
            for r in a
            if r["seed"] in by_seed
            for x in _differences(r, by_seed[r["seed"]], split, metric)
        ]
    )
    if len(d) < 2 or np.allclose(d, 0):
        return float(d.mean()) if len(d) else 0.0, 1.0, len(d)
    return float(d.mean()), float(stats.ttest_1samp(d, 0.0).pvalue), len(d)


def per_seed(a: list[dict], b: list[dict], split: str, metric: str) -> dict[int, float]:
    """The paired mean difference a - b seed by seed (the seeds both have): whether a
    pooled difference holds in every seed or comes from one."""
    by_seed = {r["seed"]: r for r in b}
    return {
        r["seed"]: float(np.mean(_differences(r, by_seed[r["seed"]], split, metric) or [0.0]))
        for r in a
        if r["seed"] in by_seed
    }


def table(sweep: Sweep, results: dict[str, list[dict]], split: str) -> str:
    head = [
        "variant",
        "seeds",
        *METRICS,
        "off-road end.",
        "params",
        "train min",
        f"Δ minFDE@6 vs {sweep.reference} (p; by seed)",
        "Δ brier (p; by seed)",
        "paper minFDE@6 / brier",
    ]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    ref = results.get(sweep.reference, [])
    for v in sweep.variants:
        rs = results.get(v.name, [])
        if not rs:
            continue
        m = [r[split]["metrics"]["model/focal"] for r in rs]
        cells = [v.name, str(len(rs))] + [_fmt([x[c] for x in m]) for c in METRICS]
        cells.append(_fmt([x.get("offroad_endpoints", np.nan) for x in m]))
        cells.append(f"{rs[0]['parameters']:,}")
        cells.append(_fmt([r["train_seconds"] / 60 for r in rs]))
        for metric in ("minFDE@6", "brier-minFDE@6"):
            if ref and v.name != sweep.reference:
                d, p, _ = paired(rs, ref, split, metric)
                seeds = " ".join(f"{x:+.2f}" for x in per_seed(rs, ref, split, metric).values())
                cells.append(f"{d:+.2f} ({p:.2g}; {seeds})")
            else:
                cells.append("—")
        cells.append(f"{v.paper[0]:.2f} / {v.paper[1]:.2f}" if v.paper else "")
        lines.append("| " + " | ".join(cells) + " |")
    if ref:
        c = ref[0][split]["metrics"]["constant_velocity/focal"]
        cells = ["constant velocity", "—"] + [f"{c[k]:.2f}" for k in METRICS]
        lines.append("| " + " | ".join(cells + ["", "", "", "", "", ""]) + " |")
    return "\n".join(lines)


def plot(sweep: Sweep, results: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hgcrn_jax.viz import save_figure

    names = [v.name for v in sweep.variants if results.get(v.name)]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), dpi=100)
    for ax, metric in zip(axes, ("minFDE@6", "brier-minFDE@6")):
        for j, split in enumerate([s for s in SPLITS if s in results[names[0]][0]]):
            vals = [[r[split]["metrics"]["model/focal"][metric] for r in results[n]] for n in names]
            mean = [np.mean(v) for v in vals]
            sd = [np.std(v, ddof=1) if len(v) > 1 else 0.0 for v in vals]
            x = np.arange(len(names)) + (j - 0.5) * 0.38
            ax.bar(x, mean, 0.38, yerr=sd, capsize=3, label=split)
        ax.set_xticks(np.arange(len(names)), names, rotation=30, ha="right", fontsize=8)
        ax.set_title(f"focal {metric} (mean ± sd over seeds)", fontsize=10)
        ax.legend(fontsize=8)
    fig.suptitle(sweep.title, fontsize=11)
    fig.tight_layout()
    save_figure(fig, path)


def member_dir(r: dict, runs: Path, sweep_name: str, quick: bool) -> Path:
    """A result's run folder: its own, or that of the other sweep's run it reuses."""
    if r.get("reused_from"):
        other, key = r["reused_from"].split("/")
        return runs / _folder(other, quick) / key
    return runs / _folder(sweep_name, quick) / _key(r["variant"], r["seed"])


def ensemble_rows(sweep: Sweep, results: dict[str, list[dict]], args) -> dict:
    """The k-means self-ensemble of the sweep's members, every clustering (endpoints or
    trajectories, weighted by probability or not): each member predicts each split once,
    on its own graphs (the preprocessed folder of its graph settings), and the pooled
    forecasts are clustered each way. Per split: the metrics and the per-scene errors."""
    from hgcrn_jax.ensemble import MODES, WEIGHTS, forecast, predict_members
    from hgcrn_jax.runs import load_model
    from hgcrn_jax.scoring import load_data, score

    rs = [results[v.name][0] for v in sweep.variants if results.get(v.name)]
    models = [load_model(member_dir(r, args.runs, sweep.name, args.quick)) for r in rs]
    cache = args.runs / _folder(sweep.name, args.quick)
    cfg = models[0].cfg
    ways: dict[str, dict] = {f"{m}, {w}": {} for m in MODES for w in WEIGHTS}
    for split in splits(args.data):

        def arrays(c, split=split):
            return load_data(data_for(c, args.data, cache) / split, c)[0]

        m_traj, m_probs, first = predict_members(models, arrays)
        for mode in MODES:
            for w in WEIGHTS:
                traj, probs = forecast(m_traj, m_probs, first, mode, w, cfg.model.top_mode)
                ways[f"{mode}, {w}"][split] = {
                    "metrics": score(first, traj, probs, cfg.graph.lane_radius),
                    "scenes": per_scene(first, traj, probs),
                }
    return {"members": [r["variant"] for r in rs], "ways": ways}


def ensemble_table(ens: dict, results: dict[str, list[dict]], present: tuple[str, ...]):
    """The ensemble's rows beside the best single member (chosen on val brier-minFDE@6,
    else on the first split) and the members' mean, with the paired per-scene gain over
    that member: (lines of markdown, the JSON summary without per-scene errors)."""
    pick = "val" if "val" in present else present[0]
    members = [rs[0] for rs in results.values() if rs]
    chosen = min(members, key=lambda r: r[pick]["metrics"]["model/focal"]["brier-minFDE@6"])
    gains = ("minFDE@6", "minFDE@1", "brier-minFDE@6")
    head = ["forecaster", *METRICS, "off-road end.", *(f"Δ {g} vs best (p)" for g in gains)]
    md = [
        f"### self-ensemble of {len(ens['members'])} members",
        "",
        f"Best single member: {chosen['variant']}, the least {pick} brier-minFDE@6. Δ: the "
        "ensemble minus that member on the same scenes, mean over the focal agents, and "
        "the p-value of a paired t-test."
        + (
            f" On {pick} the member was chosen on the same scenes, which favours it: "
            "the other split's Δ is the fair one."
            if len(present) > 1
            else ""
        ),
        "",
    ]
    summary: dict = {"members": ens["members"], "best_member": chosen["variant"], "chosen_on": pick}
    for split in present:
        md += [f"#### {split} split", "", "| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
        best = chosen[split]["metrics"]["model/focal"]
        cells = [f"best single member ({chosen['variant']})"]
        cells += [f"{best[m]:.2f}" for m in METRICS]
        cells.append(f"{best.get('offroad_endpoints', np.nan):.3f}")
        md.append("| " + " | ".join(cells) + " | | | |")
        mean = [r[split]["metrics"]["model/focal"] for r in members]
        cells = [f"the {len(members)} members, mean ± sd"]
        cells += [_fmt([x[m] for x in mean]) for m in METRICS]
        cells.append(_fmt([x.get("offroad_endpoints", np.nan) for x in mean]))
        md.append("| " + " | ".join(cells) + " | | | |")
        for way, by_split in ens["ways"].items():
            e = by_split[split]["metrics"]["model/focal"]
            cells = [f"k-means on {way}"] + [f"{e[m]:.2f}" for m in METRICS]
            cells.append(f"{e.get('offroad_endpoints', np.nan):.3f}")
            pseudo = {"seed": chosen["seed"], split: by_split[split]}
            deltas = {}
            for g in gains:
                d, p, n = paired([pseudo], [chosen], split, g)
                deltas[g] = {"mean": d, "p": p, "scenes": n}
                cells.append(f"{d:+.2f} ({p:.2g})")
            summary.setdefault("ways", {}).setdefault(way, {})[split] = {
                "metrics": by_split[split]["metrics"],
                "gain_over_best_member": deltas,
            }
            md.append("| " + " | ".join(cells) + " |")
        md.append("")
    return md, summary


def kept(job: tuple, store: dict, others: dict[str, dict], runs: Path, fresh: set) -> dict | None:
    """The finished result of ``job``, training nothing: its run folder's, else the one
    this sweep keeps in ``store``, else another sweep's run of the same configuration
    (the ensemble's members need a run folder: theirs or such a run's). A result not yet
    in ``store`` is put there and its key added to ``fresh``; None: to be trained."""
    key = _key(job[1], job[2])
    if (runs / _folder(job[0], job[3]) / key / RESULT).is_file():
        r = run_one(job)  # reads the finished run's result, trains nothing
    elif job[0] != "ensemble":
        if (r := kept_result(store, job)) is not None:
            return r
        r = reused_result(others, job)  # kept as this sweep's, naming its origin
    else:  # a member needs a run folder: another sweep's run of its recipe, if kept
        r = reused_result(others, job, folders=runs)
    if r is not None:
        store[key] = r
        fresh.add(key)
    return r


def main(argv: list[str] | None = None) -> int:
    ap = harness.parser(
        __doc__,
        seeds=[0, 1, 2],
        jobs=Arg(1, help="variants trained at once (1)"),
        data=Path("data/processed/tiny"),
        runs=Path("runs/sweeps"),
        out=harness.RESULTS,
    )
    ap.add_argument("sweep", choices=sorted(SWEEPS))
    ap.add_argument("--quick", action="store_true", help="the whole sweep at toy size")
    ap.add_argument(
        "--report", action="store_true", help="rewrite the outputs from finished runs only"
    )
    args = ap.parse_args(argv)
    sweep = SWEEPS[args.sweep]
    seeds = [0] if sweep.name == "ensemble" else args.seeds
    jobs = [
        (sweep.name, v, s, args.quick, args.data, args.runs)
        for v, s in harness.grid([v.name for v in sweep.variants], seeds)
    ]
    suffix = "-quick" if args.quick else ""
    store_file = args.out / f"{sweep.name}{suffix}-runs.json"
    store = json.loads(store_file.read_text()) if store_file.is_file() else {}
    others = other_stores(args.out, sweep.name, args.quick)
    fresh: set[str] = set()
    done, todo = harness.resume(jobs, lambda job: kept(job, store, others, args.runs, fresh))
    results: dict[str, list[dict]] = {v.name: [] for v in sweep.variants}
    for r in done.values():
        results[r["variant"]].append(r)
    if fresh:  # kept with the others, as a run finished now would be
        write_json_atomic(store_file, store)
    if args.report:  # the finished runs only
        if any(results.values()):
            print("\n".join(write_outputs(sweep, results, args, seeds, final=not todo)))
        print(
            f"{args.sweep}: {len(jobs) - len(todo)} runs finished, {len(todo)} not", file=sys.stderr
        )
        return 0
    if any(results.values()):
        write_outputs(sweep, results, args, seeds)
    # every graph setting's data is built here first, on every core: parallel jobs must
    # not build the same folder at once
    for v in sweep.variants:
        if any(job[1] == v.name for job in todo):
            data_for(
                variant_config(v, 0, args.quick),
                args.data,
                args.runs / _folder(sweep.name, args.quick),
                workers=os.cpu_count() or 1,
            )

    def finished(_job: tuple, r: dict) -> None:
        results[r["variant"]].append(r)
        store[_key(r["variant"], r["seed"])] = r
        write_json_atomic(store_file, store)
        write_outputs(sweep, results, args, seeds)

    def started(job: tuple) -> None:
        print(f"{sweep.name}: {job[1]} seed {job[2]}", file=sys.stderr)

    harness.run_cells(todo, run_one, finished, jobs=args.jobs, log=started)
    md = write_outputs(sweep, results, args, seeds, final=True)
    print("\n".join(md))
    return 0


def write_outputs(sweep: Sweep, results: dict[str, list[dict]], args, seeds, final=False):
    """Write the sweep's table, JSON and plot from the results so far (the ensemble's
    rows only once every member is trained: ``final``); return the table's lines."""
    for rs in results.values():
        rs.sort(key=lambda r: r["seed"])
    suffix = "-quick" if args.quick else ""
    md = [f"## {sweep.title}", ""]
    present = splits(args.data)
    for split in present:
        md += [f"### focal agents, {split} split", "", table(sweep, results, split), ""]
    reused = [
        f"{r['variant']} seed {r['seed']}: {r['reused_from']}"
        for rs in results.values()
        for r in rs
        if r.get("reused_from")
    ]
    if reused:
        md += [
            "Runs of another sweep with the same configuration, not trained again: "
            + "; ".join(reused)
            + ".",
            "",
        ]
    summary: dict = {
        "sweep": sweep.name,
        "quick": args.quick,
        "seeds": seeds,
        "results": {
            n: [
                {k: v for k, v in r.items() if k not in (*SPLITS, "config")}
                | {s: r[s]["metrics"] for s in present}
                for r in rs
            ]
            for n, rs in results.items()
        },
    }
    if sweep.name == "ensemble" and final:
        lines, summary["ensemble"] = ensemble_table(
            ensemble_rows(sweep, results, args), results, present
        )
        md += lines
    harness.write_results(args.out / f"{sweep.name}{suffix}", "\n".join(md), summary)
    plot(sweep, results, args.out / f"{sweep.name}{suffix}.png")
    return md


if __name__ == "__main__":
    from hgcrn_jax.hostenv import use_hugepages

    use_hugepages()  # XLA's buffers on huge pages: started again once with the tunable
    raise SystemExit(main())
