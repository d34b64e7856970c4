"""Run SUMO on a real road network and turn its floating-car data into clean tracks.

SUMO conventions converted here: a vehicle's position is its front bumper (moved back by
half its length), its angle is degrees clockwise from north (AV2 heading =
radians(90 - angle)), and it reports speed, not velocity (velocity = speed along the
heading). Vehicles that teleport (SUMO removes a stuck vehicle and reinserts it further on,
seen as a position jump) or whose heading jumps more than a vehicle can turn in 0.1 s are
removed whole.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from hgcrn_jax.fsutil import atomic_path

STEP = 0.1  # seconds; SUMO step length and AV2 sampling period


@dataclass(frozen=True)
class AgentClass:
    """A SUMO vehicle type and how it appears in AV2. ``params`` are the vType
    attributes beyond size: car-following model and its parameters, desired speed."""

    name: str
    vclass: str
    av2_type: str
    length: float
    width: float
    params: tuple[tuple[str, str], ...] = ()


# Driver behaviour from published naturalistic-driving figures, not SUMO's defaults
# (Krauss with driver imperfection sigma = 0.5, which brakes at random every step and makes
# speeds far noisier than people drive: |jerk| ~7 m/s^3 on average against ~3 in AV2).
#
# - Car following: the Extended IDM (EIDM; Salles, Kaufmann & Reuss, "Extending the
#   Intelligent Driver Model in SUMO and verifying the drive off trajectories with aerial
#   measurements", SUMO User Conference 2020), with its documented defaults for reaction
#   time (0.5 s), jerk limit (3 m/s^3) and the estimation errors of the Human Driver Model
#   (Treiber, Kesting & Helbing 2006, "Delays, inaccuracies and anticipation in microscopic
#   traffic models", Physica A 360): these errors are the driver imperfection.
# - Cars: IDM city parameters of Treiber & Kesting, "Traffic Flow Dynamics" (2013),
#   Table 11.2: time headway T = 1.0 s (we use 1.2 s, inside the 1.0-1.5 s range the
#   book gives for the parameter), jam distance s0 = 2 m, delta = 4, comfortable braking
#   b = 1.5 m/s^2 (we use 2.0 in the range); maximum acceleration a = 1.0 m/s^2 is the
#   book's value for a smooth city flow, raised to 2.0 m/s^2 for the drive-off that
#   EIDM's acceleration-shaping then rounds (Salles et al. 2020 calibrated drive-offs
#   near 2 m/s^2 from aerial data).
# - Desired speed: drivers keep about 5 mph (~8 km/h) above the posted limit on average,
#   normally distributed (Deardoff, Wiesner & Fazio 2011, "Estimating free-flow speed
#   from posted speed limit signs", Procedia - Social and Behavioral Sciences 16):
#   speedFactor ~ N(1.05, 0.1) of the lane's limit, truncated to [0.7, 1.4].
# - Trucks and buses: half the car's acceleration and a longer headway (SUMO's vClass
#   defaults halve it too: 1.3 and 1.2 m/s^2 against 2.6), desired speed at the limit.
# - Motorcycles: quicker (a = 3 m/s^2), shorter headway (1.0 s).
# - Bicycles: 4.3 m/s on average (the City of Copenhagen's Bicycle Account gives
#   ~15.5 km/h for urban cycling), sd ~0.9 m/s.
# - Pedestrians: 1.34 m/s, sd 0.26 m/s (Weidmann 1993, "Transporttechnik der
#   Fussgaenger", the figures used by SUMO's pedestrian model documentation).
# - Lane changes take 4 s (Toledo & Zohar 2007, "Modeling duration of lane changes",
#   TRR 1999: mean 4.6 s); see ``run_sumo``.
EIDM = (
    ("carFollowModel", "EIDM"),
    ("treaction", "0.5"),
    ("jerkmax", "3"),
    ("epsilonacc", "1"),
    ("taccmax", "1.2"),
    ("Mflatness", "2"),
    ("Mbegin", "0.7"),
    ("sigmaleader", "0.02"),
    ("sigmagap", "0.1"),
    ("sigmaerror", "0.1"),
)


def _follow(accel, decel, tau, min_gap, speed, max_speed=None) -> tuple[tuple[str, str], ...]:
    """EIDM vType attributes: accelerations in m/s^2, headway tau in s, minGap in m, a
    speedFactor distribution and an optional maximum speed (m/s)."""
    out = (
        *EIDM,
        ("accel", str(accel)),
        ("decel", str(decel)),
        ("emergencyDecel", "9"),
        ("tau", str(tau)),
        ("minGap", str(min_gap)),
        ("speedFactor", speed),
    )
    return out + ((("maxSpeed", str(max_speed)),) if max_speed else ())


AGENT_CLASSES: dict[str, AgentClass] = {
    c.name: c
    for c in (
        AgentClass(
            "car",
            "passenger",
            "vehicle",
            4.6,
            1.8,
            _follow(2.0, 2.0, 1.2, 2.0, "normc(1.05,0.1,0.7,1.4)"),
        ),
        AgentClass(
            "truck",
            "truck",
            "vehicle",
            9.5,
            2.5,
            _follow(1.0, 1.5, 1.5, 2.5, "normc(1.0,0.05,0.8,1.1)", 25),
        ),
        AgentClass(
            "bus",
            "bus",
            "bus",
            12.0,
            2.5,
            _follow(1.0, 1.5, 1.5, 2.5, "normc(1.0,0.05,0.8,1.1)", 22),
        ),
        AgentClass(
            "motorcycle",
            "motorcycle",
            "motorcyclist",
            2.2,
            0.9,
            _follow(3.0, 3.0, 1.0, 2.0, "normc(1.1,0.1,0.8,1.4)"),
        ),
        AgentClass(
            "bicycle",
            "bicycle",
            "cyclist",
            1.7,
            0.65,
            _follow(1.0, 1.5, 1.0, 0.5, "normc(1.0,0.2,0.5,1.5)") + (("desiredMaxSpeed", "4.3"),),
        ),
        AgentClass(
            "pedestrian",
            "pedestrian",
            "pedestrian",
            0.3,
            0.5,
            (("speedFactor", "normc(1.0,0.19,0.5,1.6)"), ("desiredMaxSpeed", "1.34")),
        ),
    )
}
VEHICLE_CLASSES = ("car", "truck", "bus", "motorcycle")


@dataclass(frozen=True)
class Demand:
    """Mean seconds between departures per agent class (randomTrips ``--period``)."""

    periods: dict[str, float]
    fringe_factor: float = 5.0
    min_distance: float = 300.0


def sumo_home() -> Path:
    """SUMO_HOME of the ``eclipse-sumo`` wheel (importing ``sumo`` finds it)."""
    try:
        import sumo  # type: ignore[import-not-found]
    except ImportError as err:  # pragma: no cover - depends on the optional extra
        raise RuntimeError(
            "eclipse-sumo is not installed: pip install 'hgcrn-jax[sim]' (or `make install`)"
        ) from err
    home = Path(sumo.SUMO_HOME)
    os.environ.setdefault("SUMO_HOME", str(home))
    return home


def sumo_version() -> str:
    from importlib.metadata import version

    return version("eclipse-sumo")


# What the tools' output may depend on besides their arguments, pinned: the hash seed of
# SUMO's Python tools (randomTrips, sumolib: the iteration order of their sets of strings
# is otherwise drawn per process).
TOOL_ENV = {"PYTHONHASHSEED": "0"}


def run_tool(cmd: list[str], log: Path) -> None:
    env = {**os.environ, **TOOL_ENV}
    with open(log, "ab") as fh:
        res = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, check=False, env=env)
    if res.returncode != 0:
        tail = log.read_text(errors="replace")[-2000:]
        raise RuntimeError(
            f"{Path(cmd[0]).name} failed (exit {res.returncode}); log {log}:\n{tail}"
        )


def prepare_network(src: Path, out: Path) -> Path:
    """Re-run netconvert on a shipped network to guess opposite-direction lanes."""
    if out.exists():
        return out
    home = sumo_home()
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        tmp_net = tmp.with_suffix(".net.xml")
        run_tool(
            [
                str(home / "bin" / "netconvert"),
                "-s",
                str(src),
                "--opposites.guess",
                "true",
                "--no-warnings",
                "true",
                "-o",
                str(tmp_net),
            ],
            out.with_suffix(".log"),
        )
        os.replace(tmp_net, tmp)
    return out


MOTORIZED = "motorized"  # the vTypeDistribution of VEHICLE_CLASSES


def write_vtypes(path: Path, demand: Demand | None = None) -> None:
    """The vTypes, and (with ``demand``) a distribution over the motorized ones in
    proportion to their departure rates, so that one trip file serves them all."""
    rows = [
        f'  <vType id="{c.name}" vClass="{c.vclass}" length="{c.length}" width="{c.width}" '
        + " ".join(f'{k}="{v}"' for k, v in c.params)
        + "/>"
        for c in AGENT_CLASSES.values()
    ]
    if demand is not None:
        motor = [n for n in VEHICLE_CLASSES if n in demand.periods]
        rates = [1.0 / demand.periods[n] for n in motor]
        rows.append(
            f'  <vTypeDistribution id="{MOTORIZED}" vTypes="{" ".join(motor)}" '
            f'probabilities="{" ".join(f"{r / sum(rates):.6f}" for r in rates)}"/>'
        )
    path.write_text("<additional>\n" + "\n".join(rows) + "\n</additional>\n")


def make_demand(net: Path, work: Path, demand: Demand, seed: int, end: float) -> list[Path]:
    """Random trips (validated routes), deterministic for the seed: one file for the
    motorized classes (cars, trucks, buses, motorcycles drawn from a vTypeDistribution at
    their relative rates, routed as passenger cars), one for bicycles, one for
    pedestrians. (One randomTrips call per class would load the network once per class:
    most of the demand time on a large network.)"""
    home = sumo_home()
    vtypes = work / "vtypes.add.xml"
    write_vtypes(vtypes, demand)
    groups: dict[str, float] = {}
    motor = [1.0 / demand.periods[n] for n in VEHICLE_CLASSES if n in demand.periods]
    if motor:
        groups[MOTORIZED] = 1.0 / sum(motor)
    for name in ("bicycle", "pedestrian"):
        if name in demand.periods:
            groups[name] = demand.periods[name]
    files = []
    for k, (name, period) in enumerate(groups.items()):
        out = work / f"{name}.rou.xml"
        cmd = [
            sys.executable,
            str(home / "tools" / "randomTrips.py"),
            "-n",
            str(net),
            "-o",
            str(work / f"{name}.trips.xml"),
            "-r",
            str(out),
            "-b",
            "0",
            "-e",
            str(end),
            "-p",
            str(period),
            "--seed",
            str(seed * 101 + k),
            "--prefix",
            f"{name}_",
            "--fringe-factor",
            str(demand.fringe_factor),
            "--min-distance",
            str(demand.min_distance if name != "pedestrian" else 100.0),
            "--validate",
            # duarouter's routing threads: randomTrips takes half of os.cpu_count(), so
            # the validation would run otherwise on another machine than on this one
            "--threads",
            "1",
        ]
        if name == "pedestrian":
            cmd += ["--pedestrians", "--trip-attributes", f'type="{name}"']
        else:
            vclass = "passenger" if name == MOTORIZED else AGENT_CLASSES[name].vclass
            cmd += ["--vclass", vclass, "--trip-attributes", f'type="{name}" departLane="best"']
        cmd += ["--additional-file", str(vtypes)]
        run_tool(cmd, work / "demand.log")
        if out.exists():
            # the route file repeats the vTypes; sumo loads them once from vtypes.add.xml
            out.write_text(re.sub(r"\s*<vType(Distribution)?[^>]*/>", "", out.read_text()))
            files.append(out)
    return files


def run_sumo(net: Path, routes: list[Path], work: Path, seed: int, end: float) -> Path:
    """Simulate at a 0.1 s step; return the FCD CSV (one row per agent and step)."""
    home = sumo_home()
    fcd = work / "fcd.csv"
    cmd = [
        str(home / "bin" / "sumo"),
        "-n",
        str(net),
        "-a",
        str(work / "vtypes.add.xml"),
        "-r",
        ",".join(str(r) for r in routes),
        "--begin",
        "0",
        "--end",
        str(end),
        "--step-length",
        str(STEP),
        "--seed",
        str(seed),
        "--lanechange.duration",
        "4",
        "--time-to-teleport",
        "120",
        "--collision.action",
        "warn",
        "--ignore-route-errors",
        "true",
        "--fcd-output",
        str(fcd),
        "--fcd-output.attributes",
        "x,y,angle,speed,type,lane",
        "--precision",
        "3",
        "--no-step-log",
        "true",
        "--no-warnings",
        "true",
    ]
    run_tool(cmd, work / "sumo.log")
    return fcd


@dataclass
class Tracks:
    """All clean agent samples of one simulation, sorted by (step, agent).

    R rows; ``agent`` indexes ``ids``/``kinds``.
    """

    ids: list[str]  # (A,) SUMO ids
    kinds: list[str]  # (A,) AgentClass names
    step: np.ndarray  # (R,) int64
    agent: np.ndarray  # (R,) int64
    xy: np.ndarray  # (R, 2) float64, centre of the agent
    heading: np.ndarray  # (R,) float64
    speed: np.ndarray  # (R,) float64
    removed: dict[str, int]  # reason -> number of agents removed
    lane: np.ndarray | None = None  # (R,) int index into ``lane_names``; -1: not on a lane
    lane_names: list[str] | None = None  # SUMO lane ids (":..." are junction lanes)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def load_tracks(fcd: Path, max_yaw_step: float = 0.5, jump_slack: float = 1.0) -> Tracks:
    """Read the FCD CSV, convert conventions, remove teleports and impossible heading jumps."""
    df = pd.read_csv(
        fcd,
        sep=";",
        usecols=[
            "timestep_time",
            "vehicle_id",
            "vehicle_x",
            "vehicle_y",
            "vehicle_angle",
            "vehicle_type",
            "vehicle_speed",
            "vehicle_lane",
        ],
    ).dropna(subset=["vehicle_x", "vehicle_y"])
    lane_code, lane_names = pd.factorize(df["vehicle_lane"].to_numpy(), sort=True)
    step = np.rint(df["timestep_time"].to_numpy() / STEP).astype(np.int64)
    codes, ids = pd.factorize(df["vehicle_id"].to_numpy(), sort=True)
    type_of = df.groupby(codes)["vehicle_type"].first()
    kinds = [t if t in AGENT_CLASSES else "pedestrian" for t in type_of.reindex(range(len(ids)))]
    length = np.array([AGENT_CLASSES[k].length for k in kinds])[codes]
    heading = wrap_angle(np.radians(90.0 - df["vehicle_angle"].to_numpy()))
    front = df[["vehicle_x", "vehicle_y"]].to_numpy(np.float64)
    xy = front - 0.5 * length[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    speed = df["vehicle_speed"].to_numpy(np.float64)

    order = np.lexsort((step, codes))  # by agent, then step
    a, s = codes[order], step[order]
    same = a[1:] == a[:-1]
    dxy = np.linalg.norm(np.diff(xy[order], axis=0), axis=1)
    vmax = np.maximum(speed[order][1:], speed[order][:-1])
    gap = s[1:] - s[:-1]
    teleport = same & ((gap > 1) | (dxy > vmax * STEP * 1.5 + jump_slack))
    is_vehicle = np.isin(np.array(kinds)[a], VEHICLE_CLASSES + ("bicycle",))
    dyaw = np.abs(wrap_angle(np.diff(heading[order])))
    moving = np.minimum(speed[order][1:], speed[order][:-1]) > 1.0
    yaw_jump = same & is_vehicle[1:] & moving & (dyaw > max_yaw_step) & ~teleport
    bad_tele = np.unique(a[1:][teleport])
    bad_yaw = np.setdiff1d(np.unique(a[1:][yaw_jump]), bad_tele)
    keep = ~np.isin(codes, np.concatenate([bad_tele, bad_yaw]))

    order = np.lexsort((codes, step))
    order = order[keep[order]]
    return Tracks(
        ids=[str(i) for i in ids],
        kinds=kinds,
        step=step[order],
        agent=codes[order].astype(np.int64),
        xy=xy[order],
        heading=heading[order],
        speed=speed[order],
        removed={"teleport": int(len(bad_tele)), "heading_jump": int(len(bad_yaw))},
        lane=lane_code[order].astype(np.int64),
        lane_names=[str(n) for n in lane_names],
    )
