"""The road networks shipped in the ``eclipse-sumo`` wheel that we simulate, with demand.

Demand (seconds between departures per agent class) was tuned so traffic flows: with it,
under 10% of agents teleport (SUMO's sign of a jam) and windows hold several interacting
agents. Both Berlin networks are derived from OpenStreetMap (ODbL).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from hgcrn_jax.sim.traffic import Demand, sumo_home

OSM_ATTRIBUTION = (
    "Road network derived from OpenStreetMap data, (c) OpenStreetMap contributors, "
    "available under the Open Database License (ODbL) 1.0; network file shipped with "
    "Eclipse SUMO (EPL-2.0)."
)


@dataclass(frozen=True)
class RoadNetwork:
    name: str
    relpath: str  # below $SUMO_HOME/tools/game
    city: str
    description: str
    attribution: str
    demand: Demand
    map_id: int

    def path(self) -> Path:
        return sumo_home() / "tools" / "game" / self.relpath


NETWORKS: dict[str, RoadNetwork] = {
    n.name: n
    for n in (
        RoadNetwork(
            "berlin_adlershof",
            "DRT/osm.net.xml",
            "berlin-adlershof",
            "Berlin-Adlershof, 2.6 x 3.3 km urban grid with traffic lights, bike lanes, crossings",
            OSM_ATTRIBUTION,
            Demand(
                {
                    "car": 1.2,
                    "truck": 12.0,
                    "bus": 30.0,
                    "motorcycle": 15.0,
                    "bicycle": 6.0,
                    "pedestrian": 3.0,
                }
            ),
            map_id=1,
        ),
        RoadNetwork(
            "berlin_a10",
            "A10KW/osm.net.xml",
            "berlin-a10",
            "Berlin ring motorway (A10) section with ramps and the adjoining roads",
            OSM_ATTRIBUTION,
            Demand({"car": 0.6, "truck": 4.0, "bus": 60.0, "motorcycle": 12.0}, min_distance=500.0),
            map_id=2,
        ),
        RoadNetwork(
            "braunschweig",
            "bs3d/bs.net.xml",
            "braunschweig",
            "Braunschweig inner-city network (SUMO's bs3d example, built from plain XML)",
            "Network file shipped with Eclipse SUMO (EPL-2.0), tools/game/bs3d.",
            Demand(
                {
                    "car": 2.5,
                    "truck": 20.0,
                    "bus": 40.0,
                    "motorcycle": 15.0,
                    "bicycle": 8.0,
                    "pedestrian": 5.0,
                },
                min_distance=200.0,
            ),
            map_id=3,
        ),
    )
}

# The test split's city is never seen in train/val: generalisation to a new city.
SPLIT_NETWORKS: dict[str, tuple[str, ...]] = {
    "train": ("berlin_adlershof", "berlin_a10"),
    "val": ("berlin_adlershof", "berlin_a10"),
    "test": ("braunschweig",),
}
SPLIT_SEED_BASE = {"train": 1000, "val": 2000, "test": 3000}
