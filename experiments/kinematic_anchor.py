"""Can the ranking alone undo the braking prior? The top mode's risk with the agent's own
kinematics as a pseudo-observation: the mode of least

    (1 - lam) * sum_j w_j |end_k - end_j| + lam * |end_k - end_ca|

is ranked first, where w = softmax(scores / T_top) (``prediction.endpoint_risk``, what
``model.top_mode=expected_error`` minimises, lam = 0) and end_ca is the endpoint of the
agent's constant-acceleration path (``model.follow.kinematic_paths``, the kinematic
decoder's prior: held at rest once a braking agent stops). For each model: minFDE@1 of the
focal and of every scored agent on val and test at each lam, lam fitted on val's scored
agents as T_top is, and the behaviour suite's checks (``hgcrn_jax.behaviour``) at each lam.
If lam > 0 passed the suite at no cost on val, the ranking would be the place for a fix;
the table says what it costs.

    python -m experiments.kinematic_anchor --run-dir src/hgcrn_jax/pretrained/standard \\
        runs/quality/kinematic-s0 runs/quality/kinematic-s1 runs/quality/kinematic-s2

Writes ``experiments/results/kinematic_anchor.md`` and ``.json``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from experiments.harness import Arg, add_shared, parser, write_results
from hgcrn_jax import behaviour as bh
from hgcrn_jax.checkpoints import quiet_checkpoint_logs
from hgcrn_jax.errors import UserError
from hgcrn_jax.prediction import endpoint_risk, predict_split, put_first, softmax
from hgcrn_jax.scoring import eligible, load_data

LAMS = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5)


def anchored_probs(
    traj: np.ndarray, scores: np.ndarray, kin_end: np.ndarray, model, lam: float
) -> np.ndarray:
    """traj (..., K, F, 2), raw scores (..., K), kin_end (..., 2) -> the model's
    probabilities with the top mode of the anchored risk first."""
    probs = softmax(scores / model.temperature)
    top_t = model.top_mode_temperature or model.temperature
    risk = endpoint_risk(traj, softmax(scores / top_t))
    off = np.linalg.norm(traj[..., -1, :] - kin_end[..., None, :], axis=-1)  # (..., K)
    return put_first(probs, (1.0 - lam) * risk + lam * off)


def kinematic_ends(data: dict[str, np.ndarray], num_future: int) -> np.ndarray:
    """(S, A, 2) scenario frame: each agent's constant-acceleration endpoint."""
    from hgcrn_jax.model.follow import kinematic_paths

    return np.asarray(kinematic_paths(data, num_future))[..., -1, :]


def split_errors(model, data: dict[str, np.ndarray]) -> dict[str, list[float]]:
    """minFDE@1 of the focal and of the scored agents at each of ``LAMS``."""
    traj, scores = predict_split(model.predict, model.params, data, model.budgets)
    d = {k: v[: len(traj)] for k, v in data.items()}
    kin = kinematic_ends(d, traj.shape[-2])
    gt = d["target"][..., -1, :]
    out = {}
    for name, mask in zip(("focal", "scored"), eligible(d)):
        tr, q, k, g = traj[mask], scores[mask], kin[mask], gt[mask]
        errs = []
        for lam in LAMS:
            top = anchored_probs(tr, q, k, model, lam).argmax(-1)
            end = np.take_along_axis(tr[:, :, -1], top[:, None, None], 1)[:, 0]
            errs.append(float(np.linalg.norm(end - g, axis=-1).mean()))
        out[name] = errs
    return out


def suite_passes(model) -> list[int]:
    """The behaviour suite's checks passed at each of ``LAMS``."""
    from hgcrn_jax.api import Forecaster
    from hgcrn_jax.graph.build import build_graph
    from hgcrn_jax.submission import to_city

    fc = Forecaster(model)
    passed = [0] * len(LAMS)
    for case in bh.suite():
        arrays, _ = build_graph(case.scenario, case.lane_map, model.cfg.graph)
        traj, probs = fc.predict_arrays(arrays, top_mode="probability")
        scores = np.log(np.maximum(probs, 1e-30)) * model.temperature  # softmax-equivalent
        i = int(np.flatnonzero(arrays["agent_track_id"] == case.subject)[0])
        kin = kinematic_ends({k: v[None] for k, v in arrays.items()}, traj.shape[-2])[0]
        city = to_city(traj[None], arrays["origin"][None], arrays["rotation"][None])[0]
        for j, lam in enumerate(LAMS):
            p = anchored_probs(traj[i], scores[i], kin[i], model, lam)
            passed[j] += sum(o.passed for o in bh.evaluate(case, city[i], p))
    return passed


def measure(path: Path, data: Path) -> dict:
    from hgcrn_jax.runs import load_model

    model = load_model(path)
    res = {"model": str(path), "splits": {}}
    for split in ("val", "test"):
        res["splits"][split] = split_errors(model, load_data(data / split, model.cfg)[0])
    val = res["splits"]["val"]["scored"]
    res["fitted_lam"] = LAMS[int(np.argmin(val))]
    res["behaviour"] = suite_passes(model)
    res["checks"] = sum(len(c.checks) for c in bh.suite())
    return res


def _ms(xs: list[float], spec: str = ".2f") -> str:
    a = np.asarray(xs, float)
    return f"{a.mean():{spec}} ± {a.std(ddof=1):{spec}}" if len(a) > 1 else f"{a[0]:{spec}}"


def tables(rows: list[dict], cmd: str) -> str:
    n = rows[0]["checks"]
    lines = [
        "# The top mode's risk anchored on the agent's own kinematics",
        "",
        f"`{cmd}`. The mode of least (1 - lam) x the expected endpoint error (lam = 0: "
        "`model.top_mode=expected_error`, as shipped) + lam x its endpoint's distance to "
        "the constant-acceleration endpoint is ranked first; every K = 6 metric is "
        "unchanged. minFDE@1 (m) over the models (mean ± std); the behaviour suite's "
        f"checks passed of {n} (mean, and the least of the models).",
        "",
        "| lam | val focal | val scored | test focal | test scored | behaviour checks "
        "(mean) | behaviour checks (least) |",
        "|---|---|---|---|---|---|---|",
    ]
    for j, lam in enumerate(LAMS):
        cells = [
            _ms([r["splits"][s][who][j] for r in rows])
            for s in ("val", "test")
            for who in ("focal", "scored")
        ]
        beh = [r["behaviour"][j] for r in rows]
        lines.append(f"| {lam:g} | " + " | ".join(cells) + f" | {np.mean(beh):.1f} | {min(beh)} |")
    lines += [
        "",
        "| model | lam fitted on val (scored agents) | behaviour checks at lam = "
        + " / ".join(f"{lam:g}" for lam in LAMS)
        + " |",
    ]
    lines.append("|---|---|---|")
    for r in rows:
        lines.append(
            f"| {r['model']} | {r['fitted_lam']:g} | "
            + " / ".join(str(b) for b in r["behaviour"])
            + " |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    quiet_checkpoint_logs()
    ap = parser(__doc__)
    add_shared(ap, "models", Arg(required=True, help="runs or model folders"))
    add_shared(ap, "data", Arg(Path("data/processed/tiny"), help="holds val/ and test/"))
    add_shared(ap, "out", Path("experiments/results/kinematic_anchor"))
    args = ap.parse_args(argv)
    try:
        rows = [measure(Path(p), args.data) for p in args.models]
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    cmd = "python -m experiments.kinematic_anchor --run-dir " + " ".join(
        str(p) for p in args.models
    )
    if args.data != Path("data/processed/tiny"):
        cmd += f" --data {args.data}"
    write_results(args.out, tables(rows, cmd), {"lams": list(LAMS), "rows": rows}, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
