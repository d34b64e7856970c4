"""The AV2 reader/writer on the real sample, round trips and bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from hgcrn_jax import errors
from hgcrn_jax.fsutil import atomic_path
from hgcrn_jax.io import av2

ARRAYS = ("positions", "headings", "velocities", "valid", "categories")


def test_real_sample_reads_exactly(av2_sample_dir):
    scen, lmap = av2.read_scenario_dir(av2_sample_dir)
    assert scen.num_tracks == 58
    assert scen.num_steps == 110
    assert scen.num_observed == 50
    assert scen.focal_track_id == "138951"
    assert scen.city == "austin"
    assert len(lmap.lane_segments) == 71
    assert scen.track_ids[scen.av_index] == "AV"
    assert scen.categories[scen.focal_index] == 3
    # masked, not interpolated: fragments have missing steps holding zeros
    assert (~scen.valid).any()
    assert np.all(scen.positions[~scen.valid] == 0)


def test_round_trip_is_lossless(av2_sample_dir, tmp_path):
    scen, lmap = av2.read_scenario_dir(av2_sample_dir)
    out = av2.write_scenario_dir(scen, lmap, tmp_path)
    scen2, lmap2 = av2.read_scenario_dir(out)
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(scen, name), getattr(scen2, name), err_msg=name)
    assert scen.track_ids == scen2.track_ids and scen.object_types == scen2.object_types
    assert (scen.start_timestamp_ns, scen.map_id, scen.slice_id) == (
        scen2.start_timestamp_ns,
        scen2.map_id,
        scen2.slice_id,
    )
    # the parquet carries the same columns, dtypes and rows as the original
    orig = pd.read_parquet(next(av2_sample_dir.glob("*.parquet")))
    ours = pd.read_parquet(next(out.glob("*.parquet")))
    key = ["track_id", "timestep"]
    pd.testing.assert_frame_equal(
        orig.sort_values(key).reset_index(drop=True), ours.sort_values(key).reset_index(drop=True)
    )
    # the map JSON is the same document
    assert json.loads(next(av2_sample_dir.glob("*.json")).read_text()) == json.loads(
        next(out.glob("*.json")).read_text()
    )


def test_missing_centerline_is_computed_from_boundaries(av2_sample_dir, tmp_path):
    scen_dir = tmp_path / "s"
    scen_dir.mkdir()
    shutil.copy(next(av2_sample_dir.glob("*.parquet")), scen_dir)  # into tmp, not the repo
    raw = json.loads(next(av2_sample_dir.glob("*.json")).read_text())
    truth = {
        k: np.array([[p["x"], p["y"]] for p in v["centerline"]])
        for k, v in raw["lane_segments"].items()
    }
    for v in raw["lane_segments"].values():
        del v["centerline"]
    (scen_dir / "log_map_archive_x.json").write_text(json.dumps(raw))
    _, lmap = av2.read_scenario_dir(scen_dir)
    for key, seg in lmap.lane_segments.items():
        assert seg.centerline.shape == (av2.CENTERLINE_POINTS, 3)
        ref = truth[str(key)]
        d = np.linalg.norm(seg.centerline[:, None, :2] - ref[None], axis=2).min(1)
        assert d.max() < 1.0, f"lane {key}: computed centerline {d.max():.2f} m off"


@pytest.fixture
def sample_copy(av2_sample_dir, tmp_path) -> Path:
    d = tmp_path / "scen"
    shutil.copytree(av2_sample_dir, d)
    return d


def _edit_parquet(d: Path, fn) -> Path:
    p = next(d.glob("*.parquet"))
    df = fn(pd.read_parquet(p))
    df.to_parquet(p)
    return p


def test_missing_parquet(sample_copy):
    next(sample_copy.glob("*.parquet")).unlink()
    with pytest.raises(errors.MissingFileError, match="parquet is missing"):
        av2.read_scenario_dir(sample_copy)


def test_missing_map(sample_copy):
    next(sample_copy.glob("*.json")).unlink()
    with pytest.raises(errors.MissingFileError, match="map JSON is missing"):
        av2.read_scenario_dir(sample_copy)


def test_corrupt_parquet(sample_copy):
    p = next(sample_copy.glob("*.parquet"))
    p.write_bytes(p.read_bytes()[:500])
    with pytest.raises(errors.CorruptFileError) as info:
        av2.read_scenario_dir(sample_copy)
    assert p.name in str(info.value)


def test_corrupt_map(sample_copy):
    p = next(sample_copy.glob("*.json"))
    p.write_text(p.read_text()[:1000])
    with pytest.raises(errors.CorruptFileError) as info:
        av2.read_scenario_dir(sample_copy)
    assert p.name in str(info.value)


def test_a_map_nested_too_deep_is_a_corrupt_file(sample_copy):
    """JSON nested 100,000 deep exhausts the parser's recursion: one line naming the
    file, not a RecursionError."""
    p = next(sample_copy.glob("*.json"))
    p.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(errors.CorruptFileError, match="nested too deep") as info:
        av2.read_scenario_dir(sample_copy)
    assert p.name in str(info.value) and "\n" not in str(info.value)


def test_missing_focal_track(sample_copy):
    def drop_focal(df):
        return df[df.track_id != "138951"]

    p = _edit_parquet(sample_copy, drop_focal)
    with pytest.raises(errors.MissingFocalTrackError, match="focal track 138951") as info:
        av2.read_scenario_dir(sample_copy)
    assert p.name in str(info.value)


def test_nan_positions(sample_copy):
    def nan(df):
        df.loc[df.index[:3], "position_x"] = np.nan
        return df

    p = _edit_parquet(sample_copy, nan)
    with pytest.raises(errors.InvalidValuesError, match="non-finite position") as info:
        av2.read_scenario_dir(sample_copy)
    assert p.name in str(info.value)


def test_float_timesteps_are_rounded_only_near_an_integer(sample_copy, av2_sample_dir):
    want = av2.read_scenario(next(av2_sample_dir.glob("*.parquet")))

    def noisy(df):  # float timesteps a hair off their integers: the same scenario
        df["timestep"] = df["timestep"].astype(float) + np.where(df.index % 2, 1e-9, -1e-9)
        return df

    _edit_parquet(sample_copy, noisy)
    got, _ = av2.read_scenario_dir(sample_copy)
    np.testing.assert_array_equal(got.valid, want.valid)
    np.testing.assert_array_equal(got.positions, want.positions)

    def fractional(df):  # 10.5 was truncated to 10
        df.loc[df.index[5], "timestep"] = 10.5
        return df

    p = _edit_parquet(sample_copy, fractional)
    with pytest.raises(errors.InvalidValuesError, match=r"timestep 10.5 is not a whole step \(1 "):
        av2.read_scenario_dir(sample_copy)
    p = _edit_parquet(sample_copy, lambda df: df.assign(timestep=df["timestep"] + 0.25))
    with pytest.raises(errors.InvalidValuesError, match=r"\(\d{3,} such rows\)") as info:
        av2.read_scenario_dir(sample_copy)
    assert p.name in str(info.value)


def test_unknown_object_type(sample_copy):
    def hovercraft(df):
        df.loc[df.track_id == "138951", "object_type"] = "hovercraft"
        return df

    _edit_parquet(sample_copy, hovercraft)
    with pytest.raises(errors.UnknownObjectTypeError, match="hovercraft"):
        av2.read_scenario_dir(sample_copy)


def test_split_iteration_skips_bad_and_goes_on(av2_sample_dir, tmp_path):
    good = tmp_path / "good"
    bad = tmp_path / "bad"
    shutil.copytree(av2_sample_dir, good)
    shutil.copytree(av2_sample_dir, bad)
    next(bad.glob("*.json")).unlink()
    got = list(av2.iter_split(tmp_path))
    assert [d.name for d, _, _ in got] == ["bad", "good"]
    assert isinstance(got[0][1], errors.MissingFileError)
    assert got[1][1].num_tracks == 58


@pytest.mark.parametrize(
    "column, value",
    [("num_timestamps", None), ("position_x", "north")],
)
def test_unreadable_values_are_an_input_error_naming_the_file(sample_copy, column, value):
    def spoil(df):
        df[column] = df[column].astype(object if value is None else str)
        df.loc[df.index[:2], column] = value
        return df

    p = _edit_parquet(sample_copy, spoil)
    with pytest.raises(errors.InvalidValuesError, match="unreadable values") as info:
        av2.read_scenario_dir(sample_copy)
    assert p.name in str(info.value) and "\n" not in str(info.value)


def test_split_iteration_goes_on_after_every_kind_of_bad_scenario(av2_sample_dir, tmp_path):
    """Each InputError of one scenario (here an unknown object type and a missing focal
    track) is yielded for that scenario, and the scenarios after it are still read."""
    for name in ("a_hovercraft", "b_no_focal", "c_good"):
        shutil.copytree(av2_sample_dir, tmp_path / name)

    def hovercraft(df):
        df.loc[df.track_id == "138951", "object_type"] = "hovercraft"
        return df

    _edit_parquet(tmp_path / "a_hovercraft", hovercraft)
    _edit_parquet(tmp_path / "b_no_focal", lambda df: df[df.track_id != "138951"])
    got = list(av2.iter_split(tmp_path))
    assert [d.name for d, _, _ in got] == ["a_hovercraft", "b_no_focal", "c_good"]
    assert isinstance(got[0][1], errors.UnknownObjectTypeError)
    assert isinstance(got[1][1], errors.MissingFocalTrackError)
    assert got[2][1].num_tracks == 58


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "x.bin"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []
