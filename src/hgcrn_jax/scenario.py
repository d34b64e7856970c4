"""Scenario and map types (numpy only).

Units: metres, radians, metres per second, nanoseconds. Coordinates are the city frame of
the source (AV2 city frame, or the SUMO network's projected frame). Angles follow AV2: the
heading is counter-clockwise from the +x axis.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hgcrn_jax.errors import InvalidValuesError

# Argoverse 2 object types (av2.datasets.motion_forecasting.data_schema.ObjectType).
OBJECT_TYPES: tuple[str, ...] = (
    "vehicle",
    "pedestrian",
    "motorcyclist",
    "cyclist",
    "bus",
    "static",
    "background",
    "construction",
    "riderless_bicycle",
    "unknown",
)
DYNAMIC_OBJECT_TYPES: tuple[str, ...] = OBJECT_TYPES[:5]
# the agents that drive on lanes (off-road and backwards metrics, the on-road loss)
ROAD_USER_TYPES: tuple[str, ...] = ("vehicle", "bus", "motorcyclist", "cyclist")
ROAD_USERS: tuple[int, ...] = tuple(OBJECT_TYPES.index(t) for t in ROAD_USER_TYPES)  # codes
STEP_S = 0.1  # seconds between steps: both AV2's and AV1's tracks are at 10 Hz

# Argoverse 2 track categories (TrackCategory).
TRACK_FRAGMENT, UNSCORED_TRACK, SCORED_TRACK, FOCAL_TRACK = 0, 1, 2, 3

# Argoverse 2 lane types.
LANE_TYPES: tuple[str, ...] = ("VEHICLE", "BIKE", "BUS")


@dataclass(frozen=True)
class Scenario:
    """The tracks of one scenario, dense over time.

    N tracks, T timesteps at 10 Hz (AV2: T = 110, of which ``num_observed`` = 50 observed).
    Rows a track lacks (it starts late or ends early) are masked in ``valid``, not
    interpolated; masked entries hold 0.
    """

    scenario_id: str
    city: str
    track_ids: tuple[str, ...]  # (N,)
    object_types: tuple[str, ...]  # (N,) AV2 names, see OBJECT_TYPES
    categories: np.ndarray  # (N,) int64, AV2 TrackCategory 0..3
    positions: np.ndarray  # (N, T, 2) float64, metres
    headings: np.ndarray  # (N, T) float64, radians
    velocities: np.ndarray  # (N, T, 2) float64, m/s
    valid: np.ndarray  # (N, T) bool
    focal_index: int
    av_index: int
    num_observed: int = 50
    start_timestamp_ns: int = 0
    end_timestamp_ns: int = 0
    map_id: int = 0
    slice_id: str = ""

    @property
    def num_tracks(self) -> int:
        return len(self.track_ids)

    @property
    def num_steps(self) -> int:
        return int(self.positions.shape[1])

    @property
    def focal_track_id(self) -> str:
        return self.track_ids[self.focal_index]

    def validate(self, source: str = "<scenario>") -> None:
        """Check shapes, dtypes, finiteness and index ranges; raise InvalidValuesError."""
        n = len(self.track_ids)
        t = self.positions.shape[1] if self.positions.ndim == 3 else -1
        expect = {
            "positions": (self.positions, (n, t, 2)),
            "headings": (self.headings, (n, t)),
            "velocities": (self.velocities, (n, t, 2)),
            "valid": (self.valid, (n, t)),
            "categories": (self.categories, (n,)),
        }
        for name, (arr, shape) in expect.items():
            if arr.shape != shape:
                raise InvalidValuesError(source, f"{name} has shape {arr.shape}, want {shape}")
        if len(self.object_types) != n:
            raise InvalidValuesError(source, "object_types and track_ids differ in length")
        if self.valid.dtype != np.bool_:
            raise InvalidValuesError(source, "valid must be bool")
        for name in ("positions", "headings", "velocities"):
            arr = getattr(self, name)
            if not np.all(np.isfinite(arr[self.valid])):
                raise InvalidValuesError(source, f"non-finite {name} at valid steps")
        unknown = sorted(set(self.object_types) - set(OBJECT_TYPES))
        if unknown:
            raise InvalidValuesError(source, f"unknown object types {unknown}")
        if not 0 <= self.focal_index < n:
            raise InvalidValuesError(source, f"focal index {self.focal_index} out of range")
        if not 0 <= self.num_observed <= t:
            raise InvalidValuesError(source, f"num_observed {self.num_observed} > T={t}")
        if not self.valid[self.focal_index, self.num_observed - 1]:
            raise InvalidValuesError(source, "focal track not valid at the last observed step")


@dataclass(frozen=True)
class LaneSegment:
    """One lane segment. Polylines are (M, 3) float64 (x, y, z), in driving order. AV1
    maps have centerlines only: their boundaries are None, and nothing in graph building
    reads them (the figures draw them where they exist)."""

    id: int
    centerline: np.ndarray  # (M, 3)
    left_boundary: np.ndarray | None  # (Ml, 3); None in AV1
    right_boundary: np.ndarray | None  # (Mr, 3); None in AV1
    predecessors: tuple[int, ...]
    successors: tuple[int, ...]
    left_neighbor_id: int | None
    right_neighbor_id: int | None
    is_intersection: bool
    lane_type: str  # one of LANE_TYPES
    left_mark_type: str = "NONE"
    right_mark_type: str = "NONE"
    turn_direction: str = "NONE"  # AV1: NONE | LEFT | RIGHT
    has_traffic_control: bool = False  # AV1


@dataclass(frozen=True)
class PedestrianCrossing:
    """A crossing as two parallel edges, each (2, 3)."""

    id: int
    edge1: np.ndarray
    edge2: np.ndarray


@dataclass(frozen=True)
class DrivableArea:
    """A closed polygon (M, 3)."""

    id: int
    boundary: np.ndarray


@dataclass(frozen=True)
class LaneMap:
    """The local HD map of a scenario, keyed by lane segment id (insertion order kept)."""

    lane_segments: dict[int, LaneSegment]
    pedestrian_crossings: dict[int, PedestrianCrossing] = field(default_factory=dict)
    drivable_areas: dict[int, DrivableArea] = field(default_factory=dict)

    def validate(self, source: str = "<map>") -> None:
        """Check polylines are (M>=2, 3) and finite, ids match keys, lane types known."""
        for key, seg in self.lane_segments.items():
            if key != seg.id:
                raise InvalidValuesError(source, f"lane key {key} != id {seg.id}")
            for name in ("centerline", "left_boundary", "right_boundary"):
                arr = getattr(seg, name)
                if arr is None and name != "centerline":
                    continue  # AV1: centerlines only
                if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < 2:
                    raise InvalidValuesError(source, f"lane {key} {name} has shape {arr.shape}")
                if not np.all(np.isfinite(arr)):
                    raise InvalidValuesError(source, f"lane {key} {name} is not finite")
            if seg.lane_type not in LANE_TYPES:
                raise InvalidValuesError(source, f"lane {key} has lane type {seg.lane_type!r}")
