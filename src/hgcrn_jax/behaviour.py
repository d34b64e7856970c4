"""The behaviour suite: hand-made scenes whose right answer the history and the map alone
decide, and the checks of a forecast against that answer.

Each scene is an Argoverse 2 scenario as the data holds them: 10 Hz, 110 steps of which
50 observed (60 to forecast), the focal track (category 3) first, an ``AV`` track
(unscored, as in AV2 and the embedded data), every other track categorised as the
simulator and AV2 do it (scored: observed at every step, of a dynamic type, within 30 m
of the AV at the last observed step; unscored otherwise), a few static objects on the
sidewalk, and a map of lane segments (about 25 m each) with boundaries, mark types,
successors, neighbours, a drivable area and, at the junction, pedestrian crossings.
Roads are two-way, one lane each way, built in a road frame (x along the focal agent's
lane, y to its left, the road's centre line at y = 0, the focal lane's centre at
y = -LANE_WIDTH / 2, the focal agent at x = 0 at the last observed step) and placed in
the city frame at ``POSE``.

The cases (``suite()``) and their checks, each tolerance a constant below:
- ``free_road_<v>``: a straight road with no junction on it, a car at a steady v m/s
  (5, 10, 15, 20, 25): the top mode's distance along the lane within ``DISTANCE_TOL``
  of v x 6 s; every point of every mode between the curbs; every mode ends ahead.
- ``junction_<v>``: the same road with a four-way junction ahead (entry v x 2.5 s ahead;
  straight, left and right lanes through it), nothing else on the road but the AV behind,
  a steady v m/s (10, 15, 20): the top mode ends on an exit lane past the junction.
- ``braking_<v0>_<a>``: a car that cruised at v0 and has braked at a m/s^2 for the last
  2 s of its history on the free road: the top mode's stop point (its farthest distance
  along the lane) within ``STOP_TOL`` of the kinematic stop point v^2 / 2a, v and a
  estimated from the history's positions (``kinematic_stop``).
- ``parked``: a car parked at the curb (standing all 11 s, a few centimetres of tracking
  noise as the simulator gives its parked cars) beside a car driving past: the parked
  car's top mode stays within ``PARKED_TOL`` of where it stands, at every step.
- ``leader_<vf>_<vl>``: a car at a steady vf closing on a slower leader at a steady vl in
  its lane: no mode of the follower passes through the leader's forecast. The leader's
  forecast is its constant-velocity (CV) path from its history (the leader has nothing
  ahead of it, so CV is its right answer, and it does not depend on the model under
  test): at every step where a mode is in the leader's lane (within half a lane of its
  centre), the mode's centre stays at least ``CAR_LENGTH`` behind the leader's.
- ``platoon_<v>`` and ``platoon_junction_<v>``: a car at a steady v m/s (10, 15) behind a
  leader that keeps going at the same speed, ``PLATOON_HEADWAY_S`` ahead in its lane, on
  the free road and towards the junction (the leader then half a second from its
  entry): the cruising traffic the top mode must not brake for. On the free road the top
  mode's distance within ``DISTANCE_TOL`` of v x 6 s and no mode through the leader; at
  the junction the top mode past the exit.

``evaluate`` scores one forecast of a case's subject; ``run_suite`` every case through a
forecast function such as ``api.Forecaster.forecast_scenario`` or
``constant_velocity_forecasts`` (the reference: it passes the steady and parked cases and
fails the braking and leader cases and passes the platoons, which shows the checks can
tell them apart).
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from hgcrn_jax.graph.frame import Frame
from hgcrn_jax.scenario import (
    DYNAMIC_OBJECT_TYPES,
    FOCAL_TRACK,
    SCORED_TRACK,
    STEP_S,
    TRACK_FRAGMENT,
    UNSCORED_TRACK,
    DrivableArea,
    LaneMap,
    LaneSegment,
    PedestrianCrossing,
    Scenario,
)

NUM_OBSERVED = 50  # AV2: 5 s observed at 10 Hz
NUM_STEPS = 110  # and 6 s to forecast
HORIZON_S = (NUM_STEPS - NUM_OBSERVED) * STEP_S  # 6.0 s
LANE_WIDTH = 3.5  # metres, one lane each way
SEGMENT_LENGTH = 25.0  # metres per lane segment of a road (AV2's are 10-30 m)
CAR_LENGTH = 4.6  # metres (the simulator's passenger car)
CAR_WIDTH = 1.8
SCORED_RADIUS = 30.0  # metres from the AV: AV2's scored tracks (and the simulator's)
ROAD = (-200.0, 250.0)  # the road's extent along x, road frame (covers 25 m/s both ways)
JUNCTION_HALF = 10.0  # metres: the junction box is 20 m x 20 m
JUNCTION_IN_S = 2.5  # junction: the car reaches the junction's entry in this many seconds
# road frame -> city frame (an arbitrary place and heading, so that frames are exercised)
POSE = Frame(np.array([2461.3, -1187.6]), 0.52)
NAMESPACE = uuid.UUID("1d7c4a02-59e3-4b8e-9b31-3f6a2c8d0e47")

# the tolerances, one per check
DISTANCE_TOL = 0.10  # free road: |top mode's distance along the lane - v x 6 s| <= 10 %
CURB_TOL = 0.0  # free road: every point of every mode at most this far beyond a curb (m)
AHEAD_TOL = 0.0  # free road: every mode's endpoint more than this far ahead (m)
EXIT_TOL = 0.0  # junction: the top mode's endpoint at least this far past the exit (m)
EXIT_LATERAL = LANE_WIDTH / 2  # junction: ... and within half a lane of an exit lane
STOP_TOL = 0.20  # braking: |top mode's stop point - kinematic stop point| <= 20 %
STOP_FIT_S = 1.5  # braking: seconds of history the speed and deceleration are fitted on
PARKED_TOL = 1.0  # parked: the top mode within 1 m of where the car stands, every step
LEADER_GAP = CAR_LENGTH  # leader: centre-to-centre gap in its lane, at every step (m)

FREE_ROAD_SPEEDS = (5.0, 10.0, 15.0, 20.0, 25.0)
JUNCTION_SPEEDS = (10.0, 15.0, 20.0)
BRAKING = ((12.0, 2.0), (15.0, 2.5), (20.0, 3.0))  # (cruise speed v0, deceleration a)
BRAKE_FOR_S = 2.0  # seconds of braking before the last observed step
LEADERS = ((12.0, 8.0, 20.0), (15.0, 5.0, 25.0))  # (follower v, leader v, gap now (m))
PLATOON_SPEEDS = (10.0, 15.0)  # platoon: follower and leader at the same steady speed
PLATOON_HEADWAY_S = 2.0  # platoon: the leader this many seconds ahead (the two-second rule)
PASSING_SPEED = 10.0  # parked: the car that drives past it (the focal agent)
PARK_OFFSET = LANE_WIDTH / 2 + 0.2 + CAR_WIDTH / 2  # from the lane centre, as the simulator


@dataclass(frozen=True)
class Check:
    """One check of a forecast: ``measure`` maps the subject's modes (K, F, 2, road frame)
    and probabilities (K,) to one number; it passes where ``passes`` says so."""

    name: str
    quantity: str  # what the number is, with its unit
    tolerance: str  # the tolerance in words, with its values
    measure: Callable[[np.ndarray, np.ndarray], float]
    passes: Callable[[float], bool]


@dataclass(frozen=True)
class Case:
    name: str
    kind: str  # free_road | junction | braking | parked | leader
    scenario: Scenario
    lane_map: LaneMap
    subject: str  # the track whose forecast is checked
    checks: tuple[Check, ...]
    params: dict = field(default_factory=dict)  # what the scene was built with


@dataclass(frozen=True)
class Outcome:
    case: str
    check: str
    quantity: str
    measured: float
    tolerance: str
    passed: bool


# ---------------------------------------------------------------- geometry


def project(route: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (..., 2) onto a polyline (M, 2): (distance along it, signed offset to its
    left), both (...,), from the nearest of its segments."""
    pts = np.asarray(pts, float)
    a, b = route[:-1], route[1:]
    seg = b - a
    length = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(length)])[:-1]
    rel = pts[..., None, :] - a  # (..., S, 2)
    t = np.clip((rel * seg).sum(-1) / np.maximum(length**2, 1e-12), 0.0, 1.0)
    near = a + t[..., None] * seg
    dist = np.linalg.norm(pts[..., None, :] - near, axis=-1)
    i = dist.argmin(-1)
    pick = lambda x: np.take_along_axis(x, i[..., None], -1)[..., 0]  # noqa: E731
    s = cum[i] + pick(t) * length[i]
    cross = seg[i, 0] * pick(rel[..., 1]) - seg[i, 1] * pick(rel[..., 0])
    return s, np.sign(cross) * pick(dist)


def _offset(pts: np.ndarray, d: float) -> np.ndarray:
    """The polyline (M, 2) moved ``d`` to its left."""
    tangent = np.gradient(pts, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return pts + d * np.stack([-tangent[:, 1], tangent[:, 0]], -1)


def _bezier(p0, h0, p1, h1, num: int = 11) -> np.ndarray:
    """A cubic from p0 leaving at heading h0 to p1 arriving at heading h1 (a lane through
    a junction)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    k = 0.4 * np.linalg.norm(p1 - p0)
    c0 = p0 + k * np.array([np.cos(h0), np.sin(h0)])
    c1 = p1 - k * np.array([np.cos(h1), np.sin(h1)])
    u = np.linspace(0.0, 1.0, num)[:, None]
    return (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * c0 + 3 * (1 - u) * u**2 * c1 + u**3 * p1


def _line(p0, p1, spacing: float = 2.0) -> np.ndarray:
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    n = max(2, int(np.ceil(np.linalg.norm(p1 - p0) / spacing)) + 1)
    return p0 + np.linspace(0.0, 1.0, n)[:, None] * (p1 - p0)


def _xyz(pts: np.ndarray) -> np.ndarray:
    city = POSE.to_city(pts)
    return np.concatenate([city, np.zeros((len(city), 1))], 1)


# ---------------------------------------------------------------- maps


class _Map:
    """Lane segments built in the road frame, written to the city frame by ``done``."""

    def __init__(self) -> None:
        self.lanes: dict[int, dict] = {}
        self.crossings: list[tuple[np.ndarray, np.ndarray]] = []
        self.areas: list[np.ndarray] = []
        self.next_id = 40100001  # AV2's lane ids are large integers

    def chain(self, p0, p1, lmark="DOUBLE_SOLID_YELLOW", rmark="SOLID_WHITE") -> list[int]:
        """A straight lane from p0 to p1 in segments of about SEGMENT_LENGTH."""
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        n = max(1, int(round(np.linalg.norm(p1 - p0) / SEGMENT_LENGTH)))
        ids = []
        for k in range(n):
            a, b = p0 + (p1 - p0) * k / n, p0 + (p1 - p0) * (k + 1) / n
            ids.append(self.add(_line(a, b), False, lmark, rmark))
            if k:
                self.link(ids[-2], ids[-1])
        return ids

    def add(self, pts: np.ndarray, inter: bool, lmark="NONE", rmark="NONE") -> int:
        lid = self.next_id
        self.next_id += 1
        self.lanes[lid] = dict(
            pts=pts, inter=inter, lmark=lmark, rmark=rmark, pred=[], succ=[], left=None
        )
        return lid

    def link(self, a: int, b: int) -> None:
        self.lanes[a]["succ"].append(b)
        self.lanes[b]["pred"].append(a)

    def opposite(self, fwd: list[int], back: list[int]) -> None:
        """Two chains of one road in opposite directions, split at the same places: each
        segment's left neighbour is the one across the centre line (as the simulator's
        maps have it)."""
        for a, b in zip(fwd, back[::-1]):
            self.lanes[a]["left"], self.lanes[b]["left"] = b, a

    def done(self) -> LaneMap:
        segs = {}
        for lid, v in self.lanes.items():
            segs[lid] = LaneSegment(
                id=lid,
                centerline=_xyz(v["pts"]),
                left_boundary=_xyz(_offset(v["pts"], LANE_WIDTH / 2)),
                right_boundary=_xyz(_offset(v["pts"], -LANE_WIDTH / 2)),
                predecessors=tuple(v["pred"]),
                successors=tuple(v["succ"]),
                left_neighbor_id=v["left"],
                right_neighbor_id=None,
                is_intersection=v["inter"],
                lane_type="VEHICLE",
                left_mark_type=v["lmark"],
                right_mark_type=v["rmark"],
            )
        cross = {
            9000 + i: PedestrianCrossing(9000 + i, _xyz(e1), _xyz(e2))
            for i, (e1, e2) in enumerate(self.crossings)
        }
        areas = {8000 + i: DrivableArea(8000 + i, _xyz(p)) for i, p in enumerate(self.areas)}
        return LaneMap(segs, cross, areas)


def _rect(x0, x1, y0, y1) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def straight_road() -> tuple[LaneMap, dict[str, np.ndarray]]:
    """The free road: one lane each way along x over ``ROAD``, nothing on it. Returns the
    map and the routes checks measure along (road frame): ``lane``, the focal lane's
    centre line, extended far beyond the map so that nothing is clipped."""
    x0, x1 = ROAD
    m = _Map()
    y = LANE_WIDTH / 2
    m.opposite(m.chain([x0, -y], [x1, -y]), m.chain([x1, y], [x0, y]))
    m.areas.append(_rect(x0, x1, -LANE_WIDTH, LANE_WIDTH))
    return m.done(), {"lane": np.array([[-1e4, -y], [1e4, -y]])}


def junction_road(centre: float) -> tuple[LaneMap, dict[str, np.ndarray], dict[str, float]]:
    """The road with a four-way junction centred at x = ``centre``: every arm a two-way
    road of one lane each way, every incoming lane joined to the three other arms' outgoing
    lanes by an intersection lane (straight, left, right), a pedestrian crossing on each
    arm. Returns the map, the focal lane's routes through it (``straight``, ``left``,
    ``right``: approach, junction lane, exit, extended far) and the distance along each
    route at which it leaves the junction.
    Long: the junction's lanes are written out one by one, as hand-made geometry is."""
    x0, x1 = ROAD
    y, R, c = LANE_WIDTH / 2, JUNCTION_HALF, centre
    arm = max(x1 - c - R, 100.0)
    m = _Map()
    # (incoming end, its heading, outgoing start, its heading, far end of the arm)
    west_in = m.chain([x0, -y], [c - R, -y])
    west_out = m.chain([c - R, y], [x0, y])
    east_out = m.chain([c + R, -y], [c + R + arm, -y])
    east_in = m.chain([c + R + arm, y], [c + R, y])
    north_in = m.chain([c - y, R + arm], [c - y, R])
    north_out = m.chain([c + y, R], [c + y, R + arm])
    south_in = m.chain([c + y, -R - arm], [c + y, -R])
    south_out = m.chain([c - y, -R], [c - y, -R - arm])
    for fwd, back in ((west_in, west_out), (east_out, east_in)):
        m.opposite(fwd, back)
    m.opposite(north_out, north_in)
    m.opposite(south_in, south_out)
    ins = {  # arm: (last segment, end point, heading)
        "west": (west_in[-1], (c - R, -y), 0.0),
        "east": (east_in[-1], (c + R, y), np.pi),
        "north": (north_in[-1], (c - y, R), -np.pi / 2),
        "south": (south_in[-1], (c + y, -R), np.pi / 2),
    }
    outs = {  # arm: (first segment, start point, heading)
        "west": (west_out[0], (c - R, y), np.pi),
        "east": (east_out[0], (c + R, -y), 0.0),
        "north": (north_out[0], (c + y, R), np.pi / 2),
        "south": (south_out[0], (c - y, -R), -np.pi / 2),
    }
    through = {}
    for a, (last, p0, h0) in ins.items():
        for b, (first, p1, h1) in outs.items():
            if a != b:
                pts = _bezier(p0, h0, p1, h1)
                lid = m.add(pts, True)
                m.link(last, lid)
                m.link(lid, first)
                if a == "west":
                    through[b] = pts
    w = LANE_WIDTH  # a crossing on each arm, 1 m to 4 m outside the junction
    for a, b in ((c - R - 4.0, c - R - 1.0), (c + R + 1.0, c + R + 4.0)):
        m.crossings.append((np.array([[a, -w], [a, w]]), np.array([[b, -w], [b, w]])))
    for a, b in ((R + 1.0, R + 4.0), (-R - 4.0, -R - 1.0)):
        m.crossings.append((np.array([[c - w, a], [c + w, a]]), np.array([[c - w, b], [c + w, b]])))
    m.areas += [
        _rect(x0, c - R, -2 * y, 2 * y),
        _rect(c + R, c + R + arm, -2 * y, 2 * y),
        _rect(c - 2 * y, c + 2 * y, R, R + arm),
        _rect(c - 2 * y, c + 2 * y, -R - arm, -R),
        _rect(c - R, c + R, -R, R),
    ]
    far = 1e4
    approach = np.array([[-far, -y], [c - R, -y]])
    exits = {
        "straight": np.array([[c + R, -y], [far, -y]]),
        "left": np.array([[c + y, R], [c + y, far]]),
        "right": np.array([[c - y, -R], [c - y, -far]]),
    }
    names = {"straight": "east", "left": "north", "right": "south"}
    routes, exit_at = {}, {}
    for name, tail in exits.items():
        inner = through[names[name]]
        routes[name] = np.concatenate([approach, inner[1:-1], tail])
        exit_at[name] = float(project(routes[name], tail[:1])[0][0])
    return m.done(), routes, exit_at


# ---------------------------------------------------------------- tracks


def _times() -> np.ndarray:
    """Seconds from the last observed step, (NUM_STEPS,)."""
    return (np.arange(NUM_STEPS) - (NUM_OBSERVED - 1)) * STEP_S


def speed_profile(v0: float, changes: Sequence[tuple[float, float]] = ()) -> np.ndarray:
    """Speeds (NUM_STEPS,) starting at v0 at the first step, the acceleration set to
    ``a`` from time ``t`` on for each (t, a) of ``changes`` (seconds from the last observed
    step); a car that brakes to a stop stays stopped."""
    t = _times()
    acc = np.zeros(NUM_STEPS)
    for when, a in changes:
        acc[t >= when - 1e-9] = a
    v = np.empty(NUM_STEPS)
    v[0] = v0
    for i in range(1, NUM_STEPS):
        v[i] = max(0.0, v[i - 1] + acc[i - 1] * STEP_S)
    return v


def distance_along(speed: np.ndarray) -> np.ndarray:
    """Distances (NUM_STEPS,) of a speed profile (trapezoid rule), 0 at the last observed
    step."""
    s = np.concatenate([[0.0], np.cumsum((speed[1:] + speed[:-1]) / 2 * STEP_S)])
    return s - s[NUM_OBSERVED - 1]


@dataclass(frozen=True)
class _Track:
    track_id: str
    object_type: str
    xy: np.ndarray  # (T, 2) road frame
    heading: np.ndarray  # (T,) road frame
    speed: np.ndarray  # (T,)


def _driving(track_id, x_now: float, y: float, speed: np.ndarray, heading: float = 0.0):
    """A vehicle along the line y = ``y`` (x growing for heading 0, falling for pi)."""
    s = distance_along(speed) * np.cos(heading)
    xy = np.stack([x_now + s, np.full(NUM_STEPS, y)], -1)
    return _Track(track_id, "vehicle", xy, np.full(NUM_STEPS, heading), speed)


def _standing(track_id, kind: str, xy, heading: float, rng: np.random.Generator):
    """An object standing still with the simulator's tracking noise (3 cm, 0.01 rad)."""
    pos = np.asarray(xy, float) + rng.normal(0.0, 0.03, (NUM_STEPS, 2))
    head = heading + rng.normal(0.0, 0.01, NUM_STEPS)
    return _Track(track_id, kind, pos, head, np.zeros(NUM_STEPS))


def _sidewalk(xs: Sequence[float], rng) -> list[_Track]:
    """Static objects at the outer edge of the focal lane's sidewalk."""
    kinds = ("static", "background", "static", "riderless_bicycle")
    return [
        _standing(str(900001 + i), kinds[i % len(kinds)], [x, -LANE_WIDTH - 3.0], 0.0, rng)
        for i, x in enumerate(xs)
    ]


def _scenario(name: str, tracks: list[_Track], av: int) -> Scenario:
    """Tracks (the focal first, ``av`` the AV's index) -> an AV2 scenario in the city
    frame, categorised as the simulator categorises (see the module's docstring)."""
    n = len(tracks)
    pos = np.stack([POSE.to_city(t.xy) for t in tracks])
    head = np.stack([t.heading for t in tracks]) + POSE.rotation
    head = (head + np.pi) % (2 * np.pi) - np.pi
    speed = np.stack([t.speed for t in tracks])
    vel = speed[..., None] * np.stack([np.cos(head), np.sin(head)], -1)
    valid = np.ones((n, NUM_STEPS), bool)
    types = tuple(t.object_type for t in tracks)
    now = NUM_OBSERVED - 1
    near_av = np.linalg.norm(pos[:, now] - pos[av, now], axis=1) < SCORED_RADIUS
    full = valid.all(1)
    cats = np.where(full, UNSCORED_TRACK, TRACK_FRAGMENT).astype(np.int64)
    cats[full & np.isin(types, DYNAMIC_OBJECT_TYPES) & near_av] = SCORED_TRACK
    cats[0] = FOCAL_TRACK
    cats[av] = UNSCORED_TRACK
    ids = tuple("AV" if i == av else t.track_id for i, t in enumerate(tracks))
    return Scenario(
        scenario_id=str(uuid.uuid5(NAMESPACE, name)),
        city="behaviour",
        track_ids=ids,
        object_types=types,
        categories=cats,
        positions=pos.round(3),
        headings=head,
        velocities=vel.round(3),
        valid=valid,
        focal_index=0,
        av_index=av,
        num_observed=NUM_OBSERVED,
        start_timestamp_ns=0,
        end_timestamp_ns=int(round((NUM_STEPS - 1) * STEP_S * 1e9)),
        slice_id="behaviour",
    )


def _follower_av(focal: _Track) -> _Track:
    """The AV behind the focal car in its lane, on the same speed profile (it keeps its
    gap, so it asks nothing of the focal car)."""
    gap = max(15.0, 1.2 * focal.speed[NUM_OBSERVED - 1] + 5.0)
    return _driving("AV", focal.xy[NUM_OBSERVED - 1, 0] - gap, focal.xy[0, 1], focal.speed)


def _rng(name: str) -> np.random.Generator:
    return np.random.default_rng(uuid.uuid5(NAMESPACE, name).int % 2**32)


# ---------------------------------------------------------------- measures


def kinematic_stop(history: np.ndarray, fit_s: float = STOP_FIT_S) -> tuple[float, float, float]:
    """(speed now, deceleration, stop distance v^2 / 2a) from a history of positions
    (H, 2) at 10 Hz: the speeds between steps of the last ``fit_s`` seconds fitted by a
    line; the distance is inf where the track does not slow down."""
    n = int(round(fit_s / STEP_S))
    p = np.asarray(history, float)[-(n + 1) :]
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / STEP_S
    t = (np.arange(len(v)) - len(v) + 0.5) * STEP_S  # midpoints, the last at -0.05 s
    slope, v_now = np.polyfit(t, v, 1)
    a = -slope
    return float(v_now), float(a), float(v_now**2 / (2 * a)) if a > 1e-6 else float("inf")


def top_mode(traj: np.ndarray, prob: np.ndarray) -> np.ndarray:
    """The mode a single forecast is: the most probable one (F, 2)."""
    return np.asarray(traj)[int(np.argmax(prob))]


def _on(route: np.ndarray, start: float = 0.0):
    """Distance along and offset from ``route`` of points, measured from ``start``."""

    def f(pts):
        s, d = project(route, pts)
        return s - start, d

    return f


def _lane_start(route: np.ndarray, x_now: float, y: float) -> float:
    return float(project(route, np.array([[x_now, y]]))[0][0])


def _free_road_checks(v: float, route: np.ndarray) -> tuple[Check, ...]:
    along = _on(route, _lane_start(route, 0.0, -LANE_WIDTH / 2))
    want = v * HORIZON_S
    lo, hi = -LANE_WIDTH / 2, 1.5 * LANE_WIDTH  # the curbs, as offsets from the focal lane

    def distance(traj, prob):
        return float(along(top_mode(traj, prob)[-1:])[0][0])

    def beyond_curb(traj, prob):
        d = along(traj)[1]
        return float(np.maximum(lo - d, d - hi).max())

    def least_ahead(traj, prob):
        return float(along(traj[:, -1])[0].min())

    return (
        Check(
            "top mode distance",
            "top mode's distance along the lane at 6 s (m)",
            f"{want:.1f} m ± {DISTANCE_TOL:.0%} (v x 6 s)",
            distance,
            lambda x: abs(x - want) <= DISTANCE_TOL * want,
        ),
        Check(
            "every mode on the road",
            "farthest point of any mode beyond a curb (m; < 0 inside)",
            f"<= {CURB_TOL:g} m",
            beyond_curb,
            lambda x: x <= CURB_TOL,
        ),
        Check(
            "every mode ahead",
            "least endpoint distance along the lane of any mode (m)",
            f"> {AHEAD_TOL:g} m",
            least_ahead,
            lambda x: x > AHEAD_TOL,
        ),
    )


def free_road(v: float) -> Case:
    name = f"free_road_{v:g}"
    lmap, routes = straight_road()
    focal = _driving("100001", 0.0, -LANE_WIDTH / 2, speed_profile(v))
    tracks = [focal, _follower_av(focal), *_sidewalk([-40.0, -15.0, 10.0, 35.0], _rng(name))]
    scen = _scenario(name, tracks, av=1)
    checks = _free_road_checks(v, routes["lane"])
    return Case(name, "free_road", scen, lmap, "100001", checks, {"speed": v})


def junction(v: float) -> Case:
    name = f"junction_{v:g}"
    entry = v * JUNCTION_IN_S  # metres ahead of the car
    centre = entry + JUNCTION_HALF
    lmap, routes, exit_at = junction_road(centre)
    focal = _driving("100001", 0.0, -LANE_WIDTH / 2, speed_profile(v))
    tracks = [focal, _follower_av(focal), *_sidewalk([-40.0, -20.0, -5.0], _rng(name))]
    scen = _scenario(name, tracks, av=1)
    start = {k: _lane_start(r, 0.0, -LANE_WIDTH / 2) for k, r in routes.items()}
    params = {
        "speed": v,
        "junction_entry_m": entry,
        "junction_exit_m": exit_at["straight"] - start["straight"],
    }
    return Case(name, "junction", scen, lmap, "100001", (_through(routes, exit_at),), params)


def _through(routes: dict[str, np.ndarray], exit_at: dict[str, float]) -> Check:
    """The junction check: the top mode ends on an exit lane past the junction."""

    def past_exit(traj, prob):
        end = top_mode(traj, prob)[-1:]
        best = None
        for k, r in routes.items():
            s, d = project(r, end)
            cand = (abs(float(d[0])), float(s[0]) - exit_at[k])
            best = cand if best is None or cand[0] < best[0] else best
        # off every route by more than half a lane: not on an exit (nan fails the check)
        return best[1] if best[0] <= EXIT_LATERAL else float("nan")

    return Check(
        "top mode through the junction",
        "top mode's endpoint past the junction's exit, along the nearest route (m)",
        f">= {EXIT_TOL:g} m, within {EXIT_LATERAL:g} m of an exit lane",
        past_exit,
        lambda x: bool(np.isfinite(x) and x >= EXIT_TOL),
    )


def braking(v0: float, a: float) -> Case:
    name = f"braking_{v0:g}_{a:g}"
    lmap, routes = straight_road()
    speed = speed_profile(v0, [(-BRAKE_FOR_S, -a)])
    focal = _driving("100001", 0.0, -LANE_WIDTH / 2, speed)
    tracks = [focal, _follower_av(focal), *_sidewalk([-40.0, -15.0, 10.0, 35.0], _rng(name))]
    scen = _scenario(name, tracks, av=1)
    hist = POSE.to_local(scen.positions[0, :NUM_OBSERVED])
    v_now, a_fit, stop = kinematic_stop(hist)
    along = _on(routes["lane"], _lane_start(routes["lane"], 0.0, -LANE_WIDTH / 2))

    def stop_point(traj, prob):
        return float(along(top_mode(traj, prob))[0].max())

    check = Check(
        "top mode stop point",
        "top mode's farthest distance along the lane (m)",
        f"{stop:.1f} m ± {STOP_TOL:.0%} (v^2/2a = {v_now:.1f}^2 / (2 x {a_fit:.2f}))",
        stop_point,
        lambda x: abs(x - stop) <= STOP_TOL * stop,
    )
    params = {"cruise_speed": v0, "deceleration": a, "speed_now": v_now, "stop_m": stop}
    return Case(name, "braking", scen, lmap, "100001", (check,), params)


def parked() -> Case:
    name = "parked"
    lmap, _ = straight_road()
    rng = _rng(name)
    focal = _driving("100001", 0.0, -LANE_WIDTH / 2, speed_profile(PASSING_SPEED))
    where = np.array([10.0, -LANE_WIDTH / 2 - PARK_OFFSET])
    car = _standing("100002", "vehicle", where, 0.0, rng)
    tracks = [focal, _follower_av(focal), car, *_sidewalk([-40.0, -15.0, 30.0], rng)]
    scen = _scenario(name, tracks, av=1)
    stands = POSE.to_local(scen.positions[2, :NUM_OBSERVED]).mean(0)

    def farthest(traj, prob):
        return float(np.linalg.norm(top_mode(traj, prob) - stands, axis=-1).max())

    check = Check(
        "top mode stays parked",
        "top mode's farthest point from where the car stands (m)",
        f"<= {PARKED_TOL:g} m",
        farthest,
        lambda x: x <= PARKED_TOL,
    )
    return Case(name, "parked", scen, lmap, "100002", (check,), {"stands_at": stands.tolist()})


def leader(v_f: float, v_l: float, gap: float) -> Case:
    """The follower (focal) at a steady ``v_f``, the leader ``gap`` m ahead at a steady
    ``v_l``; in the future (the ground truth) the follower brakes at 1.5 x the
    deceleration that just matches the leader's speed at a car length's gap."""
    name = f"leader_{v_f:g}_{v_l:g}"
    lmap, routes = straight_road()
    y = -LANE_WIDTH / 2
    dv = v_f - v_l
    a = 1.5 * dv**2 / (2 * (gap - LEADER_GAP))
    steps = [(0.0, -a), (dv / a, 0.0)]
    follower = _driving("100001", 0.0, y, speed_profile(v_f, steps))
    lead = _driving("100002", gap, y, speed_profile(v_l))
    tracks = [follower, _follower_av(follower), lead, *_sidewalk([-40.0, -15.0, 10.0], _rng(name))]
    scen = _scenario(name, tracks, av=1)
    params = {"follower_speed": v_f, "leader_speed": v_l, "gap_m": gap, "truth_decel": a}
    return Case(name, "leader", scen, lmap, "100001", (_behind(scen, 2, routes["lane"]),), params)


def _behind(scen: Scenario, lead: int, route: np.ndarray) -> Check:
    """The leader check: no mode's centre within ``LEADER_GAP`` of the leader's (track
    ``lead``) constant-velocity path, at a step where the mode is in its lane."""
    hist = POSE.to_local(scen.positions[lead, :NUM_OBSERVED])
    vel = (hist[-1] - hist[-2]) / STEP_S
    cv = hist[-1] + vel * (np.arange(1, NUM_STEPS - NUM_OBSERVED + 1) * STEP_S)[:, None]
    along = _on(route)
    s_lead, _ = along(cv)

    def least_gap(traj, prob):
        s, d = along(traj)  # (K, F)
        in_lane = np.abs(d) <= LANE_WIDTH / 2
        g = np.where(in_lane, s_lead - s, np.inf)
        return float(g.min())

    return Check(
        "no mode through the leader",
        "least centre gap to the leader's CV path, over modes and steps in its lane (m)",
        f">= {LEADER_GAP:g} m (a car length)",
        least_gap,
        lambda x: x >= LEADER_GAP,
    )


def platoon(v: float, at_junction: bool = False) -> Case:
    """The follower (focal) and a leader ``PLATOON_HEADWAY_S`` ahead, both at a steady
    ``v`` in one lane, both keep going: on the free road, or towards the junction of
    ``junction``'s scene (entry v x ``JUNCTION_IN_S`` ahead of the follower)."""
    name = f"platoon_junction_{v:g}" if at_junction else f"platoon_{v:g}"
    y, gap = -LANE_WIDTH / 2, v * PLATOON_HEADWAY_S
    follower = _driving("100001", 0.0, y, speed_profile(v))
    lead = _driving("100002", gap, y, speed_profile(v))
    tracks = [follower, _follower_av(follower), lead, *_sidewalk([-40.0, -20.0, -5.0], _rng(name))]
    scen = _scenario(name, tracks, av=1)
    params = {"speed": v, "gap_m": gap}
    if at_junction:
        entry = v * JUNCTION_IN_S
        lmap, routes, exit_at = junction_road(entry + JUNCTION_HALF)
        params["junction_entry_m"] = entry
        return Case(name, "platoon", scen, lmap, "100001", (_through(routes, exit_at),), params)
    lmap, routes = straight_road()
    checks = (_free_road_checks(v, routes["lane"])[0], _behind(scen, 2, routes["lane"]))
    return Case(name, "platoon", scen, lmap, "100001", checks, params)


def suite() -> list[Case]:
    """Every case of the suite, in the order of the table."""
    return [
        *(free_road(v) for v in FREE_ROAD_SPEEDS),
        *(junction(v) for v in JUNCTION_SPEEDS),
        *(braking(v0, a) for v0, a in BRAKING),
        parked(),
        *(leader(*x) for x in LEADERS),
        *(platoon(v) for v in PLATOON_SPEEDS),
        *(platoon(v, at_junction=True) for v in PLATOON_SPEEDS),
    ]


# ---------------------------------------------------------------- scoring


def evaluate(case: Case, traj: np.ndarray, prob: np.ndarray) -> list[Outcome]:
    """The subject's forecast, modes (K, F, 2) in the city frame and probabilities (K,),
    against each of the case's checks."""
    local = POSE.to_local(np.asarray(traj, float))
    prob = np.asarray(prob, float)
    out = []
    for c in case.checks:
        x = float(c.measure(local, prob))
        out.append(Outcome(case.name, c.name, c.quantity, x, c.tolerance, bool(c.passes(x))))
    return out


Forecasts = dict[str, tuple[np.ndarray, np.ndarray]]


def run_suite(
    forecast: Callable[[Scenario, LaneMap], Forecasts], cases: Sequence[Case] | None = None
) -> list[Outcome]:
    """Every case's subject forecast by ``forecast(scenario, lane_map)`` (by track id:
    modes (K, F, 2) city frame, probabilities (K,)) and checked."""
    out = []
    for case in suite() if cases is None else cases:
        traj, prob = forecast(case.scenario, case.lane_map)[case.subject]
        out += evaluate(case, traj, prob)
    return out


def constant_velocity_forecasts(scen: Scenario, lmap: LaneMap | None = None) -> Forecasts:
    """One mode per track: its last observed velocity held for the 6 s, as the metrics'
    constant-velocity baseline (``prediction.constant_velocity``). The reference the table
    shows beside the models."""
    obs, fut = scen.num_observed, scen.num_steps - scen.num_observed
    t = np.arange(1, fut + 1) * STEP_S
    vel = scen.velocities[:, obs - 1]
    traj = scen.positions[:, obs - 1, None] + vel[:, None] * t[None, :, None]
    return {tid: (traj[i][None], np.ones(1)) for i, tid in enumerate(scen.track_ids)}


def ground_truth(case: Case) -> np.ndarray:
    """The subject's future (F, 2), city frame: what the scene was built to do."""
    i = case.scenario.track_ids.index(case.subject)
    return case.scenario.positions[i, case.scenario.num_observed :]
