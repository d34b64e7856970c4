"""The road networks we simulate, with demand: those shipped in the ``eclipse-sumo`` wheel,
and one that SUMO's ``netgenerate`` builds (``RoadNetwork.generate``).

Demand (seconds between departures per agent class) was tuned so traffic flows: with it,
under 10% of agents teleport (SUMO's sign of a jam) and windows hold several interacting
agents. Both Berlin networks are derived from OpenStreetMap (ODbL).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from data_prep.sim.traffic import Demand, run_tool, sumo_home
from hgcrn_jax.fsutil import atomic_path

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
    # netgenerate's arguments (the network is built, not shipped; ``relpath`` unused),
    # and the speed (m/s) of the edges of each priority it draws (``--random-priority``)
    generate: tuple[str, ...] = ()
    priority_speeds: tuple[tuple[int, float], ...] = ()

    def path(self) -> Path:
        return sumo_home() / "tools" / "game" / self.relpath

    def source(self, cache: Path) -> Path:
        """The network file to simulate: the shipped one, or the generated one, built
        once into ``cache`` (the same file for the same arguments: netgenerate's seed
        is one of them)."""
        if not self.generate:
            return self.path()
        out = cache / f"{self.name}.generated.net.xml"
        if out.exists():
            return out
        out.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(out) as tmp:
            raw = tmp.with_suffix(".raw.net.xml")
            tool = str(sumo_home() / "bin" / "netgenerate")
            run_tool([tool, *self.generate, "-o", str(raw)], out.with_suffix(".log"))
            _set_speeds(raw, dict(self.priority_speeds), tmp)
            raw.unlink()
        return out

    def file_name(self) -> str:
        """Where the network comes from, for a dataset's manifest."""
        if self.generate:
            return "netgenerate " + " ".join(self.generate)
        return f"sumo/tools/game/{self.relpath}"


def _set_speeds(src: Path, speeds: dict[int, float], out: Path) -> None:
    """Copy a network with the lanes of each edge of a priority in ``speeds`` given that
    speed; the junctions' internal lanes are rebuilt from them when the network is
    prepared (``traffic.prepare_network`` runs netconvert on it)."""
    tree = ET.parse(src)
    for edge in tree.getroot().iter("edge"):
        prio = edge.get("priority")
        if edge.get("function") == "internal" or prio is None or int(prio) not in speeds:
            continue
        for lane in edge.iter("lane"):
            lane.set("speed", f"{speeds[int(prio)]:.2f}")
    tree.write(out, encoding="UTF-8", xml_declaration=True)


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
                    "car": 1.5,
                    "truck": 15.0,
                    "bus": 30.0,
                    "motorcycle": 40.0,
                    "bicycle": 8.0,
                    "pedestrian": 2.0,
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
            Demand({"car": 0.6, "truck": 4.0, "bus": 60.0, "motorcycle": 30.0}, min_distance=500.0),
            map_id=2,
        ),
        RoadNetwork(
            "ingolstadt",
            "fkk_in/ingolstadt.net.xml.gz",
            "ingolstadt",
            "Ingolstadt, 0.4 x 0.3 km inner-city corridor with 18 signalised junctions",
            "Network file shipped with Eclipse SUMO (EPL-2.0), tools/game/fkk_in.",
            Demand(
                {
                    "car": 2.0,
                    "truck": 30.0,
                    "bus": 60.0,
                    "motorcycle": 60.0,
                    "bicycle": 12.0,
                    "pedestrian": 8.0,
                },
                fringe_factor=10.0,
                min_distance=150.0,
            ),
            map_id=4,
        ),
        RoadNetwork(
            "braunschweig",
            "bs3d/bs.net.xml",
            "braunschweig",
            "Braunschweig inner-city network (SUMO's bs3d example, built from plain XML)",
            "Network file shipped with Eclipse SUMO (EPL-2.0), tools/game/bs3d.",
            Demand(
                {
                    "car": 4.0,
                    "truck": 25.0,
                    "bus": 40.0,
                    "motorcycle": 40.0,
                    "bicycle": 8.0,
                    "pedestrian": 3.0,
                },
                min_distance=200.0,
            ),
            map_id=3,
        ),
        RoadNetwork(
            "braunschweig_fokr",
            "fokr_bs_demo/fokr_bs.net.xml.gz",
            "braunschweig",
            "Braunschweig, the DLR research intersection (five lanes per approach)",
            "Network file shipped with Eclipse SUMO (EPL-2.0), tools/game/fokr_bs_demo.",
            Demand(
                {
                    "car": 1.5,
                    "truck": 20.0,
                    "bus": 60.0,
                    "motorcycle": 60.0,
                    "bicycle": 15.0,
                    "pedestrian": 6.0,
                },
                fringe_factor=10.0,
                min_distance=150.0,
            ),
            map_id=5,
        ),
        RoadNetwork(
            "tempo30_quarter",
            "",
            "generated-quarter",
            "A generated 2 x 2 km quarter of 30 km/h residential streets and 50 km/h main "
            "roads, one lane each way, priority junctions (the main road goes through, no "
            "signals), blocks of 200-400 m: free-flowing traffic at urban speeds",
            "Generated by SUMO's netgenerate (Eclipse SUMO, EPL-2.0).",
            Demand(
                {
                    "car": 2.5,
                    "truck": 40.0,
                    "motorcycle": 40.0,
                    "bicycle": 10.0,
                    "pedestrian": 4.0,
                },
                min_distance=400.0,
            ),
            map_id=6,
            generate=(
                "--rand",
                "--rand.grid",
                "--rand.iterations=60",
                "--rand.min-distance=200",
                "--rand.max-distance=400",
                "--rand.min-angle=60",
                "--rand.connectivity=0.9",
                "--default.lanenumber=1",
                "--default.speed=8.33",
                "--random-priority",
                "--default.priority=3",
                "--default.junctions.type=priority",
                "--no-turnarounds.except-deadend",
                "--sidewalks.guess",
                "--crossings.guess",
                "--seed=7",
            ),
            priority_speeds=((3, 13.89),),
        ),
    )
}

# The test split's city is never seen in train/val: generalisation to a new city. Each
# network's share of its split: mostly urban junctions (AV2's cities are urban; its
# focal agents drive at 6 m/s in the median), some motorway.
SPLIT_NETWORKS: dict[str, dict[str, float]] = {
    "train": {"berlin_adlershof": 0.5, "ingolstadt": 0.3, "berlin_a10": 0.2},
    "val": {"berlin_adlershof": 0.5, "ingolstadt": 0.3, "berlin_a10": 0.2},
    "test": {"braunschweig": 0.7, "braunschweig_fokr": 0.3},
}
# The mixes ``simulate --mix`` makes: ``default`` is SPLIT_NETWORKS (what ``make data``
# makes); ``free_roads`` trains on a fifth of the generated quarter's free-flowing streets
# as well (val and test as the default's: the same scenes), the training split of the
# quality table's row free_roads. A steady car at 5-10 m/s with neither a junction nor
# another car ahead is nearly absent from the default training split
# (experiments/results/diagnosis.md); with the quarter it is not, but over three seeds
# the behaviour suite and val measured no better (experiments/results/quality.md).
MIXES: dict[str, dict[str, dict[str, float]]] = {
    "default": SPLIT_NETWORKS,
    "free_roads": {
        **SPLIT_NETWORKS,
        "train": {
            "berlin_adlershof": 0.4,
            "ingolstadt": 0.25,
            "berlin_a10": 0.15,
            "tempo30_quarter": 0.2,
        },
    },
}
SPLIT_SEED_BASE = {"train": 1000, "val": 2000, "test": 3000}
