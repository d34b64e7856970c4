"""One interface in front of the dataset formats: list a split's scenarios, read one
(tracks and map), and the format's time steps. Callers take ``--format av1|av2`` or let
``detect`` tell from the layout.

    fmt = formats.get("auto", path)        # or "av1" / "av2"
    for item in fmt.list(path): scen, lmap = fmt.read(item)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from hgcrn_jax.errors import InputError, MissingFileError
from hgcrn_jax.io import av1, av2
from hgcrn_jax.scenario import LaneMap, Scenario


@dataclass(frozen=True)
class DatasetFormat:
    name: str
    num_observed: int  # steps at 10 Hz
    num_future: int
    list: Callable[[Path], list[Path]]  # a split (or one scenario) -> its scenario items
    read: Callable[[Path], tuple[Scenario, LaneMap]]  # one item -> tracks and map


FORMATS: dict[str, DatasetFormat] = {
    "av2": DatasetFormat(
        "av2", av2.NUM_OBSERVED, 60, av2.list_scenario_dirs, av2.read_scenario_dir
    ),
    "av1": DatasetFormat(
        "av1",
        av1.NUM_OBSERVED,
        av1.NUM_STEPS - av1.NUM_OBSERVED,
        av1.list_sequences,
        av1.read_sequence_with_map,
    ),
}
CHOICES = ("auto", *FORMATS)


def detect(path: str | Path) -> DatasetFormat:
    """The format of a split or scenario at ``path`` from its layout: AV2 scenario folders
    (parquet + map JSON) or AV1 sequence CSVs (in ``data/`` or directly)."""
    p = Path(path)
    if not p.exists():
        raise MissingFileError(p, "does not exist")
    if p.is_file():
        if p.suffix == ".csv":
            return FORMATS["av1"]
        raise InputError(p, "not a dataset: an AV1 sequence is a .csv, an AV2 scenario a folder")
    if any(p.glob("scenario_*.parquet")) or any(p.glob("*/scenario_*.parquet")):
        return FORMATS["av2"]
    if any(p.glob("*.csv")) or any((p / "data").glob("*.csv")):
        return FORMATS["av1"]
    raise InputError(
        p,
        "no readable scenario: neither AV2 scenario folders nor AV1 sequence CSVs "
        "(in data/ or here) found",
    )


def for_steps(
    path: str | Path, num_observed: int, num_future: int, name: str = "auto", preset: str = ""
) -> DatasetFormat:
    """The format of the data at ``path`` (``name``, or told from the layout), refused
    (InputError) where its time steps are not the ones a model expects."""
    form = get(name, path)
    if (form.num_observed, form.num_future) != (num_observed, num_future):
        raise InputError(
            path,
            f"{form.name} data has {form.num_observed} observed and {form.num_future} future "
            f"steps, the {preset or 'configured'} graphs {num_observed} and {num_future}"
            + (f" (use --preset {form.name})" if preset else ""),
        )
    return form


def find_item(root: str | Path, scenario_id: str) -> Path | None:
    """The raw scenario ``scenario_id`` below a split folder ``root``, in either format
    (for figures of a preprocessed split); None where it is not there."""
    root = Path(root)
    csv = f"{scenario_id}.csv"
    for p in (root / scenario_id, root / "data" / csv, root / csv):
        if p.exists():
            return p
    return None


def list_any(path: str | Path) -> list[Path]:
    """The scenarios of a split (or one scenario) in whichever format it is."""
    return detect(path).list(Path(path))


def read_any(item: str | Path) -> tuple[Scenario, LaneMap]:
    """Read one raw scenario of either format (a folder: AV2; a .csv: AV1)."""
    item = Path(item)
    return FORMATS["av1" if item.suffix == ".csv" else "av2"].read(item)


def get(name: str, path: str | Path | None = None) -> DatasetFormat:
    """The format called ``name``, or with ``auto`` the one ``path`` is in."""
    if name == "auto":
        if path is None:
            raise ValueError("format 'auto' needs a path to look at")
        return detect(path)
    if name not in FORMATS:
        raise ValueError(f"unknown dataset format {name!r}; choose from {sorted(CHOICES)}")
    return FORMATS[name]
