"""Where the braking prior is undone: the top mode ranked with the agent's own
kinematics, on the same networks. Rankings (``RANKINGS``), each choosing among the same
six modes, so every K = 6 metric is unchanged:

- ``expected_error``: the learnt ranking alone, argmin_k sum_j w_j |end_k - end_j|,
  w = softmax(scores / T_top) (``prediction.endpoint_risk``);
- ``blend 0.2``: for every agent, (1 - lam) x that risk + lam x |end_k - end_ca|, end_ca
  the endpoint of its constant-acceleration path (``anchor.kinematic_ends``: held at rest
  once a braking agent stops);
- ``kinematic, stops allowed``: the learnt ranking, except that a road user with no
  junction and no other agent ahead within its reach (``anchor.unhindered``) gets the
  mode nearest end_ca (the default before ``going``);
- ``kinematic`` (``model.top_mode=kinematic``): the same, and a road
  user that keeps going towards a junction (``anchor.Anchor.going``) never gets a mode at
  rest first;
- ``kinematic, straight on`` (``model.top_mode=straight_on``): ``kinematic``,
  and where a going road user's top mode goes straight (``anchor.goes_straight``), the
  straight mode nearest end_ca: a junction may slow a car for a turn, but nothing it sees
  asks it to slow on the straight through;
- ``kinematic, junctions ignored``: ``kinematic, stops allowed`` with only agents ahead
  counted;
- ``platoon`` (``model.top_mode=platoon``, the default): ``kinematic, straight on`` with
  a leader that keeps going at its follower's pace no hindrance (``anchor.keeps_pace``).

For each model: minFDE@1 of the focal and of every scored agent on val and test, the
share of them free, and the behaviour suite's checks (``hgcrn_jax.behaviour``).

    python -m experiments.kinematic_anchor --run-dir runs/quality/standard_kinematic-s0 \\
        runs/quality/kinematic-s0 runs/quality/kinematic-s1 runs/quality/kinematic-s2 \\
        --data data/processed_60/tiny

(``--data``: preprocessed with the models' graph settings; the 60 m lane crop of these,
``experiments/quality.py`` says how.)

Writes ``experiments/results/kinematic_anchor.md`` and ``.json``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from experiments.harness import Arg, add_shared, parser, write_results
from hgcrn_jax import behaviour as bh
from hgcrn_jax.anchor import (
    GOING_ACCEL,
    GOING_SPEED,
    Anchor,
    kinematic_anchor,
    unhindered,
)
from hgcrn_jax.checkpoints import quiet_checkpoint_logs
from hgcrn_jax.errors import UserError
from hgcrn_jax.prediction import endpoint_risk, predict_split, probabilities, put_first, softmax
from hgcrn_jax.scoring import eligible, load_data

BLEND = 0.2  # the blend of the table before (lam = 0.2: 24/24 for two of four models)
RANKINGS = (
    "expected_error",
    f"blend {BLEND:g}",
    "kinematic, stops allowed",
    "kinematic",
    "kinematic, straight on",
    "kinematic, junctions ignored",
    "platoon",
)


def ranked_probs(
    traj: np.ndarray, scores: np.ndarray, anchors: dict[str, Anchor], model, how: str
) -> np.ndarray:
    """traj (..., K, F, 2), raw scores (..., K), the anchors (..., as traj) with and
    without junctions -> the model's probabilities with the top mode of ``how`` first
    (the library's ``prediction.probabilities`` but for the blend)."""
    t, top_t = model.temperature, model.top_mode_temperature
    if how == "expected_error":
        return probabilities(traj, scores, t, how, top_t)
    if how == "kinematic":
        return probabilities(traj, scores, t, how, top_t, anchors["default"])
    if how == "kinematic, straight on":
        return probabilities(traj, scores, t, "straight_on", top_t, anchors["default"])
    if how == "kinematic, stops allowed":
        return probabilities(traj, scores, t, "kinematic", top_t, anchors["junctions"])
    if how == "platoon":
        return probabilities(traj, scores, t, "platoon", top_t, anchors["platoon"])
    if how == "kinematic, junctions ignored":
        return probabilities(traj, scores, t, "kinematic", top_t, anchors["agents"])
    risk = endpoint_risk(traj, softmax(scores / (top_t or t)))
    off = np.linalg.norm(traj[..., -1, :] - anchors["agents"].end[..., None, :], axis=-1)
    return put_first(softmax(scores / t), (1.0 - BLEND) * risk + BLEND * off)


def anchors_of(data: dict[str, np.ndarray], num_future: int) -> dict[str, Anchor]:
    """The kinematic anchors (S, A) of some scenes: the default, free of junctions and
    agents ahead (the default with no one marked going), free of agents ahead only, and
    with leaders at their followers' pace no hindrance (``platoon``)."""
    default = kinematic_anchor(data, num_future)
    return {
        "default": default,
        "platoon": kinematic_anchor(data, num_future, pace=True),
        "junctions": default._replace(going=None),
        "agents": Anchor(default.end, unhindered(data, num_future, junctions=False)),
    }


def split_errors(model, data: dict[str, np.ndarray]) -> dict[str, dict]:
    """minFDE@1 of the focal and of the scored agents under each of ``RANKINGS``, the
    share of them free (with junctions counted, and not) and going, and how many get
    another top mode for going (``moved``)."""
    traj, scores = predict_split(model.predict, model.params, data, model.budgets)
    d = {k: v[: len(traj)] for k, v in data.items()}
    anchors = anchors_of(d, traj.shape[-2])
    gt = d["target"][..., -1, :]
    out = {}
    for name, mask in zip(("focal", "scored"), eligible(d)):
        tr, q, g = traj[mask], scores[mask], gt[mask]
        mine = {k: a.take(mask) for k, a in anchors.items()}
        errs, tops = {}, {}
        for how in RANKINGS:
            tops[how] = top = ranked_probs(tr, q, mine, model, how).argmax(-1)
            end = np.take_along_axis(tr[:, :, -1], top[:, None, None], 1)[:, 0]
            errs[how] = float(np.linalg.norm(end - g, axis=-1).mean())
        free = {k: float(a.free.mean()) for k, a in mine.items() if k != "default"}
        free["going"] = float(mine["default"].going.mean())
        # how often keeping going changes the top mode: a mode at rest passed over
        moved = int((tops["kinematic"] != tops["kinematic, stops allowed"]).sum())
        out[name] = {"minFDE@1": errs, "free": free, "count": int(mask.sum()), "moved": moved}
    return out


def suite_passes(model) -> dict[str, int]:
    """The behaviour suite's checks passed under each of ``RANKINGS``."""
    from hgcrn_jax.api import Forecaster
    from hgcrn_jax.graph.build import build_graph
    from hgcrn_jax.submission import to_city

    fc = Forecaster(model)
    passed = dict.fromkeys(RANKINGS, 0)
    for case in bh.suite():
        arrays, _ = build_graph(case.scenario, case.lane_map, model.cfg.graph)
        traj, probs = fc.predict_arrays(arrays, top_mode="probability")
        scores = np.log(np.maximum(probs, 1e-30)) * model.temperature  # softmax-equivalent
        i = int(np.flatnonzero(arrays["agent_track_id"] == case.subject)[0])
        rows = {k: v[None] for k, v in arrays.items()}
        anchors = {k: a.take((0, i)) for k, a in anchors_of(rows, traj.shape[-2]).items()}
        city = to_city(traj[None], arrays["origin"][None], arrays["rotation"][None])[0]
        for how in RANKINGS:
            p = ranked_probs(traj[i], scores[i], anchors, model, how)
            passed[how] += sum(o.passed for o in bh.evaluate(case, city[i], p))
    return passed


def measure(path: Path, data: Path) -> dict:
    from hgcrn_jax.runs import load_model

    model = load_model(path)
    res = {"model": str(path), "splits": {}}
    for split in ("val", "test"):
        res["splits"][split] = split_errors(model, load_data(data / split, model.cfg)[0])
    res["behaviour"] = suite_passes(model)
    res["checks"] = sum(len(c.checks) for c in bh.suite())
    return res


def _ms(xs: list[float], spec: str = ".2f") -> str:
    a = np.asarray(xs, float)
    return f"{a.mean():{spec}} ± {a.std(ddof=1):{spec}}" if len(a) > 1 else f"{a[0]:{spec}}"


def tables(rows: list[dict], cmd: str) -> str:
    n = rows[0]["checks"]
    runs = [r for r in rows if "pretrained" not in r["model"]] or rows
    lines = [
        "# The top mode ranked with the agent's own kinematics",
        "",
        f"`{cmd}`. Each ranking chooses among the same six modes of the same networks, so "
        "every K = 6 metric is unchanged (the rankings: the script's docstring). minFDE@1 "
        f"(m), mean ± std over the {len(runs)} runs (the shipped model is in the second "
        f"table); the behaviour suite's checks passed of {n} (mean, and the least).",
        "",
        "| ranking | val focal | val scored | test focal | test scored | behaviour checks "
        "(mean) | behaviour checks (least) |",
        "|---|---|---|---|---|---|---|",
    ]
    for how in RANKINGS:
        cells = [
            _ms([r["splits"][s][who]["minFDE@1"][how] for r in runs])
            for s in ("val", "test")
            for who in ("focal", "scored")
        ]
        beh = [r["behaviour"][how] for r in runs]
        lines.append(f"| {how} | " + " | ".join(cells) + f" | {np.mean(beh):.1f} | {min(beh)} |")
    lines += [
        "",
        "Each model: minFDE@1 on val / test (focal) and the checks passed, per ranking; "
        "*moved*: the agents (focal / scored, val + test) whose top mode keeping going "
        "changes (`kinematic` against `kinematic, stops allowed`).",
        "",
        "| model | " + " | ".join(RANKINGS) + " | moved |",
        "|---|" + "---|" * (len(RANKINGS) + 1),
    ]
    for r in rows:
        cells = []
        for how in RANKINGS:
            v, t = (r["splits"][s]["focal"]["minFDE@1"][how] for s in ("val", "test"))
            cells.append(f"{v:.2f} / {t:.2f}, {r['behaviour'][how]}")
        moved = [
            sum(r["splits"][s][who].get("moved", 0) for s in ("val", "test"))
            for who in ("focal", "scored")
        ]
        cells.append(f"{moved[0]} / {moved[1]}")
        lines.append(f"| {r['model']} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "The share of the agents free (no junction and no agent ahead in reach / no agent "
        "ahead) and going (a junction in reach, no agent ahead, at least "
        f"{GOING_SPEED:g} m/s and braking by no more than {-GOING_ACCEL:g} m/s^2), on the "
        "first model's inputs (the same scenes for all):",
        "",
        "| split | focal | scored |",
        "|---|---|---|",
    ]
    for s in ("val", "test"):
        f = [rows[0]["splits"][s][who]["free"] for who in ("focal", "scored")]
        lines.append(
            f"| {s} | "
            + " | ".join(
                f"{x['junctions']:.0%} / {x['agents']:.0%}, going {x['going']:.0%}" for x in f
            )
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
    write_results(
        args.out, tables(rows, cmd), {"rankings": list(RANKINGS), "rows": rows}, echo=True
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
