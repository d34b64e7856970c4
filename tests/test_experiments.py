"""The experiment runners at toy size: a quick sweep writes its table, plot and JSON."""

from __future__ import annotations

import json
import re
from dataclasses import replace

import numpy as np
import pytest

from experiments.run import kept_result, paired, per_seed
from experiments.run import main as run_main
from experiments.sweeps import SWEEPS


def test_every_sweep_variant_is_a_valid_configuration():
    from experiments.run import variant_config
    from hgcrn_jax.model import registry

    for sweep in SWEEPS.values():
        assert sweep.reference in {v.name for v in sweep.variants}
        for v in sweep.variants:
            registry.check(variant_config(v, 0, quick=False))


def test_the_quality_tables_default_row_is_what_make_train_trains():
    """The row the quality table calls the default recipe is the tiny preset as shipped:
    changing a default without the table (or the table without the default) fails here."""
    from data_prep.sim.catalog import MIXES
    from experiments.quality import DATA_ROWS, DEFAULT_ROW, ROWS, STANDARD_ROW, STEPS
    from hgcrn_jax.config import override
    from hgcrn_jax.configs import preset

    base, extra, _ = ROWS[DEFAULT_ROW]
    assert override(preset(base), extra) == preset("tiny")
    # and every other row differs from it in something: its configuration, or (a row of
    # the same recipe) the simulator's mix it trains on
    for name, (b, e, _) in ROWS.items():
        if name != DEFAULT_ROW and name not in DATA_ROWS:
            assert override(preset(b), e) != preset("tiny"), name
    after = {step[0]: step[3] for step in STEPS if len(step) == 4}
    for name, mix in DATA_ROWS.items():
        assert ROWS[name][:2] == ROWS[after[name]][:2] and mix in MIXES and mix != "default"
    # the standard row is what `make standard` trains (--preset standard, no overrides):
    # the row its description names (the shipped model's recipe), only larger
    base, extra, text = ROWS[STANDARD_ROW]
    assert (base, extra) == ("standard", [])
    standard = preset("standard")
    small = override(preset(ROWS[text.split()[0]][0]), ROWS[text.split()[0]][1])
    assert standard.graph == small.graph
    assert (
        replace(
            standard.model, hidden=small.model.hidden, num_gcm_layers=small.model.num_gcm_layers
        )
        == small.model
    )
    said = re.search(r"d=(\d+), (\d+) GCM layers, (\d+) epochs, lr ([0-9.e-]+)", text)
    assert said, text
    m, t = standard.model, standard.train
    assert [int(v) for v in said.groups()[:3]] == [m.hidden, m.num_gcm_layers, t.epochs]
    assert float(said.group(4)) == t.lr


def test_the_quality_docstrings_60m_command_sets_the_60m_crop():
    """The 60 m rows' data is rebuilt by the command in quality.py's docstring: its
    PREP_ARGS are the overrides those rows train with (``tiny.LANE_60``), not a copy that
    drifts from them."""
    import experiments.quality as quality
    from hgcrn_jax.configs.tiny import LANE_60

    args = re.search(r'PROC=data/processed_60 PREP_ARGS="([^"]*)"', quality.__doc__, re.S)
    assert args, "quality.py's docstring lost its 60 m preprocess command"
    words = args.group(1).replace("\\", " ").split()
    assert words[::2] == ["--set"] * len(LANE_60)
    assert tuple(words[1::2]) == LANE_60


def test_the_quick_modeling_sweep_writes_its_table(tiny_processed, tmp_path, monkeypatch):
    """Two of the sweep's variants (the one with both switches, homogeneous and static,
    and the reference; each switch's model is tested in test_model), trained at toy size."""
    from experiments import sweeps

    first, *_, reference = sweeps.MODELING.variants
    small = replace(sweeps.MODELING, variants=(first, reference))
    monkeypatch.setitem(sweeps.SWEEPS, "modeling", small)
    out, runs = tmp_path / "results", tmp_path / "runs"
    argv = ["modeling", "--quick", "--seeds", "0", "--data", str(tiny_processed)]
    # in this process (--jobs 2's worker processes: the harness test)
    assert run_main([*argv, "--runs", str(runs), "--out", str(out)]) == 0
    md = (out / "modeling-quick.md").read_text()
    for name in ("HomoGCN-static", "HeteroGCN"):
        assert f"| {name} | 1 |" in md
    assert "Δ minFDE@6 vs HeteroGCN" in md and "constant velocity" in md
    res = json.loads((out / "modeling-quick.json").read_text())
    assert len(res["results"]["HomoGCN-static"]) == 1
    assert (out / "modeling-quick.png").stat().st_size > 10_000
    # toy-size runs keep a folder of their own: a full sweep never mistakes them for its own
    assert (runs / "modeling-quick").is_dir() and not (runs / "modeling").exists()
    # a rerun finds every run finished and trains nothing
    stamps = {p: p.stat().st_mtime_ns for p in runs.rglob("sweep_result.json")}
    assert run_main([*argv, "--runs", str(runs), "--out", str(out)]) == 0
    assert stamps == {p: p.stat().st_mtime_ns for p in runs.rglob("sweep_result.json")}
    # a checkout without the run directories rebuilds the same table from the kept
    # results, training nothing
    store = json.loads((out / "modeling-quick-runs.json").read_text())
    assert sorted(store) == ["HeteroGCN-s0", "HomoGCN-static-s0"]
    elsewhere = tmp_path / "other-runs"
    assert run_main([*argv, "--runs", str(elsewhere), "--out", str(out)]) == 0
    assert (out / "modeling-quick.md").read_text() == md
    assert not elsewhere.exists()
    # a kept result of another configuration is not this variant's: it would be trained
    job = ("modeling", "HomoGCN-static", 0, True, tiny_processed, elsewhere)
    assert kept_result(store, job) is store["HomoGCN-static-s0"]
    store["HomoGCN-static-s0"]["config"]["model"]["hidden"] += 8
    assert kept_result(store, job) is None
    del store["HomoGCN-static-s0"]["config"]
    assert kept_result(store, job) is None
    # --report rewrites the outputs from finished runs alone, training nothing: a result
    # missing from the store comes from its run folder, or is left out without one
    kept = json.loads((out / "modeling-quick-runs.json").read_text())
    del kept["HeteroGCN-s0"]
    (out / "modeling-quick-runs.json").write_text(json.dumps(kept))
    assert run_main([*argv, "--runs", str(elsewhere), "--out", str(out), "--report"]) == 0
    short = (out / "modeling-quick.md").read_text()
    assert "| HomoGCN-static | 1 |" in short and "| HeteroGCN | 1 |" not in short
    assert not elsewhere.exists()
    assert run_main([*argv, "--runs", str(runs), "--out", str(out), "--report"]) == 0
    assert (out / "modeling-quick.md").read_text() == md
    assert stamps == {p: p.stat().st_mtime_ns for p in runs.rglob("sweep_result.json")}
    # at toy size (one operator) the components sweep's GCM-1 is HeteroGCN's
    # configuration: its run is reused, named as such, and no other variant takes it
    comp = ["components", "--quick", "--seeds", "0", "--data", str(tiny_processed)]
    assert run_main([*comp, "--runs", str(runs), "--out", str(out), "--report"]) == 0
    cmd = (out / "components-quick.md").read_text()
    assert "| GCM-1 | 1 |" in cmd and "| GCM-2 | 1 |" not in cmd
    assert "GCM-1 seed 0: modeling/HeteroGCN-s0" in cmd
    kept = json.loads((out / "components-quick-runs.json").read_text())
    assert list(kept) == ["GCM-1-s0"] and kept["GCM-1-s0"]["variant"] == "GCM-1"
    assert kept["GCM-1-s0"]["val"] == store["HeteroGCN-s0"]["val"]
    assert not (runs / "components-quick").exists()


def test_paired_differences_pool_the_seeds_and_per_seed_keeps_them_apart():
    def run(seed, errors, ids=("a", "b", "c")):
        return {"seed": seed, "val": {"scenes": {"ids": list(ids), "minFDE@6": list(errors)}}}

    ref = [run(0, [1.0, 2.0, 3.0]), run(1, [2.0, 2.0, 2.0]), run(2, [5.0, 5.0, 5.0])]
    # seed 0 better by 0.5 on every scene, seed 1 worse by 1.0, seed 2 absent; scene "d"
    # of seed 1 has no partner in the reference and is left out
    var = [run(0, [0.5, 1.5, 2.5]), run(1, [3.0, 3.0, 3.0, 9.0], ("a", "b", "c", "d"))]
    d, p, n = paired(var, ref, "val", "minFDE@6")
    assert n == 6 and d == pytest.approx(0.25) and 0 < p < 1
    assert per_seed(var, ref, "val", "minFDE@6") == pytest.approx({0: -0.5, 1: 1.0})


def test_the_e1_depth_report_reads_a_real_scene(av2_sample_dir, tmp_path):
    from experiments.e1_depth import main as e1_main
    from experiments.e1_depth import snapshot_speeds
    from hgcrn_jax.configs import PRESETS

    v = snapshot_speeds([av2_sample_dir])
    assert len(v) > 50 and (v >= 0).all() and v.max() < 40.0  # m/s of real city traffic
    out = tmp_path / "e1.md"
    assert e1_main(["--data", str(av2_sample_dir.parent), "--out", str(out)]) == 0
    md = out.read_text()
    for name, cfg in PRESETS.items():
        assert f"| {name} | {cfg.graph.max_depth} |" in md


def test_the_e1_depth_report_places_true_endpoints_and_keeps_hand_written_notes(
    av2_sample_dir, tiny_processed, tmp_path
):
    """A piece of any lane is never farther than the nearest reachable node (the nodes
    are midpoints of the scene's pieces); a section written by hand after the report
    survives a rewrite, the report's own sections are not doubled."""
    from conftest import SMALL

    from experiments.e1_depth import endpoint_reach
    from experiments.e1_depth import main as e1_main
    from hgcrn_jax.shards import load_split

    r = endpoint_reach(load_split(tiny_processed / "train", SMALL.graph, SMALL.graph_hash()), 60.0)
    assert len(r["any"]) > 10 and np.all(r["any"] <= r["reachable"] + 1e-4)
    out = tmp_path / "e1.md"
    out.write_text("old report\n\n## Notes by hand\n\nkeep me\n")
    argv = ["--data", str(av2_sample_dir.parent), "--out", str(out)]
    argv += ["--processed", str(tiny_processed / "train")]
    for _ in range(2):
        assert e1_main(argv) == 0
    md = out.read_text()
    assert "old report" not in md and md.count("## Notes by hand\n\nkeep me") == 1
    assert md.count("## Where the true endpoints lie") == 1 and "| focal |" in md


def test_the_figure_grid_tiles_eval_figures(trained_run, av2_sample_dir, tmp_path):
    import matplotlib.pyplot as plt

    from experiments.figure_grid import main as grid_main

    out = tmp_path / "grid.png"
    argv = ["--checkpoint", str(trained_run), "--data", str(av2_sample_dir), "--out", str(out)]
    assert grid_main([*argv, "--count", "2", "--cols", "2", "--top-mode", "probability"]) == 0
    img = plt.imread(out)
    assert img.shape[1] == 800 and img.shape[0] >= 400  # two 400-pixel tiles side by side


def _xla_flag_benchmark(av2_sample_dir, tmp_path):
    """The two sides differ in XLA_FLAGS only: the baseline compiles YNNPACK fusions, the
    other none; both take the same steps, so their losses and forecasts agree to rounding."""
    from experiments.bench_xla_flags import main as xla_main
    from hgcrn_jax.hostenv import YNN_FLAG

    out = tmp_path / "xla"
    argv = ["--presets", "tiny", "--data", str(av2_sample_dir.parent), "--batch", "1"]
    argv += ["--set", "model.hidden=16", "--set", "model.num_gcm_layers=1"]
    assert xla_main([*argv, "--alternations", "2", "--reps", "1", "--out", str(out)]) == 0
    (row,) = json.loads(out.with_suffix(".json").read_text())["rows"]
    # only the YNNPACK flag differs between the sides
    base, cand = row["xla_flags"]["ynn"] or "", row["xla_flags"]["no-ynn"]
    assert "ynn_fusion_type" not in base and cand == f"{base} {YNN_FLAG}".strip()
    assert row["ynn_fusions"]["no-ynn"] is False
    for mode in ("train", "infer"):
        assert len(row["modes"][mode]["no-ynn s"]) == len(row["modes"][mode]["ynn s"]) == 2
    assert len(row["losses"]) == 2 and row["max_loss_rel_diff"] < 1e-4
    assert row["max_output_diff"] and max(row["max_output_diff"].values()) < 0.05  # metres
    assert "| tiny |" in out.with_suffix(".md").read_text()


def test_the_ab_benchmarks_time_both_sides_in_turns_and_clean_up(av2_sample_dir, tmp_path):
    """bench_model --against (two checkouts), then bench_xla_flags (two XLA settings) on
    the same setup, whose fusions-off side finds its programs in the session's cache."""
    import subprocess

    import numpy as np
    import pytest

    from experiments.ab import ROOT, compare

    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout: there is no other revision to compare against")
    head = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    sets = ("model.hidden=16", "model.num_gcm_layers=1")
    res = compare("HEAD", "tiny", av2_sample_dir.parent, 1, alternations=2, reps=1, sets=sets)
    assert res["commit"] == head
    for mode in ("train", "infer"):
        m = res["modes"][mode]
        assert len(m["this s"]) == len(m["rev s"]) == 2
        assert np.isfinite(m["ratio mean"]) and 0.1 < m["ratio mean"] < 10
    listed = subprocess.run(
        ["git", "-C", str(ROOT), "worktree", "list"], capture_output=True, text=True
    ).stdout
    assert "hgcrn-ab-" not in listed  # the temporary worktree is gone
    with pytest.raises(SystemExit, match="not a git revision"):
        compare("no-such-rev", "tiny", av2_sample_dir.parent, 1, sets=sets)
    _xla_flag_benchmark(av2_sample_dir, tmp_path)


def test_the_error_breakdown_splits_the_best_mode_error_along_and_across_the_heading():
    """Two hand-made focal agents at the origin heading +x: one ends 10 m to the side
    (a turn), its best mode 5 m short along the heading; one ends straight ahead, its
    best mode 2 m short and 1 m aside."""
    from experiments.error_breakdown import breakdown

    S, P, A, F = 2, 2, 1, 3
    state = np.zeros((S, P, A, 6), np.float32)
    state[..., 4] = 1.0  # heading +x
    target = np.zeros((S, A, F, 2), np.float32)
    target[0, 0, -1], target[1, 0, -1] = (30.0, 10.0), (40.0, 0.0)
    data = {
        "agent_valid": np.ones((S, P, A), bool),
        "target_valid": np.ones((S, A, F), bool),
        "target": target,
        "agent_state": state,
    }
    ends = np.array([[[25.0, 10.0], [30.0, -20.0]], [[38.0, 1.0], [0.0, 0.0]]])  # (S, K, 2)
    g = breakdown(ends, data, turn_offset=5.0)
    assert g["turns"]["count"] == 1 and g["straight"]["count"] == 1
    assert g["turns"]["along"] == pytest.approx(5.0) and g["turns"]["cross"] == pytest.approx(0.0)
    assert g["straight"]["along"] == pytest.approx(2.0)
    assert g["straight"]["cross"] == pytest.approx(1.0)
    assert g["all"]["minFDE"] == pytest.approx((5.0 + np.hypot(2.0, 1.0)) / 2)
    assert g["turns"]["share"] + g["straight"]["share"] == pytest.approx(1.0)


def test_the_error_breakdown_reports_a_trained_run(trained_run, tiny_processed, tmp_path):
    from experiments.error_breakdown import main as breakdown_main

    out = tmp_path / "breakdown.md"
    argv = ["--checkpoint", str(trained_run), "--data", str(tiny_processed / "val")]
    assert breakdown_main([*argv, "--out", str(out)]) == 0
    md = out.read_text()
    assert f"--run-dir {trained_run}" in md and f"| {trained_run} | turns |" in md


def test_the_temperature_fit_report_scores_both_fits(trained_run, tiny_processed, tmp_path):
    from experiments.temperature_fit import main as fit_main

    out = tmp_path / "t.md"
    argv = ["--models", str(trained_run), "--data", str(tiny_processed), "--report", "val"]
    assert fit_main([*argv, "--out", str(out)]) == 0
    rows = [r for r in out.read_text().splitlines() if r.startswith(f"| {trained_run} |")]
    assert [r.split(" | ")[1] for r in rows] == [
        "plain softmax (training)",
        "ranked (platoon)",  # the tiny preset's model.top_mode
    ]
    for r in rows:
        temp, *metrics = (float(c) for c in r.strip(" |").split(" | ")[2:])
        assert 0.02 <= temp <= 50.0 and len(metrics) == 4 and all(v >= 0 for v in metrics)


def test_the_top_mode_fit_report_is_what_eval_gives_after_and_t_top_t_before(
    trained_run, tiny_processed, tmp_path
):
    """Its "after" column refits T_top as training did, so it equals eval's numbers with
    the run's calibration; its "before" column equals eval's with T_top = T."""
    from experiments.top_mode_fit import main as fit_main
    from hgcrn_jax.anchor import anchor_for
    from hgcrn_jax.prediction import predict_split, probabilities
    from hgcrn_jax.runs import load_model
    from hgcrn_jax.scoring import evaluate, load_data, score

    out = tmp_path / "top"
    argv = ["--models", str(trained_run), "--data", str(tiny_processed), "--report", "val"]
    assert fit_main([*argv, "--out", str(out)]) == 0
    (row,) = json.loads(out.with_suffix(".json").read_text())
    cal = json.loads((trained_run / "calibration.json").read_text())
    assert row["top_mode_temperature"] == cal["top_mode_temperature"]
    after = row["val"]["after"]["model/focal"]
    live = evaluate(trained_run, tiny_processed / "val", log=lambda _: None)["metrics"]
    np.testing.assert_equal(after, live["model/focal"])  # NaN where nothing is judged
    m = load_model(trained_run)
    data = load_data(tiny_processed / "val", m.cfg)[0]
    traj, sc = predict_split(m.predict, m.params, data, m.budgets)
    anchor = anchor_for(m.cfg.model.top_mode, data, traj.shape[-2])
    plain = probabilities(traj, sc, m.temperature, m.cfg.model.top_mode, anchor=anchor)
    np.testing.assert_equal(row["val"]["before"], score(data, traj, plain, m.cfg.graph.lane_radius))
    plain = evaluate(trained_run, tiny_processed / "val", log=lambda _: None, plain_risk=True)
    np.testing.assert_equal(row["val"]["before"]["model/focal"], plain["metrics"]["model/focal"])
    md = out.with_suffix(".md").read_text()
    assert f"| {trained_run} |" in md and "| val |" in md


def test_the_lane_candidate_ranks_of_hand_made_agents():
    """On the straight road: an agent that keeps its speed ends next to the lane node
    nearest its constant-velocity endpoint (rank 1); one that stops halfway needs more of
    the nodes nearest that endpoint; one whose endpoint is far from every lane has none."""
    from scenes import moving_agents, scenario, straight_road

    from experiments.lane_candidates import scene_ranks
    from hgcrn_jax.configs import preset
    from hgcrn_jax.graph.build import build_graph

    cfg = preset("tiny").graph
    pos = moving_agents([[-50, 0], [-50, 0], [-50, 0]], [5.0, 5.0, 5.0])  # now at x -25.5
    t = np.arange(1, pos.shape[1] - 49) * 0.1
    pos[1, 50:, 0] = pos[1, 49, 0] + 5.0 * t - 5.0 / 12.0 * t**2  # brakes to a stop at -10.5
    pos[2, 50:, 1] = np.linspace(0, 40, len(t))  # drives off the road to the north
    a, _ = build_graph(scenario(pos), straight_road(), cfg)
    a["agent_scored"][:] = a["agent_mask"]
    ranks = scene_ranks(a, cfg.horizon_s, focal_only=False, by="endpoint")
    assert ranks[0] == 1 and ranks[2] == 0, ranks
    n_lanes = int(a["lane_mask"].sum())
    assert 1 < ranks[1] <= n_lanes, ranks
    assert scene_ranks(a, cfg.horizon_s, focal_only=True, by="endpoint") == ranks[:1]


def test_the_lane_candidates_report_reads_a_real_scene(av2_sample_dir, tmp_path):
    from experiments.lane_candidates import COUNTS, main

    out = tmp_path / "lc.md"
    assert main(["--data", str(av2_sample_dir.parent), "--out", str(out)]) == 0
    rows = [r for r in out.read_text().splitlines() if r.startswith("| av2 | embedded")]
    assert len(rows) == 4  # focal and scored agents, two orderings
    for r in rows:
        cells = r.strip("|").split("|")
        assert len(cells) == 5 + len(COUNTS)
        shares = [float(c) for c in cells[4 : 4 + len(COUNTS)]]
        assert shares == sorted(shares) and all(0 <= x <= 1 for x in shares)


def test_the_quick_ensemble_sweep_reports_its_gain_and_reuses_a_kept_member(
    tiny_processed, tmp_path, monkeypatch
):
    """Two members (one with other graph settings: its own preprocessed data), every
    clustering, the paired gain over the best member; then member-1 found as another
    sweep's run of its recipe gives the same table, training nothing."""
    from experiments import sweeps

    small = sweeps.Sweep(
        "ensemble",
        "Self-ensemble (two members)",
        (sweeps.ENSEMBLE.variants[0], sweeps.ENSEMBLE.variants[4]),  # default, k = 5
        reference="member-1",
    )
    monkeypatch.setitem(sweeps.SWEEPS, "ensemble", small)
    out, runs = tmp_path / "results", tmp_path / "runs"
    argv = ["ensemble", "--quick", "--data", str(tiny_processed), "--runs", str(runs)]
    assert run_main([*argv, "--out", str(out)]) == 0
    md = (out / "ensemble-quick.md").read_text()
    assert "### self-ensemble of 2 members" in md
    for way in ("endpoints, probability", "endpoints, none", "trajectories, none"):
        assert f"| k-means on {way} |" in md
    assert "Δ minFDE@1 vs best (p)" in md and "the 2 members, mean ± sd" in md
    assert len(list((runs / "ensemble-quick").glob("data-*"))) == 1  # member-5's graphs
    ens = json.loads((out / "ensemble-quick.json").read_text())["ensemble"]
    assert ens["chosen_on"] == "val" and ens["best_member"] in ("member-1", "member-5")
    val = ens["ways"]["endpoints, none"]["val"]
    n = val["metrics"]["model/focal"]["count"]
    assert val["gain_over_best_member"]["minFDE@6"]["scenes"] == n
    # member-1 is the default recipe: kept as another sweep's run (with its folder), it is
    # taken from there
    store = json.loads((out / "ensemble-quick-runs.json").read_text())
    moved = runs / "modeling-quick" / "HeteroGCN-s0"
    moved.parent.mkdir()
    (runs / "ensemble-quick" / "member-1-s0").rename(moved)
    r = store.pop("member-1-s0")
    (out / "modeling-quick-runs.json").write_text(json.dumps({"HeteroGCN-s0": r}))
    (out / "ensemble-quick-runs.json").write_text(json.dumps(store))
    stamps = {p: p.stat().st_mtime_ns for p in runs.rglob("sweep_result.json")}
    assert run_main([*argv, "--out", str(out)]) == 0
    again = (out / "ensemble-quick.md").read_text()
    assert "member-1 seed 0: modeling/HeteroGCN-s0" in again
    assert again.split("### self-ensemble")[1] == md.split("### self-ensemble")[1]
    assert not (runs / "ensemble-quick" / "member-1-s0").exists()
    assert stamps == {p: p.stat().st_mtime_ns for p in runs.rglob("sweep_result.json")}


def test_train_determinism_compares_logs_and_parameters(trained_run, tmp_path):
    """Two copies of one run are identical; one changed parameter or log row is found."""
    import shutil

    from experiments.train_determinism import compare_runs
    from hgcrn_jax.package import package
    from hgcrn_jax.runs import LOG_FILE, PARAMS_FILE, read_params

    a, b = tmp_path / "a", tmp_path / "b"
    for run in (a, b):
        shutil.copytree(trained_run, run)
        package(run, run / "m")
    same = compare_runs(a, b)
    assert same["identical"] and same["params_max_abs_diff"] == 0.0
    assert same["first_differing_epoch"] is None and same["data"][0] == same["data"][1]
    params = read_params(b / "m" / PARAMS_FILE)
    name = sorted(params)[0]
    params[name] = params[name] + np.float32(1e-3)
    np.savez(b / "m" / PARAMS_FILE, **params)
    rows = (b / LOG_FILE).read_text().splitlines()
    rows[-1] = json.dumps({**json.loads(rows[-1]), "train_loss": -1.0})
    (b / LOG_FILE).write_text("\n".join(rows) + "\n")
    differ = compare_runs(a, b)
    assert not differ["identical"] and differ["params_differing"] == [name]
    assert differ["params_max_abs_diff"] == pytest.approx(1e-3, rel=1e-2)
    assert differ["first_differing_epoch"] == len(rows) - 1


def test_the_behaviour_table_has_a_row_per_case_check_and_model(tmp_path, capsys):
    from experiments.behaviour import REFERENCE
    from experiments.behaviour import main as behaviour_main
    from hgcrn_jax.behaviour import suite

    out = tmp_path / "behaviour"
    assert behaviour_main(["--no-shipped", "--runs", "--out", str(out)]) == 0
    res = json.loads(out.with_suffix(".json").read_text())
    checks = [(c.name, ch.name) for c in suite() for ch in c.checks]
    assert [(r["case"], r["check"]) for r in res["rows"]] == checks
    assert res["models"] == [REFERENCE] and all(r["model"] == REFERENCE for r in res["rows"])
    md = out.with_suffix(".md").read_text()
    assert "| braking_12_2 | top mode stop point | constant velocity (reference) |" in md
    assert "**FAIL**" in md and "| pass |" in md
    # --keep: the rows of a model not measured now stay, beside those measured again
    old = json.loads(out.with_suffix(".json").read_text())
    gone = [{**r, "model": "runs/before-s0"} for r in old["rows"]]
    old["rows"] += gone
    out.with_suffix(".json").write_text(json.dumps(old))
    assert behaviour_main(["--no-shipped", "--runs", "--out", str(out), "--keep"]) == 0
    res = json.loads(out.with_suffix(".json").read_text())
    assert res["models"] == [REFERENCE, "runs/before-s0"] and len(res["rows"]) == 2 * len(checks)
    md = out.with_suffix(".md").read_text()
    assert "kept from the table before (`kept`" in md and " --keep`" in md
    score = f"{sum(r['passed'] for r in gone)} / {len(gone)}"
    assert f"| runs/before-s0 | {score} |" in md and md.count("| kept |") == 1
    assert f"| {REFERENCE} | {score} |" in md and md.count("| now |") == 1
    assert behaviour_main(["--no-shipped", "--runs", "--out", str(out)]) == 0  # not kept
    assert json.loads(out.with_suffix(".json").read_text())["models"] == [REFERENCE]
    assert "kept from the table before" not in out.with_suffix(".md").read_text()
    # a run folder that is not there: one line, exit 2
    missing = tmp_path / "nope"
    assert behaviour_main(["--no-shipped", "--runs", str(missing), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and str(missing) in err[0]


def test_the_diagnosis_classes_and_junctions_follow_their_definitions():
    from experiments.diagnosis import (
        JUNCTION_M,
        classify,
        final_speed,
        near_junction,
        summarise,
        tables,
    )

    t_hist, t_fut = np.arange(-49, 1) * 0.1, np.arange(1, 61) * 0.1

    def straight(v0, a, t):  # from speed v0 at t = 0 with acceleration a, never reversing
        v = np.maximum(v0 + a * t, 0.0)
        s = np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2 * 0.1)])
        return np.stack([s - s[np.argmin(np.abs(t))], np.zeros_like(s)], -1)

    hist = lambda v: straight(v, 0.0, t_hist)  # noqa: E731
    turn = np.stack([10 * np.sin(t_fut / 3), 10 * (1 - np.cos(t_fut / 3))], -1) * 3
    futures = {
        "cruise": straight(10.0, 0.2, t_fut),  # + 1.2 m/s: still cruising
        "stop": straight(10.0, -2.5, t_fut),
        "accelerate": straight(10.0, 0.5, t_fut),
        "slow": straight(10.0, -1.0, t_fut),
        "turn": turn,
    }
    h = np.stack([hist(10.0)] * len(futures) + [hist(0.0)])
    f = np.stack([*futures.values(), np.zeros((60, 2))])
    cls, v0, v1 = classify(h, f)
    assert list(cls) == [*futures, "stand"]
    assert np.allclose(v0[:-1], 10.0) and v0[-1] == 0.0
    assert v1[1] < 1.0 and np.allclose(final_speed(f), v1)
    # junctions: an intersection lane piece within 30 m, not behind
    lane_feat = np.zeros((3, 4, 8), np.float32)
    lane_coord = np.zeros((3, 4, 2), np.float32)
    lane_mask = np.zeros((3, 4), bool)
    lane_mask[:, 0] = True
    lane_feat[:, 0, 4] = 1.0
    lane_coord[0, 0] = [JUNCTION_M - 1, 0.0]  # ahead: near
    lane_coord[1, 0] = [JUNCTION_M + 1, 0.0]  # too far
    lane_coord[2, 0] = [-10.0, 0.0]  # behind
    data = {"lane_feat": lane_feat, "lane_coord": lane_coord, "lane_mask": lane_mask}
    assert near_junction(data).tolist() == [True, False, False]
    # a summary and its tables from hand-made rows: the stopping mass per cell
    n = len(cls)
    rows = {"ok": np.ones(n, bool), "class": cls, "v0": v0, "v1": v1}
    rows["junction"] = np.array([True, True, False, False, True, True])
    rows["steady"] = np.array([True] * 5 + [False])  # the standing one has no speed
    rows["in_reach"] = np.array([False, True, False, False, False, False])
    rows["covered"] = np.linalg.norm(f[:, -1], axis=-1)
    rows["cv_reach"] = v0 * 6.0
    rows["top_covered"] = v0 * 6.0 * 0.8  # every top mode 20% short
    stop_mass = np.array([0.5, 0.9, 0.0, 0.1, 0.2, 1.0])
    zeros = np.zeros(n)
    rows.update(
        stop_mass=stop_mass,
        brake_mass=stop_mass,
        top_stops=stop_mass > 0.4,
        top_brakes=stop_mass > 0.4,
        most_probable_stops=stop_mass > 0.4,
        best_stops=v1 < 1.0,
        fde1=np.ones(n),
        fde1_most_probable=np.ones(n),
        short_by=zeros,
        min_fde6=zeros,
        cv_fde=np.full(n, 2.0),
    )
    s = summarise(rows, True)
    assert s["count"] == n and s["mix"]["stop"] == pytest.approx(1 / 6)
    assert s["really_stop"] == pytest.approx(2 / 6) and s["near_junction"] == pytest.approx(4 / 6)
    cell = [c for c in s["reliability"] if c["junction"] and c["speed"] == "10-15"][0]
    assert cell["count"] == 3 and cell["really_stop"] == pytest.approx(1 / 3)
    assert cell["stop_mass"] == pytest.approx((0.5 + 0.9 + 0.2) / 3)
    cruise = [c for c in s["cruising_5_plus"] if c["junction"]][0]
    assert cruise["count"] == 1 and cruise["top_stops"] == 1.0
    # steady histories by what the history shows: the four at 10 m/s with no junction in
    # reach (cruise, accelerate, slow, turn); of them only the slow one brakes
    free = [c for c in s["steady"] if not c["in_reach"] and c["speed"] == "10-15"][0]
    assert free["count"] == 4 and free["really_brake"] == pytest.approx(1 / 4)
    assert free["top_ratio_median"] == pytest.approx(0.8) and free["top_within"] == 0.0
    assert free["within"] == pytest.approx(1 / 4)  # the cruiser alone within 10% of CV
    text = "\n".join(tables({"splits": {"val": s, "train": summarise(rows, False)}}))
    assert "| val | near | 10-15 | 3 | 33% | 53% |" in text and "| 33% | 53% | 67% |" in text
    assert "| train | 6 |" in text
    for block in text.split("\n\n"):  # every table's delimiter row as wide as its header
        rows = [r for r in block.splitlines() if r.startswith("|")]
        if rows:
            assert rows[1].count("|") == rows[0].count("|"), rows[0]
    assert "| near | 10-15 | 3 | 33% | 33% | 3 | 33% | 33% |" in text  # both splits' rates
    assert "| val | no | 10-15 | 4 | 25% | 0% |" in text


def test_the_diagnosis_reads_every_steady_agent_in_its_own_frame():
    """Three cars at a steady 10 m/s in one scene, headed three ways: car 0 has nothing
    ahead, car 1 has car 0 40 m ahead in its lane, car 2 (heading north) has an
    intersection piece 50 m ahead. A fourth, static, and a fifth, too slow, are not
    counted, nor a car whose reach leaves the lane crop."""
    from experiments.diagnosis import agent_rows, summarise_agents, tables

    H, F, A = 50, 60, 6
    t = np.arange(-H + 1, F + 1) * 0.1  # history then future, now at t = 0
    start = np.array([[0.0, 0.0], [-40.0, 0.0], [5.0, -20.0], [0, 5.0], [0, -5.0], [-95.0, 3]])
    head = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    speed = np.array([10.0, 10.0, 10.0, 0.0, 2.0, 10.0])
    path = start[:, None] + (speed[:, None] * t)[..., None] * head[:, None]  # (A, T, 2)
    path[1, H:] = path[1, H - 1] + (np.arange(1, F + 1) * 0.1 * 5.0)[:, None] * head[1]
    data = {
        "agent_history": path[None, :, :H],
        "agent_history_valid": np.ones((1, A, H), bool),
        "target": path[None, :, H:],
        "target_valid": np.ones((1, A, F), bool),
        "agent_mask": np.ones((1, A), bool),
        "agent_type": np.array([[0, 0, 0, 5, 0, 0]]),  # 5: static
        "lane_coord": np.array([[[5.0, 30.0], [100.0, 50.0]]], np.float32),
        "lane_mask": np.ones((1, 2), bool),
        "lane_feat": np.zeros((1, 2, 8), np.float32),
    }
    data["lane_feat"][0, :, 4] = 1.0  # both pieces are intersection pieces
    r = agent_rows(data, lane_radius=100.0)
    assert len(r["v0"]) == 3 and np.allclose(r["v0"], 10.0)
    assert r["junction"].tolist() == [False, False, True]
    assert r["ahead"].tolist() == [False, True, False]
    assert r["ratio"] == pytest.approx([1.0, 0.5, 1.0], abs=0.02)  # car 1 slows to 5 m/s
    cells = summarise_agents(r)
    free = [c for c in cells if c["speed"] == "10-15" and not c["in_reach"] and not c["ahead"]]
    assert free[0]["count"] == 1 and free[0]["within"] == 1.0
    text = "\n".join(tables({"splits": {"train": {"agents": cells, **_empty_summary()}}}))
    assert "| train | 10-15 | no | yes | 1 | 0.50 | 0% | 100% |" in text


def _empty_summary() -> dict:
    from experiments.diagnosis import summarise

    rows = {"ok": np.zeros(1, bool), "class": np.array(["cruise"]), "v0": np.zeros(1)}
    rows |= {"v1": np.zeros(1), "junction": np.zeros(1, bool), "steady": np.zeros(1, bool)}
    rows |= {"in_reach": np.zeros(1, bool), "covered": np.zeros(1), "cv_reach": np.zeros(1)}
    return summarise(rows, False)


def test_the_harness_alternates_the_sides_and_takes_the_ratio_of_one_run():
    """A fake clock: A takes 2 s a turn and B 1 s, each turn timed by the loop's caller;
    the order flips every round, and the per-round ratio is B's over A's."""
    from experiments import harness

    order, clock = [], {"t": 0.0}
    seconds = {"A": [2.0, 2.0, 2.0, 4.0], "B": [1.0, 1.0, 2.0, 1.0]}

    def turn(name):
        order.append(name)
        start = clock["t"]
        clock["t"] += seconds[name][order.count(name) - 1]
        return {"train": clock["t"] - start, "infer": seconds[name][0] / 10}

    logged = []
    times = harness.alternate(
        seconds, turn, 4, lambda r, t: logged.append((r, len(t["train"]["A"])))
    )
    assert order == ["A", "B", "B", "A", "A", "B", "B", "A"]
    assert logged == [(0, 1), (1, 2), (2, 3), (3, 4)]
    assert times["train"] == {"A": [2.0, 2.0, 2.0, 4.0], "B": [1.0, 1.0, 2.0, 1.0]}
    assert times["infer"] == {"A": [0.2] * 4, "B": [0.1] * 4}
    r = harness.ratio(times["train"], "B", "A")
    per_round = np.array([0.5, 0.5, 1.0, 0.25])
    assert r["ratio mean"] == pytest.approx(per_round.mean())
    assert r["ratio std"] == pytest.approx(per_round.std(ddof=1))
    assert (r["ratio min"], r["ratio max"]) == (0.25, 1.0)
    assert r["B s"] == times["train"]["B"] and r["A s"] == times["train"]["A"]
    assert harness.mean_std(times["train"], "B", "A") == pytest.approx(
        [per_round.mean(), per_round.std()]
    )
    assert harness.median_ms(times["train"]["A"]) == 2000.0
    # a side that returns a number: one mode, "seconds"
    assert harness.alternate(["x"], lambda _: 3.0, 2) == {"seconds": {"x": [3.0, 3.0]}}


def test_the_harness_runner_resumes_skipping_the_finished_cells(tmp_path):
    """seeds x variants: a finished cell is taken, not trained; each result is handed on
    as it comes, so a grid cut short by a failure resumes with only the rest."""
    from experiments import harness

    cells = harness.grid(["a", "b"], [0, 1])
    assert cells == [("a", 0), ("a", 1), ("b", 0), ("b", 1)]
    store = {("a", 1): "kept a1"}
    trained = []

    def train(cell):
        if cell == ("b", 1) and not trained.count("fail once"):
            trained.append("fail once")
            raise RuntimeError("interrupted")
        trained.append(cell)
        return f"trained {cell[0]}{cell[1]}"

    def finished(cell, r):
        store[cell] = r

    done, todo = harness.resume(cells, store.get)
    assert done == {("a", 1): "kept a1"} and todo == [("a", 0), ("b", 0), ("b", 1)]
    with pytest.raises(RuntimeError, match="interrupted"):
        harness.run_cells(todo, train, finished)
    assert store == {("a", 1): "kept a1", ("a", 0): "trained a0", ("b", 0): "trained b0"}
    done, todo = harness.resume(cells, store.get)  # the second invocation
    assert list(done) == [("a", 0), ("a", 1), ("b", 0)] and todo == [("b", 1)]
    started = []
    harness.run_cells(todo, train, finished, log=started.append)
    assert started == [("b", 1)] and trained[-1] == ("b", 1)
    assert trained.count(("a", 0)) == 1 and store[("b", 1)] == "trained b1"
    assert harness.resume(cells, store.get)[1] == []
    # --jobs 2: the cells in two worker processes, each result handed on in the cells'
    # order, and nothing started in this process
    got, started = [], []
    harness.run_cells([-3, 1, -2], abs, lambda c, r: got.append((c, r)), 2, started.append)
    assert got == [(-3, 3), (1, 1), (-2, 2)] and started == []


def test_the_harness_writes_markdown_and_json_atomically(tmp_path, capsys, monkeypatch):
    from experiments import harness

    host = {"cpu": "a CPU", "cores": 2, "ynn_fusions": False}
    monkeypatch.setattr(harness, "machine", lambda: host)  # not XLA's probe: fast
    out = tmp_path / "res" / "table"
    rows = [{"name": "a", "ms": 1.23456, "n": 3}, {"name": "b", "ms": 12345.6, "n": None}]
    text = harness.write_table("table", rows, ["name", "ms", "n"], {"note": "x"}, out.parent)
    assert "| a | 1.23 | 3 |" in text and "| b | 12,346 |  |" in text
    assert text in capsys.readouterr().out
    md = out.with_suffix(".md").read_text()
    assert md == "machine: a CPU, 2 cores, YNNPACK fusions off\n\n" + text
    info = json.loads(out.with_suffix(".json").read_text())
    assert info == {"machine": host, "note": "x", "rows": rows}
    # what cannot be written leaves both files as they were, and no temporary file
    before = {p.name: p.read_bytes() for p in out.parent.iterdir()}
    with pytest.raises(TypeError):
        harness.write_results(out, "new", {"x": object()})
    assert {p.name: p.read_bytes() for p in out.parent.iterdir()} == before
    harness.write_results(out, "new\n", {"x": 1})
    assert out.with_suffix(".md").read_text() == "new\n"
    assert json.loads(out.with_suffix(".json").read_text()) == {"x": 1}
    assert sorted(p.name for p in out.parent.iterdir()) == ["table.json", "table.md"]
    harness.write_markdown(tmp_path / "one.txt", "just this")
    assert (tmp_path / "one.txt").read_text() == "just this"


def test_the_harness_parser_gives_each_script_its_defaults_and_keeps_the_flags():
    from pathlib import Path

    from experiments import harness
    from experiments.harness import Arg

    ap = harness.parser(
        "doc",
        data=Arg(required=True, help="a split"),
        seeds=[0, 1, 2],
        set=[],
        out=harness.RESULTS,
        rounds=Arg(5, aliases=("--alternations",)),
    )
    a = ap.parse_args(["--data", "d", "--set", "x=1", "--set", "y=2", "--alternations", "3"])
    assert a.data == Path("d") and a.seeds == [0, 1, 2] and a.sets == ["x=1", "y=2"]
    assert a.out == Path("experiments/results") and a.rounds == 3
    b = ap.parse_args(["--data", "d", "--seeds", "4"])
    assert b.seeds == [4] and b.sets == [] and b.rounds == 5
    assert ap.parse_args(["--data", "d"]).sets is not a.sets  # no default shared by runs
    with pytest.raises(SystemExit):
        ap.parse_args([])  # --data is required


def test_the_quality_table_resumes_keeping_what_it_measured(tmp_path, monkeypatch):
    """Through the harness's runner: each (row, seed) is trained once; a later invocation
    keeps every result its JSON holds and trains only the cells it lacks."""
    from experiments import quality
    from hgcrn_jax.metrics import METRIC_COLUMNS

    def result(name, seed):
        m = {c: 1.0 + seed for c in (*METRIC_COLUMNS, *quality.TRUST)}
        split = {"model/focal": m, "constant_velocity/focal": {c: 2.0 for c in m}}
        res = {"row": name, "seed": seed, "val": split, "test": split}
        if name == "road":  # scored with model.follow, and paired without it
            res.update({"follow": "kinematic", quality.UNFOLLOWED: {"val": split, "test": split}})
        return res

    trained = []

    def fake_run_one(name, seed, *_):
        trained.append((name, seed))
        return result(name, seed)

    monkeypatch.setattr(quality, "run_one", fake_run_one)
    out = tmp_path / "quality"
    argv = ["--rows", "anchored", "road", "--runs", str(tmp_path / "runs"), "--out", str(out)]
    assert quality.main([*argv, "--seeds", "0", "1"]) == 0
    assert trained == [("anchored", 0), ("anchored", 1), ("road", 0), ("road", 1)]
    assert quality.main([*argv, "--seeds", "1", "2"]) == 0
    assert trained[4:] == [("anchored", 2), ("road", 2)]
    res = json.loads(out.with_suffix(".json").read_text())
    assert [r["seed"] for r in res["anchored"]] == [0, 1, 2] and res["paper_baseline"] == []
    md = out.with_suffix(".md").read_text()
    assert "--seeds 0 1 2`" in md and md.count("| anchored | ") == 2  # val and test
    assert md.count("| road, follow=none | ") == 2 and "anchored, follow=none" not in md
    assert "road hold each road user's modes behind the car ahead" in md
    assert "- **Machines.** The records of no row in" in md  # the fakes record none
    # the legend's crop lists come from each row's configuration, not a hand-kept list
    crop = next(line for line in md.splitlines() if line.startswith("- **Lane crop.**"))
    at_60, at_150 = crop.split("150 m")
    assert "anchored" in at_60 and "standard_kinematic" in at_60 and "lane_reach" not in at_60
    assert "lane_reach" in at_150 and "road_path" in at_150 and "anchored" not in at_150
    assert quality.main([*argv, "--seeds", "5", "--table-only"]) == 0  # nothing trained
    assert len(trained) == 6 and out.with_suffix(".md").read_text() == md
    # a run folder put where a kept record's was (a make-train run moved there) is scored
    quality.run_folder(tmp_path / "runs", "anchored", 1).mkdir(parents=True)
    before = out.with_suffix(".json").read_text()
    assert quality.main([*argv, "--seeds", "0", "1", "--table-only"]) == 0
    assert out.with_suffix(".json").read_text() == before  # --table-only keeps the record
    assert quality.main([*argv, "--seeds", "0", "1"]) == 0
    assert trained[6:] == [("anchored", 1)]


def test_the_quality_table_stores_the_shipped_models_record_scored_again(tmp_path, monkeypatch):
    """Through main: --table-only leaves the shipped model's record as it is; a run scores
    it again on the model folder (``shipped_rescored``) and stores it in the JSON."""
    from experiments import quality
    from hgcrn_jax.metrics import METRIC_COLUMNS

    row, seed = quality.SHIPPED
    m = {c: 1.0 for c in (*METRIC_COLUMNS, *quality.TRUST)}
    split = {"model/focal": m, "constant_velocity/focal": {c: 2.0 for c in m}}
    old = {"row": row, "seed": seed, "val": split, "test": split, "top_mode": "probability"}
    old["follow"] = quality.row_config(row, seed).model.follow
    out = tmp_path / "quality"
    out.with_suffix(".json").write_text(json.dumps({row: [old]}))
    monkeypatch.setattr(
        quality, "_score", lambda run, cfg, res, *_: ({**res, "top_mode": cfg.model.top_mode}, 1)
    )
    argv = ["--rows", row, "--seeds", str(seed), "--runs", str(tmp_path / "runs")]
    assert quality.main([*argv, "--out", str(out), "--table-only"]) == 0
    assert json.loads(out.with_suffix(".json").read_text())[row] == [old]
    assert quality.main([*argv, "--out", str(out)]) == 0
    stored = json.loads(out.with_suffix(".json").read_text())[row]
    assert stored == [{**old, "top_mode": quality.row_config(row, seed).model.top_mode}]


def test_a_run_trained_under_another_ranking_is_resumed_as_the_same_run(tmp_path, monkeypatch):
    """A `make train` run moved to a scored-on row's folder holds the default ranking of
    its day in config.json; the ranking trains nothing, so the harness resumes it as the
    scored-on row's run, which training's run check takes for the same run."""
    from experiments import quality
    from hgcrn_jax.batching import EdgeBudgets
    from hgcrn_jax.runs import prepare_run, read_config

    seed, runs = 0, tmp_path / "runs"
    run = quality.run_folder(runs, "platoon", seed)
    now = quality.row_config("road_path", seed)
    then = replace(now, model=replace(now.model, top_mode="expected_error"))
    budgets = EdgeBudgets(**{k: 8 for k in EdgeBudgets.__dataclass_fields__})
    prepare_run(run, then, lambda: budgets)
    got = []

    def fake_train(cfg, data, folder, log):
        got.append(cfg)
        assert prepare_run(folder, cfg, lambda: pytest.fail("budgets fitted again")) == budgets
        (folder / "log.jsonl").write_text(json.dumps({"seconds": 1.0}) + "\n")

    monkeypatch.setattr(quality, "train", fake_train)
    monkeypatch.setattr(quality, "_score", lambda run, cfg, res, stale, *_: (res, stale))
    res = quality.run_one("platoon", seed, tmp_path / "data", runs, print)
    assert got == [now] and res["row"] == "platoon" and res["train_seconds"] == 1.0
    assert read_config(run) == now
    assert quality.result_file(runs, "platoon", seed).is_file()


def test_the_shipped_models_record_is_scored_again_on_its_model_folder(tmp_path, monkeypatch):
    """The standard row's seed 0 is the shipped model: where its run folder is gone and
    the row now ranks otherwise than its record, it is scored on the packaged folder (its
    configuration checked against the row's), and otherwise left as recorded."""
    from experiments import quality
    from hgcrn_jax import pretrained

    scored = []

    def fake_score(run, cfg, res, stale, data, real):
        scored.append((run, cfg.model.top_mode, stale))
        return {**res, "top_mode": cfg.model.top_mode}, True

    monkeypatch.setattr(quality, "_score", fake_score)
    row, seed = quality.SHIPPED
    now = quality.row_config(row, seed).model
    old = {"row": row, "seed": seed, "top_mode": "probability", "follow": now.follow}
    runs = tmp_path / "runs"
    again = quality.shipped_rescored(old, tmp_path / "data", runs, None)
    assert again == {**old, "top_mode": now.top_mode}
    assert scored == [(pretrained.path(row), now.top_mode, True)]
    assert quality.shipped_rescored(again, tmp_path / "data", runs, None) is None  # up to date
    assert quality.shipped_rescored({**old, "seed": 1}, tmp_path, runs, None) is None
    # the real sample asked for, and the record has none: scored again
    assert quality.shipped_rescored(again, tmp_path / "data", runs, tmp_path / "real")
    assert len(scored) == 2
    # a model folder of another configuration is not taken for the row's run
    shipped = quality.read_config(pretrained.path(row))
    wider = replace(shipped, model=replace(shipped.model, hidden=shipped.model.hidden * 2))
    monkeypatch.setattr(quality, "read_config", lambda _: wider)
    with pytest.raises(ValueError, match="not the run of the row"):
        quality.shipped_rescored(old, tmp_path / "data", runs, None)
    quality.run_folder(runs, row, seed).mkdir(parents=True)  # its run is there: run_one's
    assert quality.shipped_rescored(old, tmp_path / "data", runs, None) is None
    assert len(scored) == 2


def test_the_multi_world_table_checks_the_tracks_targets(tmp_path, monkeypatch):
    """Through fakes of the training and of eval: the table holds constant velocity and
    both models, the targets are judged on the seeds' spread, and a second invocation reads
    each run's kept world metrics instead of evaluating again."""
    from experiments import multi_world as mw
    from hgcrn_jax.world_metrics import WORLD_COLUMNS

    def worlds(level):
        m = {c: level for c in WORLD_COLUMNS}
        return {**m, "scenes": 3, "actors": 7}

    def fake_run_one(row, seed, data, runs, log):
        mw.quality.run_folder(runs, row, seed).mkdir(parents=True, exist_ok=True)
        focal = {"model/focal": {"minFDE@1": 10.0 + 0.1 * seed, "minFDE@6": 5.0}}
        return {"val": focal, "test": focal}

    evaluated = []

    def fake_evaluate(run, data, log, task, follow):
        evaluated.append((run.name, data.name, follow))
        joint = run.name.startswith(mw.JOINT)
        seed = int(run.name.rsplit("-s", 1)[1])
        model = worlds((1.0 if joint else 2.0) + 0.01 * seed + (0.5 if follow == "none" else 0))
        model["actorCR@6"] = 0.02 if joint else 0.05
        return {"worlds": {"model": model, "constant_velocity": worlds(3.0)}}

    monkeypatch.setattr(mw.quality, "run_one", fake_run_one)
    monkeypatch.setattr(mw, "evaluate", fake_evaluate)
    recorded = {s: {**worlds(0.0), "actorCR@6": 0.01} for s in mw.SPLITS}
    monkeypatch.setattr(mw, "recorded_future", lambda data, cfg: recorded)
    out = tmp_path / "multi_world"
    argv = ["--seeds", "0", "1", "--runs", str(tmp_path / "runs"), "--out", str(out)]
    assert mw.main(argv) == 0
    # rows (the marginal one and the joint ones) x seeds x splits, each with its row's
    # model.follow and without it
    evaluations = (1 + len(mw.JOINTS)) * 2 * 2 * 2
    assert len(mw.JOINTS) == 6 and len(evaluated) == evaluations
    assert {f for r, _, f in evaluated if r.startswith(mw.JOINT)} == {"world", "yield", "none"}
    marginal = mw.quality.run_folder(tmp_path, mw.MARGINAL, 0).name[: -len("-s0")]
    assert {f for r, _, f in evaluated if r.startswith(marginal)} == {"kinematic", "none"}
    md = out.with_suffix(".md").read_text()
    assert "| constant velocity (one world) | - | 3.000" in md
    assert "| joint decoder (worlds), model.follow=world | 2 | 1.005 ± 0.007" in md
    assert "| joint decoder (worlds), model.follow=none | 2 | 1.505 ± 0.007" in md
    assert "| modes joined by index (default recipe), model.follow=kinematic | 2 | 2.005" in md
    assert "| joint < joined on avgMinFDE@6, outside the seed spread | yes |" in md
    assert "| joint actorCR@6 <= half the joined | yes |" in md  # 0.02 vs 0.05
    assert "| joint decoder + own modes, model.follow=world | 2 |" in md
    assert md.count("### targets (test): ") == len(mw.JOINTS)
    assert "| recorded future (one world: the data's own collisions) | - | 0.000" in md
    assert "0.020 vs 0.050; the recorded future's own: 0.010 |" in md
    assert "| focal minFDE@1 within the seed spread of the marginal model's | yes |" in md
    # the joint model worse than the baseline: the target is not met
    checks = dict(
        (t, ok)
        for t, ok, _ in mw.targets(
            {
                mw.MARGINAL: json.loads(out.with_suffix(".json").read_text())[mw.JOINT],
                mw.JOINT: json.loads(out.with_suffix(".json").read_text())[mw.MARGINAL],
            }
        )
    )
    assert not checks["joint < joined on avgMinFDE@6, outside the seed spread"]
    assert mw.main(argv) == 0 and len(evaluated) == evaluations  # kept in each run's folder
    assert out.with_suffix(".md").read_text() == md


def test_the_kinematic_anchor_experiment_ranks_as_the_library_and_free_agents_by_kinematics():
    """Four modes ending at 0, 30, 50 and 60 m along x, the constant-acceleration endpoint
    at 58 m: the learnt ranking and ``kinematic`` for an agent that is not free are the
    library's ``expected_error``; a free agent's top mode is the one ending at 60 m (with
    junctions counted or not, as each anchor says); the set of probabilities stays."""
    from types import SimpleNamespace

    from experiments.kinematic_anchor import RANKINGS, ranked_probs
    from hgcrn_jax.anchor import Anchor
    from hgcrn_jax.prediction import probabilities

    ends = np.array([0.0, 30.0, 50.0, 60.0])
    traj = np.zeros((1, 4, 3, 2))
    traj[0, :, -1, 0] = ends
    scores = np.log(np.array([[0.4, 0.3, 0.2, 0.1]]))
    model = SimpleNamespace(temperature=1.0, top_mode_temperature=2.0)
    end = np.array([[58.0, 0.0]])

    def anchors(
        junctions: bool, agents: bool, going: bool = False, paced: bool | None = None
    ) -> dict[str, Anchor]:
        """``paced``: free once a leader at its pace does not count (as ``junctions``)."""
        paced = junctions if paced is None else paced
        return {
            "default": Anchor(end, np.array([junctions]), np.array([going])),
            "junctions": Anchor(end, np.array([junctions])),
            "agents": Anchor(end, np.array([agents])),
            "platoon": Anchor(end, np.array([paced]), np.array([going])),
        }

    learnt = probabilities(traj, scores, 1.0, "expected_error", 2.0)
    assert learnt.argmax(-1).tolist() != [3]
    near_junction = anchors(False, True)  # free but for a junction ahead
    top = {how: ranked_probs(traj, scores, near_junction, model, how) for how in RANKINGS}
    np.testing.assert_allclose(top["expected_error"], learnt)
    np.testing.assert_allclose(top["kinematic"], learnt)
    np.testing.assert_allclose(top["kinematic, stops allowed"], learnt)
    np.testing.assert_allclose(top["platoon"], learnt)
    # behind a leader at its pace: platoon's anchor frees it, the default's does not
    paced = anchors(False, False, paced=True)
    assert ranked_probs(traj, scores, paced, model, "platoon").argmax(-1).tolist() == [3]
    np.testing.assert_allclose(ranked_probs(traj, scores, paced, model, "kinematic"), learnt)
    assert top["kinematic, junctions ignored"].argmax(-1).tolist() == [3]
    free = ranked_probs(traj, scores, anchors(True, True), model, "kinematic")
    assert free.argmax(-1).tolist() == [3]
    for p in (*top.values(), free):
        np.testing.assert_allclose(np.sort(p), np.sort(learnt))
    # scores that put the mode at rest (0 m) first: going passes over it, stops allowed not
    resting = np.log(np.array([[0.9, 0.04, 0.03, 0.03]]))
    assert probabilities(traj, resting, 1.0, "expected_error", 2.0).argmax(-1).tolist() == [0]
    going = anchors(False, True, going=True)
    assert ranked_probs(traj, resting, going, model, "kinematic").argmax(-1).tolist() != [0]
    allowed = ranked_probs(traj, resting, going, model, "kinematic, stops allowed")
    assert allowed.argmax(-1).tolist() == [0]


def test_the_ranking_benchmark_times_both_rankings_in_turns(trained_run, tmp_path):
    from experiments.bench_ranking import main as bench_main

    argv = ["--run-dir", str(trained_run), "--reps", "1", "--rounds", "2", "--out", str(tmp_path)]
    assert bench_main(argv) == 0
    res = json.loads((tmp_path / "ranking_cost.json").read_text())
    assert [r["model.top_mode"] for r in res["rows"]] == ["expected_error", "kinematic"]
    assert all(r["batch-1 ms (median over rounds)"] > 0 for r in res["rows"])
    mean, std = res["time of kinematic over expected_error (mean, std over rounds)"]
    assert mean > 0 and std >= 0
    md = (tmp_path / "ranking_cost.md").read_text()
    assert (
        f"kinematic / expected_error, batch-1 time (mean ± std of the per-round ratios): {mean:.3f}"
        in md
    )


def test_the_fast_drift_prior_reads_each_vehicle_in_its_own_frame():
    from experiments.fast_drift import lateral_ends, prior_table
    from hgcrn_jax.scenario import OBJECT_TYPES

    S, P, A, F = 1, 2, 5, 60
    state = np.zeros((S, P, A, 6), np.float32)
    # (x, y, vx, vy, cos, sin) now; the ends below are 6 s later, scenario frame
    state[0, -1] = [
        [0, 0, 20, 0, 1, 0],  # east at 20 m/s, ends 2 m to its right
        [10, 0, 0, 10, 0, 1],  # north at 10 m/s, ends 3 m to its left (west)
        [0, 5, -4, 0, -1, 0],  # west at 4 m/s, ends 1 m to its right (north)
        [0, 0, 1, 0, 1, 0],  # too slow
        [0, 0, 20, 0, 1, 0],  # a pedestrian
    ]
    target = np.zeros((S, A, F, 2), np.float32)
    target[0, :, -1] = [[120, -2], [7, 60], [-24, 6], [6, 0], [120, 0]]
    types = [OBJECT_TYPES.index(t) for t in ("vehicle",) * 4 + ("pedestrian",)]
    data = {
        "agent_state": state,
        "agent_mask": np.ones((S, A), bool),
        "agent_valid": np.ones((S, P, A), bool),
        "target": target,
        "target_valid": np.ones((S, A, F), bool),
        "agent_type": np.array([types]),
    }
    r = lateral_ends(data)
    np.testing.assert_allclose(r["speed"], [20, 10, 4])
    np.testing.assert_allclose(r["x"], [120, 60, 24], atol=1e-5)
    np.testing.assert_allclose(r["y"], [-2, 3, -1], atol=1e-5)
    np.testing.assert_allclose(r["from_focal"], np.hypot([120, 7, -24], [-2, 60, 6]), rtol=1e-6)
    rows = {row["speed now (m/s)"]: row for row in prior_table(r, [60.0, 150.0])}
    assert rows["18-22"]["ends beyond 60 m"] == 1.0 and rows["18-22"]["ends beyond 150 m"] == 0.0
    assert rows["3-8"]["ends beyond 60 m"] == 0.0
    assert rows["18-22"]["ends > 1.5 m right"] == 1.0 and rows["8-12"]["ends > 1.5 m left"] == 1.0
    assert rows["3-8"]["vehicles"] == 1 and rows["3-8"]["ends > 1.5 m right"] == 0.0


def test_the_fast_drift_parts_add_up_to_the_modes_end(trained_run):
    from experiments.fast_drift import decoder_parts
    from hgcrn_jax import behaviour as bh
    from hgcrn_jax.api import Forecaster

    traj, parts = decoder_parts(Forecaster.from_run(trained_run), bh.free_road(15.0))
    assert set(parts) == {"lane_anchor", "goal_head"}
    # the focal car stands at x = 0 on its lane's centre, heading along the road
    end = bh.POSE.to_local(traj[:, -1]) - [0.0, -bh.LANE_WIDTH / 2]  # (K, 2)
    np.testing.assert_allclose(end, parts["lane_anchor"] + parts["goal_head"], atol=1e-3)
