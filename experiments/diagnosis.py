"""Where the top mode's braking prior comes from, measured: focal agents classified by what
they did in the future, the stopping mass the model gives them against how often agents
of their speed and place really stop, and the behaviour mix of each split.

    python -m experiments.diagnosis --data data/sim --real ../shared/data/av2 --mix train

For the val and test splits of ``--data`` (raw AV2 scenario folders, or preprocessed
splits) and the raw scenes of ``--real``, the model (``--run-dir``: the shipped
``standard`` by default) forecasts every focal agent; ``--mix`` splits are only
classified (no forecast). Definitions (constants below):
- speed now: the focal agent's distance over its last 0.5 s observed, / 0.5 s; final
  speed: the same over the last 0.5 s of the future (truth) or of a mode;
- a mode *stops* where its final speed is below ``STOP_SPEED``; the agent *really stops*
  where its true final speed is;
- the class, first that applies: ``stand`` (speed now and final speed below
  ``STOP_SPEED``), ``stop`` (brakes to a stop: final speed below it), ``turn`` (the
  heading of its last second of motion, over ``MIN_MOVE`` m, ``TURN_DEG`` or more off its
  heading now), ``accelerate`` (final speed ``SPEED_CHANGE`` or more above the speed now),
  ``slow`` (as much below, not to a stop), ``cruise`` (the rest);
- near a junction: an intersection lane piece of the model's lane graph within
  ``JUNCTION_M`` of the agent, not behind it (x >= -5 m in its frame).
The stopping mass is the sum of the probabilities of the modes that stop (the softmax of
the scores; the top-mode choice only swaps two of them); the top mode is the one the
model's ranking (``model.top_mode``) puts first, and, beside it, the most probable mode.

Writes ``experiments/results/diagnosis.md`` and ``.json``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from experiments.harness import Arg, add_shared, parser, write_results

# what is ahead, as the kinematic ranking judges it (``hgcrn_jax.anchor``)
from hgcrn_jax.anchor import BEHIND_M, INTERSECTION_FEATURE, anchor_for, what_is_ahead
from hgcrn_jax.anchor import JUNCTION_LATERAL_M as REACH_LATERAL
from hgcrn_jax.anchor import LANE_HALF_M as LANE_HALF
from hgcrn_jax.checkpoints import quiet_checkpoint_logs
from hgcrn_jax.cli import add_run_dir_arg
from hgcrn_jax.errors import InputError, UserError
from hgcrn_jax.prediction import constant_velocity, predict_split, probabilities
from hgcrn_jax.scenario import DYNAMIC_OBJECT_TYPES, STEP_S
from hgcrn_jax.scoring import eligible, load_data

STOP_SPEED = 1.0  # m/s over the last 0.5 s: stopped
SPEED_WINDOW = 5  # steps (0.5 s) a speed is measured over
SPEED_CHANGE = 2.0  # m/s between now and the end of the 6 s: accelerates or slows
TURN_DEG = 30.0  # degrees between the heading now and the last second's motion: a turn
MIN_MOVE = 2.0  # metres in the last second for its direction to count
JUNCTION_M = 30.0  # an intersection lane piece this near (and not behind): near a junction
SPEED_BINS = (0.0, 1.0, 5.0, 10.0, 15.0, np.inf)  # m/s, the speed now
STEADY_DV = 0.5  # m/s: the speed now within this of the speed 2 s before: a steady history
STEADY_BACK = 20  # steps (2 s) back to the speed a steady history is compared with
WITHIN = 0.10  # the behaviour suite's free-road tolerance on the distance covered
MIN_STEADY_SPEED = 3.0  # m/s: the slowest steady agent the agents' table counts
AGENT_BINS = (3.0, 5.0, 10.0, 15.0, np.inf)  # m/s, the agents' table's speeds now
CLASSES = ("cruise", "stop", "accelerate", "slow", "turn", "stand")


def final_speed(paths: np.ndarray) -> np.ndarray:
    """Speed over the last ``SPEED_WINDOW`` steps of paths (..., T, 2)."""
    d = paths[..., -1, :] - paths[..., -1 - SPEED_WINDOW, :]
    return np.linalg.norm(d, axis=-1) / (SPEED_WINDOW * STEP_S)


def classify(history: np.ndarray, future: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Focal-frame history (S, H, 2) and future (S, F, 2) -> (class names (S,), speed now,
    final speed)."""
    v0 = final_speed(history)
    v1 = final_speed(future)
    last = future[:, -1] - future[:, -11]
    moved = np.linalg.norm(last, axis=-1) >= MIN_MOVE
    angle = np.degrees(np.abs(np.arctan2(last[:, 1], last[:, 0])))
    out = np.full(len(v0), "cruise", dtype=object)
    out[v1 - v0 <= -SPEED_CHANGE] = "slow"
    out[v1 - v0 >= SPEED_CHANGE] = "accelerate"
    out[moved & (angle >= TURN_DEG)] = "turn"
    out[v1 < STOP_SPEED] = "stop"
    out[(v1 < STOP_SPEED) & (v0 < STOP_SPEED)] = "stand"
    return out.astype(str), v0, v1


def near_junction(data: dict[str, np.ndarray]) -> np.ndarray:
    """(S,) bool: an intersection lane piece within ``JUNCTION_M`` of the focal agent (the
    scenario frame's origin), not behind it."""
    xy = data["lane_coord"]
    inter = data["lane_mask"] & (data["lane_feat"][..., INTERSECTION_FEATURE] > 0.5)
    close = (np.linalg.norm(xy, axis=-1) <= JUNCTION_M) & (xy[..., 0] >= BEHIND_M)
    return (inter & close).any(-1)


def junction_in_reach(data: dict[str, np.ndarray], v0: np.ndarray) -> np.ndarray:
    """(S,) bool: an intersection lane piece ahead of the focal agent (within
    ``REACH_LATERAL`` of its heading) no farther than constant velocity takes it in the
    6 s (and at least ``JUNCTION_M``): where nothing of the kind is in reach, nothing
    of the map asks a steady car to stop. The model sees no lane beyond its crop
    (``graph.lane_radius``), so neither does this."""
    xy = data["lane_coord"]
    inter = data["lane_mask"] & (data["lane_feat"][..., INTERSECTION_FEATURE] > 0.5)
    reach = np.maximum(v0 * data["target"].shape[-2] * STEP_S, JUNCTION_M)[:, None]
    ahead = (xy[..., 0] >= BEHIND_M) & (xy[..., 0] <= reach)
    ahead &= np.abs(xy[..., 1]) <= REACH_LATERAL
    return (inter & ahead).any(-1)


def focal_rows(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The focal agents with a whole future and a history over the speed window; whether
    the history is steady (the speed of 2 s before within ``STEADY_DV`` of the speed
    now, what the history alone shows) and the distance the truth covers."""
    focal, _ = eligible(data)
    valid = data["agent_history_valid"][:, 0]
    ok = focal[:, 0] & valid[:, -1 - SPEED_WINDOW :].all(-1)
    hist, fut = data["agent_history"][:, 0], data["target"][:, 0]
    cls, v0, v1 = classify(hist, fut)
    back = hist[:, : hist.shape[1] - STEADY_BACK]
    steady = valid[:, -1 - SPEED_WINDOW - STEADY_BACK :].all(-1)
    steady &= np.abs(final_speed(back) - v0) < STEADY_DV
    return {
        "ok": ok,
        "class": cls,
        "v0": v0,
        "v1": v1,
        "junction": near_junction(data),
        "steady": steady,
        "in_reach": junction_in_reach(data, v0),
        "covered": np.linalg.norm(fut[:, -1], axis=-1),
        "cv_reach": v0 * fut.shape[1] * STEP_S,
    }


def agent_rows(
    data: dict[str, np.ndarray], lane_radius: float, chunk: int = 64
) -> dict[str, np.ndarray]:
    """Every agent the loss trains (``losses.loss_agents``: dynamic, a whole future) with
    a steady history (as ``focal_rows``) of at least 3 m/s, in its own frame (heading =
    its last 0.5 s of motion), where the lane crop reaches ``JUNCTION_M`` ahead of it:
    its speed now, whether an intersection lane piece is in reach (``junction_in_reach``
    in its frame, the reach cut at the crop's edge), whether another agent is ahead of it
    in its lane (within ``LANE_HALF`` of its heading) within that reach, and the distance
    the truth covers."""
    hist, hv = data["agent_history"], data["agent_history_valid"]  # (S, A, H, 2), (S, A, H)
    fut = data["target"]
    back = STEADY_BACK + SPEED_WINDOW
    ok = data["agent_mask"] & hv[..., -1 - back :].all(-1) & data["target_valid"].all(-1)
    ok &= data["agent_type"] < len(DYNAMIC_OBJECT_TYPES)
    v0 = final_speed(hist)
    ok &= np.abs(final_speed(hist[..., : hist.shape[2] - STEADY_BACK, :]) - v0) < STEADY_DV
    ok &= v0 >= MIN_STEADY_SPEED
    now = hist[..., -1, :]
    # the lane crop ahead of it: at least JUNCTION_M, and the reach no farther than that
    crop = lane_radius - np.linalg.norm(now, axis=-1)
    ok &= crop >= JUNCTION_M
    reach = np.minimum(np.maximum(v0 * fut.shape[2] * STEP_S, JUNCTION_M), crop)
    d = now - hist[..., -1 - SPEED_WINDOW, :]
    head = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-6)  # (S, A, 2)
    seen = data["agent_mask"] & hv[..., -1]
    junction, ahead = what_is_ahead(data, now, head, reach, seen, chunk=chunk)
    covered = np.linalg.norm(fut[..., -1, :] - now, axis=-1)
    return {
        "v0": v0[ok],
        "v1": final_speed(fut)[ok],
        "junction": junction[ok],
        "ahead": ahead[ok],
        "ratio": covered[ok] / np.maximum(v0[ok] * fut.shape[2] * STEP_S, 1e-6),
    }


def classify_split(path: Path, cfg) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], int]:
    """``focal_rows`` and ``agent_rows`` of every scene of a raw split, built one at a time
    (a training split of thousands of scenes is never held whole); and how many scenes
    were unreadable."""
    from hgcrn_jax.graph.build import build_graph
    from hgcrn_jax.io import formats
    from hgcrn_jax.shards import is_preprocessed

    radius = cfg.graph.lane_radius
    if is_preprocessed(path):
        data = load_data(path, cfg)[0]
        return focal_rows(data), agent_rows(data, radius), 0
    g = cfg.graph
    form = formats.for_steps(path, g.num_observed, g.num_future, preset=cfg.preset)
    parts, agents, skipped = [], [], 0
    for d in form.list(path):
        try:
            arrays, _ = build_graph(*form.read(d), g, source=str(d))
        except InputError:
            skipped += 1
            continue
        one = {k: v[None] for k, v in arrays.items()}
        parts.append(focal_rows(one))
        agents.append(agent_rows(one, radius))
    if not parts:
        raise InputError(path, "no readable scenario")
    join = lambda ps: {k: np.concatenate([p[k] for p in ps]) for k in ps[0]}  # noqa: E731
    return join(parts), join(agents), skipped


def forecast_rows(model, data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per focal agent: stopping mass, whether the top mode (by the model's ranking, and
    the most probable) stops, the top mode's and CV's endpoint errors, and minFDE@6."""
    traj, scores = predict_split(model.predict, model.params, data, model.budgets)
    traj = traj[:, 0]
    cfg = model.cfg
    raw = probabilities(traj, scores[:, 0], model.temperature, "probability")
    how = cfg.model.top_mode
    anchor = anchor_for(how, data, traj.shape[-2])
    anchor = None if anchor is None else anchor.take((slice(None), 0))
    ranked = probabilities(
        traj, scores[:, 0], model.temperature, how, model.top_mode_temperature, anchor
    )
    v_mode = final_speed(traj)  # (S, K)
    stops = v_mode < STOP_SPEED
    brakes = v_mode <= final_speed(data["agent_history"][:, 0])[:, None] - SPEED_CHANGE
    take = lambda x, k: np.take_along_axis(x, k[:, None], 1)[:, 0]  # noqa: E731
    top, most = ranked.argmax(-1), raw.argmax(-1)
    gt = data["target"][:, 0, -1]
    fde = np.linalg.norm(traj[:, :, -1] - gt[:, None], axis=-1)  # (S, K)
    reach = np.linalg.norm(traj[:, :, -1], axis=-1)  # (S, K) from where the agent is now
    cv = constant_velocity(data, traj.shape[-2])[:, 0, -1]
    return {
        "stop_mass": (raw * stops).sum(-1),
        "brake_mass": (raw * brakes).sum(-1),
        "top_stops": take(stops, top),
        "top_brakes": take(brakes, top),
        "most_probable_stops": take(stops, most),
        "fde1": take(fde, top),
        "fde1_most_probable": take(fde, most),
        "short_by": np.linalg.norm(gt, axis=-1) - take(reach, top),
        "top_covered": take(reach, top),
        "min_fde6": fde.min(-1),
        "cv_fde": np.linalg.norm(cv - gt, axis=-1),
        "best_stops": take(stops, fde.argmin(-1)),
    }


def _bin(v: np.ndarray) -> np.ndarray:
    return np.digitize(v, SPEED_BINS[1:-1])


def _bin_name(i: int) -> str:
    lo, hi = SPEED_BINS[i], SPEED_BINS[i + 1]
    return f"{lo:g}+" if np.isinf(hi) else f"{lo:g}-{hi:g}"


def _mean(x) -> float | None:
    x = np.asarray(x, float)
    return float(x.mean()) if len(x) else None


def summarise(rows: dict[str, np.ndarray], with_forecasts: bool) -> dict:
    ok = rows["ok"]
    r = {k: v[ok] for k, v in rows.items() if k != "ok"}
    n = int(ok.sum())
    out = {"count": n, "skipped": int((~ok).sum())}
    out["mix"] = {c: float((r["class"] == c).mean()) if n else 0.0 for c in CLASSES}
    out["near_junction"] = float(r["junction"].mean()) if n else 0.0
    out["really_stop"] = float((r["v1"] < STOP_SPEED).mean()) if n else 0.0
    out["mix_near_junction"] = {
        c: float((r["class"][r["junction"]] == c).mean()) if r["junction"].any() else 0.0
        for c in CLASSES
    }
    b = _bin(r["v0"])
    out["rates"] = []  # how often agents really stop and brake, by cell (what training teaches)
    for j in (True, False):
        for i in range(len(SPEED_BINS) - 1):
            m = (r["junction"] == j) & (b == i)
            out["rates"].append(
                {
                    "junction": j,
                    "speed": _bin_name(i),
                    "count": int(m.sum()),
                    "really_stop": _mean(r["v1"][m] < STOP_SPEED),
                    "really_brake": _mean(r["v1"][m] <= r["v0"][m] - SPEED_CHANGE),
                }
            )
    out["steady"] = [
        {
            "in_reach": bool(j),
            "speed": _bin_name(i),
            **steady_cell(r, r["steady"] & (r["in_reach"] == j) & (b == i), with_forecasts),
        }
        for j in (False, True)
        for i in range(1, len(SPEED_BINS) - 1)
    ]
    if not with_forecasts:
        return out

    def cell(m: np.ndarray) -> dict:
        return {
            "count": int(m.sum()),
            "really_stop": _mean(r["v1"][m] < STOP_SPEED),
            "really_brake": _mean(r["v1"][m] <= r["v0"][m] - SPEED_CHANGE),
            "stop_mass": _mean(r["stop_mass"][m]),
            "top_stops": _mean(r["top_stops"][m]),
            "most_probable_stops": _mean(r["most_probable_stops"][m]),
            "best_stops": _mean(r["best_stops"][m]),
            "brake_mass": _mean(r["brake_mass"][m]),
            "top_brakes": _mean(r["top_brakes"][m]),
            "short_by": _mean(r["short_by"][m]),
            "fde1": _mean(r["fde1"][m]),
            "fde1_most_probable": _mean(r["fde1_most_probable"][m]),
            "min_fde6": _mean(r["min_fde6"][m]),
            "cv_fde": _mean(r["cv_fde"][m]),
            "speed_now": _mean(r["v0"][m]),
        }

    out["reliability"] = [
        {"junction": bool(j), "speed": _bin_name(i), **cell((r["junction"] == j) & (b == i))}
        for j in (True, False)
        for i in range(len(SPEED_BINS) - 1)
    ]
    out["classes"] = [{"class": c, **cell(r["class"] == c)} for c in CLASSES]
    moving = r["v0"] >= 5.0
    out["cruising_5_plus"] = [
        {"junction": bool(j), **cell((r["class"] == "cruise") & moving & (r["junction"] == j))}
        for j in (True, False)
    ]
    out["all"] = cell(np.ones(n, bool))
    return out


def _against_cv(ratio: np.ndarray) -> dict:
    """Distances covered over constant velocity's (n,): the median and the share within
    the behaviour suite's free-road tolerance."""
    return {
        "ratio_median": float(np.median(ratio)) if len(ratio) else None,
        "within": _mean(np.abs(ratio - 1.0) <= WITHIN),
    }


def summarise_agents(r: dict[str, np.ndarray]) -> list[dict]:
    """``agent_rows`` by speed now, junction in reach and an agent ahead: how far they
    went against constant velocity and how often they braked."""
    b = np.digitize(r["v0"], AGENT_BINS[1:-1])
    out = []
    for i in range(len(AGENT_BINS) - 1):
        lo, hi = AGENT_BINS[i], AGENT_BINS[i + 1]
        for j in (False, True):
            for a in (False, True):
                m = (b == i) & (r["junction"] == j) & (r["ahead"] == a)
                out.append(
                    {
                        "speed": f"{lo:g}+" if np.isinf(hi) else f"{lo:g}-{hi:g}",
                        "in_reach": j,
                        "ahead": a,
                        "count": int(m.sum()),
                        **_against_cv(r["ratio"][m]),
                        "really_brake": _mean(r["v1"][m] <= r["v0"][m] - SPEED_CHANGE),
                    }
                )
    return out


def steady_cell(r: dict[str, np.ndarray], m: np.ndarray, with_forecasts: bool) -> dict:
    """Steady focal agents of one cell: how far they went against constant velocity
    (distance covered / (speed now x 6 s)), how often they braked and stopped, and with
    forecasts what the model gave them."""
    cv = np.maximum(r["cv_reach"][m], 1e-6)
    ratio = r["covered"][m] / cv
    out = {
        "count": int(m.sum()),
        "really_brake": _mean(r["v1"][m] <= r["v0"][m] - SPEED_CHANGE),
        "really_stop": _mean(r["v1"][m] < STOP_SPEED),
        **_against_cv(ratio),
    }
    if with_forecasts:
        top = r["top_covered"][m] / cv
        out |= {
            "brake_mass": _mean(r["brake_mass"][m]),
            "top_brakes": _mean(r["top_brakes"][m]),
            **{f"top_{k}": v for k, v in _against_cv(top).items()},
            "fde1": _mean(r["fde1"][m]),
            "cv_fde": _mean(r["cv_fde"][m]),
        }
    return out


def _f(x, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def _ratio(a, b):
    return None if a is None or not b else a / b


def _cells(c: dict) -> str:
    pct = ("really_stop", "stop_mass", "top_stops", "most_probable_stops", "best_stops")
    pct += ("really_brake", "brake_mass", "top_brakes")
    return (
        f"{c['count']} | "
        + " | ".join(_f(c[k], ".0%") for k in pct)
        + f" | {_f(c['short_by'], '.1f')} | {_f(c['fde1'])} | {_f(c['cv_fde'])} | "
        f"{_f(_ratio(c['fde1'], c['cv_fde']))} | "
        f"{_f(_ratio(c['fde1_most_probable'], c['cv_fde']))} | {_f(c['min_fde6'])} |"
    )


HEAD = (
    "n | really stop | stopping mass | top mode stops | most probable stops | "
    "best mode stops | really brake | braking mass | top mode brakes | top mode short by (m) | "
    "minFDE@1 | CV FDE | @1 / CV | most probable @1 / CV | minFDE@6 |"
)
NCOL = HEAD.count("|")


def tables(res: dict) -> list[str]:
    lines = ["## Behaviour mix of the focal agents", ""]
    lines += [
        "| split | n | " + " | ".join(CLASSES) + " | near a junction | really stop |",
        "|---" * (len(CLASSES) + 4) + "|",
    ]
    for name, s in res["splits"].items():
        mix = " | ".join(f"{s['mix'][c]:.0%}" for c in CLASSES)
        lines.append(
            f"| {name} | {s['count']} | {mix} | {s['near_junction']:.0%} | {s['really_stop']:.0%} |"
        )
    lines += ["", "Near a junction only:", ""]
    lines += ["| split | " + " | ".join(CLASSES) + " |", "|---" * (len(CLASSES) + 1) + "|"]
    for name, s in res["splits"].items():
        lines.append(
            f"| {name} | " + " | ".join(f"{s['mix_near_junction'][c]:.0%}" for c in CLASSES) + " |"
        )
    lines += [
        "",
        "How often focal agents really stop and brake, by the speed now and a junction near "
        "(every split; for the forecast splits the same as the reliability table's columns):",
        "",
        "| junction | speed (m/s) | "
        + " | ".join(f"{k} n | {k} stop | {k} brake" for k in res["splits"])
        + " |",
        "|---" * (2 + 3 * len(res["splits"])) + "|",
    ]
    first = next(iter(res["splits"].values()))
    for i, c in enumerate(first["rates"]):
        cells = []
        for s in res["splits"].values():
            x = s["rates"][i]
            cells.append(
                f"{x['count']} | {_f(x['really_stop'], '.0%')} | {_f(x['really_brake'], '.0%')}"
            )
        j = "near" if c["junction"] else "none"
        lines.append(f"| {j} | {c['speed']} | " + " | ".join(cells) + " |")
    forecast = {k: s for k, s in res["splits"].items() if "reliability" in s}
    lines += [
        "",
        "## Reliability: the stopping mass against how often agents really stop",
        "",
        "By the speed now and whether a junction is near. *really stop*: the share of the "
        "cell's focal agents whose true final speed is below "
        f"{STOP_SPEED:g} m/s; *stopping mass*: the mean probability of the modes that stop; "
        "*top mode stops*: the share whose top mode (the model's ranking) stops; *most "
        "probable stops*: the same for the most probable mode; *best mode stops*: for the "
        "mode nearest the truth. A calibrated model has stopping mass = really stop. *really "
        "brake*, *braking mass*, *top mode brakes*: the same for a final speed "
        f"{SPEED_CHANGE:g} m/s or more below the speed now (stops included); *short by*: how "
        "much nearer than the truth's endpoint the top mode's ends (m, from where the agent "
        "is now); *most probable @1 / CV*: the @1 error had the most probable mode been "
        "ranked first.",
        "",
        "| split | junction | speed (m/s) | " + HEAD,
        "|---" * (NCOL + 3) + "|",
    ]
    for name, s in forecast.items():
        for c in s["reliability"]:
            if c["count"]:
                j = "near" if c["junction"] else "none"
                lines.append(f"| {name} | {j} | {c['speed']} | " + _cells(c))
    lines += ["", "## By class", "", "| split | class | " + HEAD, "|---" * (NCOL + 2) + "|"]
    for name, s in forecast.items():
        for c in s["classes"]:
            if c["count"]:
                lines.append(f"| {name} | {c['class']} | " + _cells(c))
        lines.append(f"| {name} | all | " + _cells(s["all"]))
    lines += [
        "",
        "## Cruising focal agents at 5 m/s or more (the issue's failure: they do not stop)",
        "",
        "| split | junction | " + HEAD,
        "|---" * (NCOL + 2) + "|",
    ]
    for name, s in forecast.items():
        for c in s["cruising_5_plus"]:
            if c["count"]:
                j = "near" if c["junction"] else "none"
                lines.append(f"| {name} | {j} | " + _cells(c))
    return lines + steady_table(res)


def steady_table(res: dict) -> list[str]:
    """What a steady history is followed by in each split, by what the history and the
    map show (not by the future, as the classes are), and what the model gives it."""
    lines = [
        "",
        "## Steady histories: what follows them, and what the model forecasts",
        "",
        "Focal agents whose speed now is within "
        f"{STEADY_DV:g} m/s of their speed {STEADY_BACK * STEP_S:g} s before: what the "
        "history alone shows, so a model can condition on it (the classes above are "
        "defined by the future). *junction in reach*: an intersection lane piece ahead, "
        f"within {REACH_LATERAL:g} m of the heading and no farther than constant velocity "
        f"goes in the 6 s (at least {JUNCTION_M:g} m), as far as the model's lane crop "
        "goes (`graph.lane_radius`). *covered / CV*: the distance the "
        "truth (or the top mode) covers over the distance at the speed now, the median; "
        f"*within {WITHIN:.0%}*: the share within the behaviour suite's free-road "
        "tolerance of it.",
        "",
        "| split | junction in reach | speed (m/s) | n | really brake | really stop | "
        f"covered / CV | within {WITHIN:.0%} | braking mass | top mode brakes | "
        f"top mode covered / CV | top mode within {WITHIN:.0%} | @1 / CV |",
        "|---" * 13 + "|",
    ]
    for name, s in res["splits"].items():
        for c in s.get("steady", []):
            if not c["count"]:
                continue
            j = "yes" if c["in_reach"] else "no"
            cells = [_f(c[k], ".0%") for k in ("really_brake", "really_stop")]
            cells += [_f(c["ratio_median"]), _f(c["within"], ".0%")]
            cells += [_f(c.get(k), ".0%") for k in ("brake_mass", "top_brakes")]
            cells += [_f(c.get("top_ratio_median")), _f(c.get("top_within"), ".0%")]
            cells.append(_f(_ratio(c.get("fde1"), c.get("cv_fde"))))
            head = f"| {name} | {j} | {c['speed']} | {c['count']} | "
            lines.append(head + " | ".join(cells) + " |")
    lines += [
        "",
        "Every agent the loss trains (dynamic, its whole future known) with a steady "
        f"history at {MIN_STEADY_SPEED:g} m/s or more, in its own frame, where the lane "
        f"crop reaches {JUNCTION_M:g} m ahead of it (its reach cut at the crop's edge): "
        "what the training split teaches about a steady car. "
        "*agent ahead*: another agent in its lane (within "
        f"{LANE_HALF:g} m of its heading) within that reach. The behaviour suite's free "
        "road is the row of no junction and no agent ahead.",
        "",
        "| split | speed (m/s) | junction in reach | agent ahead | n | covered / CV | "
        f"within {WITHIN:.0%} | really brake |",
        "|---" * 8 + "|",
    ]
    for name, s in res["splits"].items():
        for c in s.get("agents", []):
            if c["count"]:
                yn = lambda b: "yes" if b else "no"  # noqa: E731
                lines.append(
                    f"| {name} | {c['speed']} | {yn(c['in_reach'])} | {yn(c['ahead'])} | "
                    f"{c['count']} | {_f(c['ratio_median'])} | {_f(c['within'], '.0%')} | "
                    f"{_f(c['really_brake'], '.0%')} |"
                )
    return lines


def main(argv: list[str] | None = None) -> int:
    quiet_checkpoint_logs()
    ap = parser(__doc__)
    add_run_dir_arg(ap, "--model", dest="model", help="run or model folder (shipped)")
    add_shared(ap, "data", Arg(Path("data/sim"), help="holds val/ and test/"))
    ap.add_argument("--splits", nargs="*", default=["val", "test"], help="forecast and scored")
    ap.add_argument("--mix", nargs="*", default=[], help="splits only classified (train)")
    add_shared(ap, "real", None)
    add_shared(ap, "out", Path("experiments/results/diagnosis"))
    ap.add_argument(
        "--follow", default=None, help="override the model's model.follow (none: without it)"
    )
    args = ap.parse_args(argv)
    from hgcrn_jax import pretrained
    from hgcrn_jax.runs import load_model

    try:
        path = args.model or pretrained.path("standard")
        model = load_model(path, follow=args.follow)
        where = [(s, args.data / s, True) for s in args.splits]
        where += [(s, args.data / s, False) for s in args.mix]
        if args.real is not None:
            where.append(("real", args.real, True))
        res = {
            "model": str(args.model or "shipped standard"),
            "follow": model.cfg.model.follow,
            "splits": {},
        }
        radius = model.cfg.graph.lane_radius
        for name, p, scored in where:
            if scored:
                data, skipped, _ = load_data(p, model.cfg)
                skipped = len(skipped)
                rows = {**focal_rows(data), **forecast_rows(model, data)}
                agents = agent_rows(data, radius)
            else:
                rows, agents, skipped = classify_split(p, model.cfg)
            if skipped:
                print(f"{name}: skipped {skipped} scenes", file=sys.stderr)
            res["splits"][name] = summarise(rows, scored)
            res["splits"][name]["agents"] = summarise_agents(agents)
            res["splits"][name]["path"] = str(p)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if not res["splits"]:
        print(f"error: {InputError(args.data, 'no split to diagnose')}", file=sys.stderr)
        return 2
    cmd = "python -m experiments.diagnosis" + " ".join(
        [""]
        + ([f"--run-dir {args.model}"] if args.model else [])
        + [f"--data {args.data}", "--splits " + " ".join(args.splits)]
        + (["--mix " + " ".join(args.mix)] if args.mix else [])
        + ([f"--real {args.real}"] if args.real else [])
        + ([f"--follow {args.follow}"] if args.follow else [])
    )
    lines = [
        "# Diagnosis: where the top mode's braking prior comes from",
        "",
        f"`{cmd}` (`make diagnosis`), model: {res['model']} (model.follow="
        f"{res['follow']}). Focal agents only. Classes, "
        f"stopping and junctions as `experiments/diagnosis.py` defines them: stopped = "
        f"final speed (last 0.5 s) below {STOP_SPEED:g} m/s; turn = {TURN_DEG:g} degrees or "
        f"more; accelerate / slow = {SPEED_CHANGE:g} m/s or more up / down; near a junction = "
        f"an intersection lane piece within {JUNCTION_M:g} m, not behind. CV FDE: constant "
        "velocity's endpoint error on the same agents.",
        "",
        *tables(res),
    ]
    text = "\n".join(lines) + "\n"
    write_results(args.out, text, res, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
