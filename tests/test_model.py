"""The model: the operator against the paper's equations in numpy, padding and order
invariance, shapes, training, checkpoints, resume after kill -9, one compile."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SMALL, SMALL_GRAPH

from hgcrn_jax.config import override
from hgcrn_jax.configs import preset
from hgcrn_jax.model.graph_batch import Edges
from hgcrn_jax.model.hetero_conv import HeteroConv, relation_edges
from hgcrn_jax.model.layers import Gathered, PartsDense
from hgcrn_jax.model.ops import gather, segment_max

ROOT = Path(__file__).resolve().parents[1]
D = 4


def _graph(rng):
    h = (
        jnp.asarray(rng.normal(size=(3, D)), jnp.float32),
        jnp.asarray(rng.normal(size=(4, D)), jnp.float32),
    )
    c = (
        jnp.asarray(rng.normal(size=(3, 2)), jnp.float32),
        jnp.asarray(rng.normal(size=(4, 2)), jnp.float32),
    )
    # agent 2 and lane 3 receive nothing in any relation
    e0 = ([0, 1, 2, 0], [1, 2, 0, 2])
    e1 = ([0, 1, 1], [0, 1, 2])  # agent -> lane
    e3 = ([0, 1], [1, 0])
    return h, c, e0, e1, e3


def _edges(src, tgt, pad=0, sentinel_src=0, sentinel_tgt=0):
    s = np.array(list(src) + [sentinel_src] * pad, np.int32)
    t = np.array(list(tgt) + [sentinel_tgt] * pad, np.int32)
    m = np.array([True] * len(src) + [False] * pad)
    return Edges(jnp.asarray(s), jnp.asarray(t), jnp.asarray(m))


def _rels(e0, e1, e3, pad=0):
    return relation_edges(_edges(*e0, pad, 4, 4), _edges(*e1, pad, 3, 4), _edges(*e3, pad, 3, 3))


def _dense(p, x):
    return x @ np.asarray(p["kernel"]) + np.asarray(p["bias"])


def _numpy_operator(params, h, c, rels):
    """Eqs. 6-10 of the paper written out directly."""
    relu = lambda x: np.maximum(x, 0)  # noqa: E731
    P = params["params"]
    h = [np.asarray(x, np.float64) for x in h]
    c = [np.asarray(x, np.float64) for x in c]
    kinds = {"e0": (1, 1), "e1": (0, 1), "e2": (1, 0), "e3": (0, 0)}
    msg = [np.zeros_like(h[0]), np.zeros_like(h[1])]
    for r, e in rels.items():
        zs, zt = kinds[r]
        best = np.full_like(h[zt], -np.inf)
        for s, t, m in zip(np.asarray(e.src), np.asarray(e.tgt), np.asarray(e.mask)):
            if not m:
                continue
            hi, hj = h[zt][t], h[zs][s]
            rel = relu(
                _dense(
                    P[f"psi_{r}"],
                    np.concatenate([_dense(P[f"q_{zt}"], hi) * hj, c[zt][t] - c[zs][s]]),
                )
            )
            f = P[f"f_{r}"]
            out = _dense(f["Dense_1"], relu(_dense(f["Dense_0"], np.concatenate([hj, rel]))))
            best[t] = np.maximum(best[t], out)
        msg[zt] += np.where(np.isfinite(best), best, 0.0)  # no neighbour: 0
    res = []
    for z in (0, 1):
        nu = relu(_dense(P[f"nu_{z}"], h[z]))
        res.append(relu(_dense(P[f"w_{z}"], np.concatenate([nu, relu(msg[z])], -1)) + h[z]))
    return res


def test_parts_dense_is_dense_on_the_concatenation():
    rng = np.random.default_rng(5)
    parts = [jnp.asarray(rng.normal(size=(6, w)), jnp.float32) for w in (8, 2, 5)]
    mod = PartsDense(3)
    p = mod.init(jax.random.key(0), *parts)
    p = jax.tree.map(lambda a: a + 0.5, p)  # a non-zero bias too
    want = nn.Dense(3).apply(p, jnp.concatenate(parts, -1))
    np.testing.assert_allclose(mod.apply(p, *parts), want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    "idx",
    [[3, 0, 6, 6, 7, 1], [3, 0, 6, 6, 7, 1, 2, 2, 5]],  # fewer / more edges than the 7 nodes
    ids=["gather-first", "project-first"],
)
def test_a_gathered_part_gives_the_values_of_gathering_first(idx):
    rng = np.random.default_rng(6)
    nodes = jnp.asarray(rng.normal(size=(7, 8)), jnp.float32)
    idx = jnp.asarray(idx, jnp.int32)  # 7: padding, reads zeros
    other = jnp.asarray(rng.normal(size=(len(idx), 2)), jnp.float32)
    mod = PartsDense(5)
    p = mod.init(jax.random.key(0), gather(nodes, idx), other)
    p = jax.tree.map(lambda a: a + 0.25, p)
    want = mod.apply(p, gather(nodes, idx), other)
    got = mod.apply(p, Gathered(nodes, idx), other)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    # the padding edge gets only the other part and the bias
    k, b = p["params"]["kernel"], p["params"]["bias"]
    np.testing.assert_allclose(got[4], other[4] @ k[8:] + b, rtol=1e-6, atol=1e-6)


def test_operator_matches_the_paper_equations_in_numpy():
    h, c, e0, e1, e3 = _graph(np.random.default_rng(0))
    rels = _rels(e0, e1, e3)
    conv = HeteroConv(D, norm="none")
    params = conv.init(jax.random.key(0), h, c, rels)
    got = conv.apply(params, h, c, rels)
    want = _numpy_operator(params, h, c, rels)
    for g, w in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), w, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("norm", ["none", "nodes", "all"])
def test_padding_and_edge_order_change_nothing(norm):
    h, c, e0, e1, e3 = _graph(np.random.default_rng(1))
    conv = HeteroConv(D, norm=norm)
    base_rels = _rels(e0, e1, e3)
    params = conv.init(jax.random.key(1), h, c, base_rels)
    base = conv.apply(params, h, c, base_rels)
    padded = conv.apply(params, h, c, _rels(e0, e1, e3, pad=5))
    perm = lambda e: (list(reversed(e[0])), list(reversed(e[1])))  # noqa: E731
    permuted = conv.apply(params, h, c, _rels(perm(e0), perm(e1), perm(e3)))
    for a, b, p in zip(base, padded, permuted):
        # identical up to float32 rounding of differently sized reductions
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(np.asarray(a), np.asarray(p), rtol=1e-6, atol=1e-6)


def test_isolated_nodes_get_zero_messages_and_finite_gradients():
    data = jnp.ones((3, 2)) * -5.0
    out = segment_max(data, jnp.array([0, 0, 9]), jnp.array([True, True, False]), 3)
    np.testing.assert_array_equal(np.asarray(out), [[-5, -5], [0, 0], [0, 0]])
    h, c, e0, e1, e3 = _graph(np.random.default_rng(2))
    rels = _rels(e0, e1, e3, pad=2)
    conv = HeteroConv(D)
    params = jax.jit(conv.init)(jax.random.key(2), h, c, rels)
    grad = jax.grad(lambda p, h: sum(x.sum() for x in conv.apply(p, h, c, rels)), argnums=(0, 1))
    grads = jax.jit(grad)(params, h)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))


def test_segment_max_gradient_is_jaxs_own_with_ties_and_padding():
    """Our hand-written gradient against autodiff of jax.ops.segment_max: ties split
    evenly, padded edges and empty segments get nothing."""
    data = jnp.asarray(np.random.default_rng(6).normal(size=(7, 3)), jnp.float32)
    data = data.at[1].set(data[0])  # edges 0 and 1 into segment 0 tie on every feature
    seg = jnp.array([0, 0, 1, 1, 1, 3, 2])
    mask = jnp.array([True, True, True, True, True, True, False])  # edge 6 is padding
    w = jnp.asarray(np.random.default_rng(7).normal(size=(5, 3)), jnp.float32)

    def reference(x):
        out = jax.ops.segment_max(x, jnp.where(mask, seg, 5), num_segments=5)
        return jnp.where(jnp.isneginf(out), 0.0, out)

    np.testing.assert_allclose(segment_max(data, seg, mask, 5), reference(data))
    ours = jax.grad(lambda x: (segment_max(x, seg, mask, 5) * w).sum())(data)
    ref = jax.grad(lambda x: (reference(x) * w).sum())(data)
    np.testing.assert_allclose(ours, ref, rtol=1e-6)
    assert float(ours[0, 0]) == pytest.approx(float(w[0, 0]) / 2)  # a tie: half each
    assert not bool(jnp.any(ours[6]))


def _numpy_homo_operator(params, h, c, rels):
    """HomoGCN written out directly: agents and lanes one node set, one parameter set,
    one max over every incoming edge whatever its relation."""
    relu = lambda x: np.maximum(x, 0)  # noqa: E731
    P = params["params"]
    n_a = len(h[0])
    x = np.concatenate([np.asarray(v, np.float64) for v in h])
    cc = np.concatenate([np.asarray(v, np.float64) for v in c])
    kinds = {"e0": (1, 1), "e1": (0, 1), "e2": (1, 0), "e3": (0, 0)}
    best = np.full_like(x, -np.inf)
    for r, e in rels.items():
        zs, zt = kinds[r]
        for s_, t_, m in zip(np.asarray(e.src), np.asarray(e.tgt), np.asarray(e.mask)):
            if not m:
                continue
            i, j = t_ + (n_a if zt else 0), s_ + (n_a if zs else 0)
            rel = relu(
                _dense(P["psi"], np.concatenate([_dense(P["q"], x[i]) * x[j], cc[i] - cc[j]]))
            )
            out = _dense(
                P["f"]["Dense_1"], relu(_dense(P["f"]["Dense_0"], np.concatenate([x[j], rel])))
            )
            best[i] = np.maximum(best[i], out)
    msg = np.where(np.isfinite(best), best, 0.0)
    nu = relu(_dense(P["nu"], x))
    y = relu(_dense(P["w"], np.concatenate([nu, relu(msg)], -1)) + x)
    return y[:n_a], y[n_a:]


def test_homogcn_has_one_message_function_and_one_aggregation():
    from hgcrn_jax.model.hetero_conv import HomoConv

    h, c, e0, e1, e3 = _graph(np.random.default_rng(3))
    rels = _rels(e0, e1, e3, pad=2)
    het = HeteroConv(D).init(jax.random.key(0), h, c, rels)
    conv = HomoConv(D, norm="none")
    hom = conv.init(jax.random.key(0), h, c, rels)
    assert {"psi_e0", "psi_e3", "q_0", "q_1", "w_0", "w_1"} <= set(het["params"])
    assert set(hom["params"]) == {"q", "psi", "f", "nu", "w"}  # norm="none": no norms
    count = lambda p: sum(x.size for x in jax.tree.leaves(p))  # noqa: E731
    assert count(hom) < count(het) / 2
    ha, hl = conv.apply(hom, h, c, rels)
    wa, wl = _numpy_homo_operator(hom, h, c, rels)
    np.testing.assert_allclose(np.asarray(ha), wa, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(hl), wl, rtol=1e-5, atol=1e-5)
    # relation labels do not matter: the lane->agent edges declared as the reverse of
    # agent->lane ones or listed on their own give the same output, in any order
    moved = dict(reversed(list(rels.items())))
    ma, ml = conv.apply(hom, h, c, moved)
    np.testing.assert_array_equal(np.asarray(ma), np.asarray(ha))
    np.testing.assert_array_equal(np.asarray(ml), np.asarray(hl))
    # and it differs from the heterogeneous operator's per-relation max and sum
    pa, _ = HeteroConv(D, norm="none").apply(het, h, c, rels)
    assert not np.allclose(np.asarray(pa), np.asarray(ha))


# ------------------------------------------------------------------ the assembled model


@pytest.fixture(scope="session")
def trainer_and_data(tiny_processed):
    from hgcrn_jax.batching import fit_edge_budgets
    from hgcrn_jax.shards import load_split
    from hgcrn_jax.train_step import Trainer

    data = load_split(tiny_processed / "train", SMALL.graph, SMALL.graph_hash())
    budgets = fit_edge_budgets(data, SMALL.train.batch_size)
    return Trainer(SMALL, 100), data, budgets


def _batch(data, budgets, start=0):
    from hgcrn_jax.batching import pack, take

    return pack(take(data, np.arange(start, start + budgets.batch_size)), budgets)


def test_model_output_shapes_and_no_cross_talk_between_scenarios(trainer_and_data):
    from hgcrn_jax.batching import full_budgets, pack, take

    trainer, data, budgets = trainer_and_data
    batch = _batch(data, budgets)
    state = trainer.init(batch)
    traj, scores = trainer.predict(state["params"], batch)
    g, K = SMALL.graph, SMALL.model.num_modes
    assert traj.shape == (4, g.max_agents, K, g.num_future, 2)
    assert scores.shape == (4, g.max_agents, K)
    assert bool(jnp.all(jnp.isfinite(traj)))
    # scenario 0 alone (batch of 1, unpacked budgets) predicts the same as within the batch
    one = pack(take(data, np.arange(1)), full_budgets(data, 1))
    t1, s1 = trainer.predict(state["params"], one)
    np.testing.assert_allclose(np.asarray(t1[0]), np.asarray(traj[0]), rtol=2e-4, atol=2e-3)
    np.testing.assert_allclose(np.asarray(s1[0]), np.asarray(scores[0]), rtol=2e-4, atol=2e-4)


def test_the_encoder_on_packed_agent_rows_forecasts_as_on_every_agent_slot(trainer_and_data):
    """The same four scenes packed with one row per agent slot (B x A), with exactly
    their real agents' rows, and the first and last alone: the real agents' forecasts
    and the loss are the same. Alone, a scene's rows are its slots; in the batch, the
    rows of scenes 1-3 are not (their real agents follow the earlier scenes' real
    agents), so a row read as a slot anywhere gives another agent's forecast."""
    from hgcrn_jax.batching import full_budgets, pack, take
    from hgcrn_jax.train_step import Trainer

    _, data, _ = trainer_and_data
    trainer = Trainer(SMALL, 100)  # its own: the shared one counts its compiled shapes
    rows = take(data, np.arange(4))
    full = full_budgets(rows, 4)
    real = int(rows["agent_mask"].sum())
    assert real < full.agents  # the test city's scenes leave slots empty
    tight = replace(full, agents=real)
    wide, packed = pack(rows, full), pack(rows, tight)
    assert packed["agent_slots"].shape == (real,) and int(packed["overflow"]) == 0
    state = trainer.init(wide)
    t_wide, s_wide = trainer.predict(state["params"], wide)
    t_tight, s_tight = trainer.predict(state["params"], packed)
    m = rows["agent_mask"]
    np.testing.assert_allclose(np.asarray(t_tight)[m], np.asarray(t_wide)[m], rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(np.asarray(s_tight)[m], np.asarray(s_wide)[m], rtol=1e-4, atol=1e-4)
    for j in (0, 3):
        one = take(data, np.array([j]))
        alone = pack(one, full_budgets(one, 1))
        n = int(one["agent_mask"].sum())  # alone, rows are slots: its agents fill 0..n-1
        np.testing.assert_array_equal(alone["agent_slots"][:n], np.arange(n))
        np.testing.assert_array_equal(np.nonzero(one["agent_mask"][0])[0], np.arange(n))
        t_one, s_one = trainer.predict(state["params"], alone)
        mj = m[j]
        np.testing.assert_allclose(
            np.asarray(t_tight)[j][mj], np.asarray(t_one)[0][mj], rtol=1e-4, atol=1e-3
        )
        np.testing.assert_allclose(
            np.asarray(s_tight)[j][mj], np.asarray(s_one)[0][mj], rtol=1e-4, atol=1e-4
        )
    _, parts_tight = trainer.train_step(jax.tree.map(jnp.copy, state), packed)
    _, parts_wide = trainer.train_step(state, wide)  # (the step donates its state)
    np.testing.assert_allclose(float(parts_tight["loss"]), float(parts_wide["loss"]), rtol=1e-4)


def test_training_steps_reduce_the_loss_and_compile_once(trainer_and_data):
    trainer, data, budgets = trainer_and_data
    batch = _batch(data, budgets)
    state = trainer.init(batch)
    losses = []
    for _ in range(12):
        state, parts = trainer.train_step(state, batch)
        losses.append(float(parts["loss"]))
    assert losses[-1] < 0.8 * losses[0], losses
    # other batches of the same shapes reuse the compiled program
    compiled = trainer.train_step._cache_size()
    for start in (1, 2, 3):
        state, _ = trainer.train_step(state, _batch(data, budgets, start))
    assert trainer.train_step._cache_size() == compiled
    # a run of another seed or input of the configuration is the same program; another
    # length (its schedule) or model is another
    from hgcrn_jax.train_step import Trainer

    other = override(trainer.cfg, ["train.seed=3", "train.input=stream"])
    assert Trainer(other, trainer.total_steps).train_step is trainer.train_step
    assert Trainer(other, trainer.total_steps + 1).train_step is not trainer.train_step
    wider = override(other, ["model.hidden=8"])
    assert Trainer(wider, trainer.total_steps).train_step is not trainer.train_step


def test_checkpoint_restore_gives_an_identical_next_step(trainer_and_data, tmp_path):
    import orbax.checkpoint as ocp

    from hgcrn_jax.checkpoints import checkpoint_managers, restore, save

    trainer, data, budgets = trainer_and_data
    batch = _batch(data, budgets)
    state = trainer.init(batch)
    state, _ = trainer.train_step(state, batch)
    latest, _ = checkpoint_managers(tmp_path)
    save(latest, state, {"epoch": 0, "batch": 1, "best": None})
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state)
    restored, meta = restore(latest, abstract)
    assert meta["batch"] == 1
    copy = jax.tree.map(jnp.array, state)  # the step donates its input
    a, pa = trainer.train_step(copy, batch)
    b, pb = trainer.train_step(restored, batch)
    assert float(pa["loss"]) == float(pb["loss"])
    for x, y in zip(jax.tree.leaves(a["params"]), jax.tree.leaves(b["params"])):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_kill_during_training_then_resume(tiny_processed, tmp_path, capsys):
    run = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "hgcrn_jax.train",
        "--data",
        str(tiny_processed),
        "--run-dir",
        str(run),
        "--preset",
        "tiny",
        *SMALL_GRAPH,
        *sum(
            (
                ["--set", s]
                for s in [
                    "model.hidden=16",
                    "model.num_gcm_layers=1",
                    "train.batch_size=4",
                    "train.checkpoint_every=2",
                    "train.warmup_steps=2",
                    "train.epochs=200",
                ]
            ),
            [],
        ),
    ]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    deadline = time.time() + 240
    ckpt = run / "checkpoints"
    while time.time() < deadline:
        steps = [int(p.name) for p in ckpt.glob("*") if p.name.isdigit()] if ckpt.exists() else []
        if steps and max(steps) >= 4:
            break
        time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    steps = sorted(int(p.name) for p in ckpt.glob("*") if p.name.isdigit())
    assert steps, "no checkpoint was written before the kill"
    saved = max(steps)
    from hgcrn_jax import train as train_cli

    # max_steps changed: the configuration differs (in this process: it stops before JAX)
    capsys.readouterr()
    assert train_cli.main([*cmd[3:], "--set", f"train.max_steps={saved + 2}"]) == 2
    assert "another configuration" in capsys.readouterr().err
    out = subprocess.run(
        cmd + ["--stop-after", "2"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    resumed = [line for line in (out.stdout + out.stderr).splitlines() if "resumed from" in line]
    assert resumed and int(resumed[0].split("step ")[1].split()[0]) >= saved - 2


def test_config_overrides_are_typed():
    cfg = override(preset("av2"), ["model.hidden=64", "graph.delta_aa=25.5", "model.dynamic=false"])
    assert cfg.model.hidden == 64 and cfg.graph.delta_aa == 25.5
    assert cfg.model.dynamic is False
    with pytest.raises(ValueError, match="unknown field"):
        override(cfg, ["model.hiden=3"])
    assert replace(cfg, preset="x").graph_hash() == cfg.graph_hash()
    with pytest.raises(ValueError, match=r"graph.k_nearest='2.5' is not of type int"):
        override(cfg, ["graph.k_nearest=2.5"])
    # a hand-edited or old config.json: wrong types are refused, an int float is a float
    from hgcrn_jax.config import Config, GraphConfig, ModelConfig

    d = cfg.to_dict()
    with pytest.raises(ValueError, match="model.motion_encoder=True is not of type str"):
        Config.from_dict({**d, "model": {**d["model"], "motion_encoder": True}})
    with pytest.raises(ValueError, match="model.hidden=64.0 is not of type int"):
        ModelConfig(hidden=64.0)
    with pytest.raises(ValueError, match="graph.tau=3 must be a positive divisor"):
        override(cfg, ["graph.tau=3"])  # 50 steps are not whole snapshots of 3
    with pytest.raises(ValueError, match="graph.tau=0"):
        override(cfg, ["graph.tau=0"])
    assert override(cfg, ["graph.tau=10"]).graph.num_snapshots == 5
    g = GraphConfig(lane_radius=60)
    assert isinstance(g.lane_radius, float) and g == GraphConfig(lane_radius=60.0)


def test_every_number_in_the_config_has_a_declared_range():
    from dataclasses import fields

    from hgcrn_jax.config import BOUNDS
    from hgcrn_jax.configs import PRESETS

    cfg = preset("av2")
    for section in ("graph", "model", "train"):
        for f in fields(getattr(cfg, section)):
            if str(f.type) in ("int", "float"):
                assert f"{section}.{f.name}" in BOUNDS, f"{section}.{f.name} has no range"
    assert set(PRESETS) >= {"av2", "av1", "tiny", "standard"}  # and all were built


@pytest.mark.parametrize(
    "assignment, message",
    [
        ("model.hidden=-5", "model.hidden=-5 must be >= 1"),
        ("model.hidden=100000", "model.hidden=100000 must be <= 4096"),
        ("model.num_modes=0", "model.num_modes=0 must be >= 1"),
        ("train.batch_size=0", "train.batch_size=0 must be >= 1"),
        ("train.batch_size=-4", "train.batch_size=-4 must be >= 1"),
        ("train.checkpoint_every=0", "train.checkpoint_every=0 must be >= 1"),
        ("train.seed=4294967296", "train.seed=4294967296 must be <= 4294967295"),
        ("graph.max_lanes=-1", "graph.max_lanes=-1 must be >= 1"),
        ("graph.max_e1=0", "graph.max_e1=0 must be >= 1"),
        ("graph.agent_radius=-1", "graph.agent_radius=-1.0 must be > 0"),
        ("graph.lane_spacing=0", "graph.lane_spacing=0.0 must be >= 0.1"),
        ("train.lr=nan", "train.lr=nan must be a finite number"),
        ("train.lr=0", "train.lr=0.0 must be > 0"),
        ("train.grad_clip=inf", "train.grad_clip=inf must be a finite number"),
        ("graph.delta_aa=-inf", "graph.delta_aa=-inf must be a finite number"),
    ],
)
def test_config_numbers_out_of_range_are_refused_naming_the_field(assignment, message):
    from hgcrn_jax.config import Config

    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        override(SMALL, [assignment])
    # the same check for a run's config.json read back
    key, value = assignment.split("=")
    section, name = key.split(".")
    d = SMALL.to_dict()
    bad = type(d[section][name])(value)  # as json.loads gives it
    with pytest.raises(ValueError, match=re.escape(message)):
        Config.from_dict({**d, section: {**d[section], name: bad}})


def test_padded_arrays_larger_than_memory_are_refused_before_allocating(monkeypatch):
    from hgcrn_jax import config, schema

    monkeypatch.setattr(config, "machine_memory", lambda: 2**30)  # a 1 GiB machine
    allocated = []
    monkeypatch.setattr(schema, "empty", lambda *a: allocated.append(a))
    monkeypatch.setattr(schema, "empty_rows", lambda *a: allocated.append(a))
    with pytest.raises(
        ValueError,
        match=r"^graph: the padded arrays of 1 scenario need "
        r"158\.1 GiB, more than this machine's 1\.0 GiB of memory; lower "
        r"the budgets \(graph\.max_agents=100000000",
    ):
        override(preset("tiny"), ["graph.max_agents=100000000"])
    need = schema.scenario_bytes(preset("tiny").graph)
    big = 2**30 // need + 1  # one scenario more than fits
    with pytest.raises(
        ValueError,
        match=rf"^train\.batch_size={big}: the padded arrays of {big} "
        r"scenarios need 1\.0 GiB",
    ):
        override(preset("tiny"), [f"train.batch_size={big}"])
    assert override(preset("tiny"), [f"train.batch_size={big - 1}"]).train.batch_size == big - 1
    assert not allocated


def test_train_refuses_a_bad_number_in_one_line(tmp_path, capsys):
    from hgcrn_jax.train import main as train_main

    for flag, value in [
        ("--set", "model.hidden=-5"),
        ("--set", "train.lr=nan"),
        ("--stop-after", "-1"),
    ]:
        argv = ["--data", str(tmp_path), "--run-dir", str(tmp_path / "run"), flag, value]
        assert train_main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1, err
        assert (value if flag == "--set" else "--stop-after=-1") in err, err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("kind", ["max_margin", "cross_entropy"])
def test_score_losses_reward_the_best_mode(kind):
    from hgcrn_jax.config import TrainConfig
    from hgcrn_jax.model.losses import loss_fn

    B, A, K, F = 1, 1, 6, 5
    target = jnp.zeros((B, A, F, 2))
    traj = jnp.stack([jnp.full((F, 2), float(k + 1)) for k in range(K)])[None, None]  # k*=0
    batch = {
        "target": target,
        "target_valid": jnp.ones((B, A, F), bool),
        "agent_mask": jnp.ones((B, A), bool),
        "agent_valid": jnp.ones((B, 3, A), bool),
        "agent_type": jnp.zeros((B, A), jnp.int8),
    }
    cfg = TrainConfig(score_loss=kind, lambda_road=0.0)  # a batch without a map
    good = jnp.array([[[2.0, 0, 0, 0, 0, 0]]])
    bad = jnp.array([[[0, 2.0, 0, 0, 0, 0]]])
    lg = loss_fn(traj, good, batch, cfg)[1]["score"]
    lb = loss_fn(traj, bad, batch, cfg)[1]["score"]
    assert float(lg) < float(lb)
    if kind == "max_margin":
        assert float(lg) == 0.0  # margin satisfied


def test_a_device_without_agents_in_the_loss_does_not_dilute_the_global_loss():
    """across_devices weighs each device's terms by its agents: a device whose scenes hold
    no agent in the loss adds nothing (it used to count as one agent of zero loss)."""
    from hgcrn_jax.config import TrainConfig
    from hgcrn_jax.model.losses import across_devices, loss_fn

    B, A, K, F = 1, 2, 6, 5
    traj = jnp.stack([jnp.full((F, 2), float(k + 1)) for k in range(K)])[None, None]
    traj = jnp.repeat(traj, A, axis=1)

    def batch(mask):
        return {
            "target": jnp.zeros((B, A, F, 2)),
            "target_valid": jnp.ones((B, A, F), bool),
            "agent_mask": jnp.asarray([mask]),
            "agent_valid": jnp.ones((B, 3, A), bool),
            "agent_type": jnp.zeros((B, A), jnp.int8),
        }

    cfg = TrainConfig(lambda_road=0.0)
    scores = jnp.zeros((B, A, K))
    full, empty = (loss_fn(traj, scores, batch(m), cfg) for m in ([True, True], [False, False]))
    assert float(empty[1]["agents"]) == 0.0 and float(full[1]["agents"]) == 2.0
    parts = jax.tree.map(lambda a, b: jnp.stack([a, b]), full[1], empty[1])
    total, out = across_devices(jnp.stack([full[0], empty[0]]), parts, cfg)
    np.testing.assert_allclose(float(total), float(full[0]), rtol=1e-6)
    assert float(out["agents"]) == 2.0


def test_non_finite_loss_stops_with_the_step_and_no_checkpoint(tiny_processed, tmp_path):
    import json as _json
    import shutil as _shutil

    from hgcrn_jax.shards import read_manifest, read_shard, write_shard
    from hgcrn_jax.train_log import NonFiniteLossError
    from hgcrn_jax.training import train

    root = tmp_path / "data"
    for split in ("train", "val"):
        _shutil.copytree(tiny_processed / split, root / split)
    m = read_manifest(root / "train")
    for name in m["shards"]:
        arr = read_shard(root / "train" / name, SMALL.graph)
        arr["target"][:] = np.nan  # a corrupted input reaching the loss
        rows = [{k: v[i] for k, v in arr.items()} for i in range(len(arr["scenario_id"]))]
        m["checksums"][name] = write_shard(root / "train" / name, rows, SMALL.graph)
    (root / "train" / "manifest.json").write_text(_json.dumps(m))
    run = tmp_path / "run"
    with pytest.raises(NonFiniteLossError, match=r"step 1 \(epoch 1, batch 0\)"):
        train(SMALL, root, run, log=lambda *_: None)
    assert not any((run / "checkpoints").glob("[0-9]*")), "a NaN state was checkpointed"


@pytest.mark.parametrize(
    "switch",
    [
        "model.conv=homo",
        "model.dynamic=false",
        "model.recurrent=false",
        "model.motion_encoder=none",
        "model.num_gcm_layers=0",
        "model.remat=true",
        "model.gate=max",
        "model.decoder=paper",
        "model.decoder=lanes",
        "model.decoder=lanes model.lane_candidates=16",
        "model.decoder=kinematic",
        "model.decoder=worlds train.wta=scene",
        "model.local_motion=false",
    ],
)
def test_ablation_variants_run(trainer_and_data, switch):
    from hgcrn_jax.model.hgcrn import HGCRN

    _, data, budgets = trainer_and_data
    cfg = override(SMALL, switch.split())
    model = HGCRN(cfg.model, cfg.graph)
    batch = _batch(data, budgets)
    # op by op: no initialiser program to compile (a few seconds each, for 13 variants);
    # the forward pass is the compiled one
    params = model.init(jax.random.key(0), batch)
    traj, scores = jax.jit(model.apply)(params, batch)
    assert bool(jnp.all(jnp.isfinite(traj))) and bool(jnp.all(jnp.isfinite(scores)))
    p = params["params"]
    if switch == "model.dynamic=false":
        assert "static" in p and "encoder" not in p
    if switch == "model.recurrent=false":  # one GCM per snapshot: a leading P axis
        leaf = jax.tree.leaves(p["encoder"])[0]
        assert leaf.shape[0] == SMALL.graph.num_snapshots
    if switch == "model.motion_encoder=none":
        assert set(p["motion_encoder"]) == {"state_embed"}
    if switch == "model.num_gcm_layers=0":
        assert "encoder" not in p and "static" not in p
    if switch.startswith("model.decoder=lanes"):
        assert "lane_anchor" in p["decoder"]
    if switch == "model.decoder=kinematic":
        assert "extra_logit" in p["decoder"]["lane_anchor"]
    if switch.startswith("model.decoder=worlds"):  # one set of K scores per scene
        assert "world_head" in p["decoder"] and "score_head" not in p["decoder"]
        agents = np.asarray(batch["agent_mask"])
        s = np.asarray(scores)
        for b in range(s.shape[0]):
            mine = s[b][agents[b]]
            assert len(mine) > 1 and np.allclose(mine, mine[0])


def _count(tree) -> int:
    return sum(x.size for x in jax.tree.leaves(tree))


def test_the_non_recurrent_variant_has_p_times_the_gcm_parameters(trainer_and_data):
    from hgcrn_jax.model.hgcrn import HGCRN

    _, data, budgets = trainer_and_data
    batch = _batch(data, budgets)
    key = jax.random.key(0)  # the shapes are enough: traced, never compiled
    rec = jax.eval_shape(HGCRN(SMALL.model, SMALL.graph).init, key, batch)["params"]
    cfg = override(SMALL, ["model.recurrent=false"])
    non = jax.eval_shape(HGCRN(cfg.model, cfg.graph).init, key, batch)["params"]
    assert _count(non["encoder"]) == SMALL.graph.num_snapshots * _count(rec["encoder"])


def test_the_static_variant_ignores_earlier_topologies_and_runs_p_passes(trainer_and_data):
    from hgcrn_jax import schema
    from hgcrn_jax.model.hgcrn import HGCRN

    _, data, budgets = trainer_and_data
    cfg = override(SMALL, ["model.dynamic=false"])
    model = HGCRN(cfg.model, cfg.graph)
    batch = schema.model_inputs(_batch(data, budgets))
    params = model.init(jax.random.key(0), batch)
    (traj, _), inter = model.apply(params, batch, mutable=["intermediates"])
    states = np.asarray(inter["intermediates"]["agent_states"][0])
    P = SMALL.graph.num_snapshots
    assert states.shape[0] == P and not np.allclose(states[0], states[-1])  # P passes
    other = {k: np.array(v) for k, v in batch.items()}
    for f in ("e1_mask", "e3_mask"):
        other[f][:-1] = ~other[f][:-1]  # every earlier snapshot's topology changed
    traj2, _ = model.apply(params, other)
    np.testing.assert_array_equal(np.asarray(traj), np.asarray(traj2))
    other["e3_mask"][-1] = False  # the last snapshot's topology does count
    traj3, _ = model.apply(params, other)
    assert not np.allclose(np.asarray(traj), np.asarray(traj3))


def test_motion_only_sees_no_map_and_its_lane_goals_variant_does(trainer_and_data):
    """Table IV's first row (no GCM, the decoder without the lane pointer) forecasts the
    same whatever the lanes are; with the default decoder the lanes still reach it."""
    from hgcrn_jax import schema
    from hgcrn_jax.model.hgcrn import HGCRN

    _, data, budgets = trainer_and_data
    batch = schema.model_inputs(_batch(data, budgets))
    other = {k: np.array(v) for k, v in batch.items()}
    other["lane_feat"] = other["lane_feat"][:, ::-1] + 1.0  # other lanes, elsewhere
    other["lane_coord"] = other["lane_coord"][:, ::-1] + 5.0
    outputs = {}
    for decoder in ("anchored", "lanes"):
        cfg = override(SMALL, ["model.num_gcm_layers=0", f"model.decoder={decoder}"])
        model = HGCRN(cfg.model, cfg.graph)
        params = model.init(jax.random.key(0), batch)
        outputs[decoder] = [np.asarray(model.apply(params, b)[0]) for b in (batch, other)]
    np.testing.assert_array_equal(*outputs["anchored"])
    assert not np.allclose(*outputs["lanes"])


# --------------------------------------------------------- causality and masked recurrence


def test_labels_never_reach_the_model_and_snapshots_are_causal(trainer_and_data):
    from hgcrn_jax import schema

    trainer, data, budgets = trainer_and_data
    batch = _batch(data, budgets)
    assert "lane_rows" in schema.model_inputs(batch)  # a scene's own lanes, for the decoder
    assert not set(schema.LABELS) & set(schema.model_inputs(batch))
    state = trainer.init(batch)
    params = state["params"]
    traj, scores = trainer.predict(params, batch)
    # the future targets: changing them changes nothing the model computes
    fake = {**batch, "target": batch["target"] + 100.0, "target_valid": ~batch["target_valid"]}
    traj2, scores2 = trainer.predict(params, fake)
    np.testing.assert_array_equal(np.asarray(traj), np.asarray(traj2))
    np.testing.assert_array_equal(np.asarray(scores), np.asarray(scores2))

    # snapshot p + 1 (and later): the agent states H_1..H_p are unchanged
    def states(b):
        _, inter = trainer.model.apply(params, schema.model_inputs(b), mutable=["intermediates"])
        return np.asarray(inter["intermediates"]["agent_states"][0])

    p = 4
    late = {k: np.array(v) for k, v in batch.items()}
    late["agent_state"][:, p + 1 :] += 3.0
    late["agent_disp"][:, p + 1 :] *= -1.0
    late["e3_mask"][p + 1 :] = False
    h0, h1 = states(batch), states(late)
    np.testing.assert_array_equal(h0[: p + 1], h1[: p + 1])
    assert not np.allclose(h0[p + 1 :], h1[p + 1 :])


def test_motion_gru_keeps_its_state_where_an_agent_is_not_observed():
    from hgcrn_jax.model.motion import MotionEncoder

    P, N, d = 6, 2, 8
    rng = np.random.default_rng(0)
    state = jnp.asarray(rng.normal(size=(P, N, 6)), jnp.float32)
    disp = jnp.asarray(rng.normal(size=(P, N, 15)), jnp.float32)
    types = jnp.zeros((N,), jnp.int32)
    valid = np.ones((P, N), bool)
    valid[2:4, 0] = False  # agent 0 unseen in snapshots 2 and 3
    enc = MotionEncoder(d)
    params = enc.init(jax.random.key(0), state, types, disp, jnp.asarray(valid))
    m = np.asarray(enc.apply(params, state, types, disp, jnp.asarray(valid)))
    np.testing.assert_array_equal(m[2, 0], m[1, 0])
    np.testing.assert_array_equal(m[3, 0], m[1, 0])
    assert not np.allclose(m[4, 0], m[1, 0])
    # an agent that appears late starts from the same state however long it was absent
    late = np.zeros((P, N), bool)
    late[3:, 0] = True
    late[5:, 1] = True
    s2 = np.array(state)
    s2[5, 1], d2 = s2[3, 0], np.array(disp)
    d2[5, 1] = d2[3, 0]
    m2 = np.asarray(enc.apply(params, jnp.asarray(s2), types, jnp.asarray(d2), jnp.asarray(late)))
    np.testing.assert_allclose(m2[5, 1], m2[3, 0], rtol=1e-6, atol=1e-6)


# ----------------------------------------------------------- training: resume and failures


def _cfg(*extra):
    return override(SMALL, list(extra))


def test_resume_after_a_kill_during_epoch_end_validation(tiny_processed, tmp_path, monkeypatch):
    import json as _json

    import hgcrn_jax.training as training
    from hgcrn_jax.shards import read_manifest

    n = read_manifest(tiny_processed / "train")["count"]
    per_epoch = n // SMALL.train.batch_size
    cfg = _cfg(f"train.checkpoint_every={per_epoch}", "train.epochs=2")
    real = training.validate
    calls = []

    def killed_once(*a, **k):
        calls.append(1)
        if len(calls) == 1:  # the periodic checkpoint fell on the epoch's last batch
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(training, "validate", killed_once)
    run = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        training.train(cfg, tiny_processed, run, log=lambda *_: None)
    lines = []
    training.train(cfg, tiny_processed, run, log=lines.append)
    assert any("resumed from step" in x for x in lines)
    rows = [_json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2]
    assert all(isinstance(r["train_loss"], float) for r in rows)


def test_a_crash_while_saving_the_best_cannot_lose_it(tiny_processed, tmp_path):
    import json as _json
    import shutil as _shutil

    from hgcrn_jax.shards import read_manifest
    from hgcrn_jax.training import train

    per_epoch = read_manifest(tiny_processed / "train")["count"] // SMALL.train.batch_size
    cfg = _cfg("train.epochs=2", "train.checkpoint_every=1000")
    run = tmp_path / "run"
    train(cfg, tiny_processed, run, log=lambda *_: None, stop_after=per_epoch)
    # as a crash between recording a new best and writing it left things: latest says
    # "best = an unbeatable score", best/ holds nothing
    _shutil.rmtree(run / "best")
    for meta in (run / "checkpoints").glob("*/meta/metadata"):
        d = _json.loads(meta.read_text())
        meta.write_text(_json.dumps({**d, "best": -1.0}))
    train(cfg, tiny_processed, run, log=lambda *_: None)
    steps = [p.name for p in (run / "best").iterdir() if p.name.isdigit()]
    assert steps == [str(2 * per_epoch)], "the best checkpoint was not written again"


def test_the_temperature_is_fitted_for_the_best_checkpoint_once_finished(
    tiny_processed, tmp_path, monkeypatch
):
    import json as _json

    from hgcrn_jax import training
    from hgcrn_jax.shards import read_manifest

    per_epoch = read_manifest(tiny_processed / "train")["count"] // SMALL.train.batch_size
    real, calls = training.validate, []

    def worse_each_epoch(*args, **kwargs):  # epoch 1 stays the best
        res = real(*args, **kwargs)
        calls.append(1)
        res["model/focal"]["brier-minFDE@6"] = float(len(calls))
        return res

    monkeypatch.setattr(training, "validate", worse_each_epoch)
    cfg, run = _cfg("train.epochs=2", "train.checkpoint_every=1000"), tmp_path / "run"
    out = training.train(cfg, tiny_processed, run, log=lambda *_: None, stop_after=per_epoch)
    assert out["finished"] is False and not (run / "calibration.json").exists()
    training.train(cfg, tiny_processed, run, log=lambda *_: None)
    cal = _json.loads((run / "calibration.json").read_text())
    assert cal["checkpoint_step"] == per_epoch  # best/, not the latest (2 * per_epoch)
    final = _json.loads((run / "final_val_metrics.json").read_text())
    assert final["checkpoint_step"] == per_epoch
    # the top mode's risk temperature is fitted beside T, as a multiple of it
    from hgcrn_jax.calibration import TOP_MODE_FITTED_ON, TOP_MODE_TEMPERATURE_FACTORS

    factor = cal["top_mode_temperature"] / cal["temperature"]
    assert np.isclose(TOP_MODE_TEMPERATURE_FACTORS, factor).any()
    assert cal["top_mode_fitted_on"] == TOP_MODE_FITTED_ON
    assert final["top_mode_temperature"] == cal["top_mode_temperature"]
    assert set(final["as_eval"]) == set(final["calibrated"])


def test_a_calibration_from_before_the_top_mode_temperature_still_loads(tmp_path):
    import json as _json

    from hgcrn_jax.errors import CorruptFileError
    from hgcrn_jax.runs import load_calibration, write_temperature

    assert load_calibration(tmp_path) == (1.0, None)  # not calibrated yet
    write_temperature(tmp_path, 0.5, "val, even positions", 7)
    assert load_calibration(tmp_path) == (0.5, None)  # the risk weighed by the probabilities
    write_temperature(tmp_path, 0.5, "val, even positions", 7, 1.25)
    assert load_calibration(tmp_path) == (0.5, 1.25)
    (tmp_path / "calibration.json").write_text(_json.dumps({"top_mode_temperature": 2.0}))
    with pytest.raises(CorruptFileError, match="calibration.json: not a calibration"):
        load_calibration(tmp_path)


def test_stale_checkpoint_temporaries_are_removed(tiny_processed, tmp_path):
    from hgcrn_jax.training import train

    run = tmp_path / "run"
    cfg = _cfg("train.max_steps=2")
    train(cfg, tiny_processed, run, log=lambda *_: None, stop_after=1)
    stale = run / "checkpoints" / "7.orbax-checkpoint-tmp-1234"
    stale.mkdir()
    (stale / "partial").write_text("x")
    train(cfg, tiny_processed, run, log=lambda *_: None)
    assert not stale.exists()


def test_training_disk_full_is_one_error_naming_the_checkpoint(
    tiny_processed, tmp_path, monkeypatch
):
    import errno

    import orbax.checkpoint as ocp

    from hgcrn_jax.errors import OutputError
    from hgcrn_jax.training import train

    def full(self, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ocp.CheckpointManager, "save", full)
    run = tmp_path / "run"
    with pytest.raises(OutputError, match=r"checkpoints/2: cannot write the checkpoint \(No sp"):
        train(_cfg("train.max_steps=4"), tiny_processed, run, log=lambda *_: None)


def test_train_cli_errors_are_one_line(tmp_path, capsys):
    from hgcrn_jax.train import main

    assert main(["--data", str(tmp_path / "missing"), "--run-dir", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err == f"error: {tmp_path / 'missing'}: data directory does not exist\n"
    assert not (tmp_path / "r").exists()


def test_a_second_training_into_the_same_run_directory_is_refused(tmp_path):
    from hgcrn_jax.errors import OutputError
    from hgcrn_jax.runs import LOCK_FILE, run_lock

    run = tmp_path / "run"
    held = rf"pid {os.getpid()}\); wait for it to end"
    # a second open file description of the lock is another holder
    with run_lock(run), pytest.raises(OutputError, match=held), run_lock(run):
        pass
    with run_lock(run):  # released on exit
        pass
    # a holder killed with -9 leaves its lock file (and pid) behind: it blocks nothing
    code = (
        "import sys, time; from hgcrn_jax.runs import run_lock\n"
        "with run_lock(sys.argv[1]):\n    print('held', flush=True); time.sleep(600)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(run)], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline() == "held\n"
        other = rf"another training .*\(pid {proc.pid}\)"
        with pytest.raises(OutputError, match=other), run_lock(run):
            pass
    finally:
        proc.kill()
        proc.wait()
    assert (run / LOCK_FILE).read_text() == f"{proc.pid}\n"
    with run_lock(run):
        assert (run / LOCK_FILE).read_text() == f"{os.getpid()}\n"


@pytest.mark.parametrize("change", ["model.follow=none", "train.lr=0.0005"])
def test_a_run_is_resumed_under_another_ranking_and_refused_under_another_recipe(tmp_path, change):
    """model.top_mode is chosen at prediction time: a run trained under one ranking is
    resumed under another (its config.json then names it, for the report and eval), and
    its budgets are not fitted again; any other field is another run (model.follow
    enters the validation that picks the best checkpoint)."""
    from hgcrn_jax.batching import EdgeBudgets
    from hgcrn_jax.errors import SchemaMismatchError
    from hgcrn_jax.runs import BUDGETS_FILE, prepare_run, read_config

    run, then = tmp_path / "run", override(preset("tiny"), ["model.top_mode=straight_on"])
    fitted = []

    def fit():
        fitted.append(1)
        return EdgeBudgets(**{k: 8 for k in EdgeBudgets.__dataclass_fields__})

    budgets = prepare_run(run, then, fit)
    now = override(then, ["model.top_mode=platoon"])
    assert prepare_run(run, now, fit) == budgets and fitted == [1]
    assert read_config(run) == now
    written = (run / BUDGETS_FILE).read_text()
    other = override(now, [change])
    with pytest.raises(SchemaMismatchError, match="another configuration"):
        prepare_run(run, other, fit)
    assert read_config(run) == now and (run / BUDGETS_FILE).read_text() == written


def test_the_train_cli_refuses_a_run_directory_another_training_holds(
    tiny_processed, tmp_path, capsys
):
    from hgcrn_jax.runs import CONFIG_FILE, run_lock
    from hgcrn_jax.train import main

    run = tmp_path / "run"
    argv = ["--data", str(tiny_processed), "--run-dir", str(run), "--preset", "tiny"]
    argv += [*SMALL_GRAPH, "--set", "model.hidden=16", "--set", "train.batch_size=4"]
    with run_lock(run):
        assert main(argv) == 2
    err = capsys.readouterr().err
    assert err == (
        f"error: {run}: another training is writing this run directory (pid {os.getpid()}); "
        "wait for it to end or use another --run-dir\n"
    )
    assert not (run / CONFIG_FILE).exists()  # refused before it wrote anything


def test_calibration_is_fitted_and_reported_on_disjoint_halves(trainer_and_data, tmp_path):
    from hgcrn_jax.calibration import calibrate, calibration_halves

    fit, held = calibration_halves(9)
    assert not set(fit) & set(held) and sorted([*fit, *held]) == list(range(9))
    trainer, data, budgets = trainer_and_data
    state = trainer.init(_batch(data, budgets))
    res = calibrate(trainer.predict, state["params"], trainer.cfg, data, budgets, tmp_path, step=0)
    n = len(data["agent_mask"])
    assert res["fitted_on"].startswith("val, even") and res["reported_on"].startswith("val, odd")
    held_focal = int(data["agent_mask"][1::2, 0].sum())
    assert res["calibrated"]["model/focal"]["count"] <= held_focal < n


# ---------------------------------------------------------------- decoders and the loss


def test_anchored_decoder_starts_on_constant_velocity_in_each_agents_frame():
    """With its residual heads zeroed, the anchored decoder predicts constant velocity
    exactly, whatever way the agent faces: the anchor is each agent's own motion."""
    from hgcrn_jax.model.decoder import AnchoredDecoder
    from hgcrn_jax.model.graph_batch import COORD_SCALE

    d, K, F = 8, 3, 60
    dec = AnchoredDecoder(d, K, F)
    h = jnp.asarray(np.random.default_rng(0).normal(size=(2, d)), jnp.float32)
    ang = np.array([0.3, 2.0])
    speed = np.array([8.0, 3.0])
    state = np.zeros((2, 6), np.float32)
    state[:, :2] = np.array([[10.0, -5.0], [2.0, 7.0]]) * COORD_SCALE
    state[:, 2:4] = speed[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    state[:, 4:6] = np.stack([np.cos(ang), np.sin(ang)], -1)
    params = jax.jit(dec.init)(jax.random.key(0), h, jnp.asarray(state))
    zero = jax.tree.map(jnp.zeros_like, params)
    keep = {k: v for k, v in params["params"].items() if k not in ("goal_head", "reg_head")}
    zero["params"].update(keep)
    apply = jax.jit(dec.apply)  # one program for both parameter sets
    traj, scores = apply(zero, h, jnp.asarray(state))
    t = 0.1 * np.arange(1, F + 1)
    cv = state[:, None, :2] / COORD_SCALE + t[None, :, None] * state[:, None, 2:4]
    for k in range(K):
        np.testing.assert_allclose(np.asarray(traj[:, k]), cv, rtol=1e-5, atol=1e-4)
    assert scores.shape == (2, K)

    # a learned residual moves the modes apart, all from the same anchor
    full, _ = apply(params, h, jnp.asarray(state))
    spread = np.linalg.norm(np.asarray(full[:, :, -1]) - cv[:, None, -1], axis=-1)
    assert spread.max() > 0.1 and np.ptp(np.asarray(full[0, :, -1, 0])) > 0.01


def test_local_motion_features_turn_with_the_agent():
    from hgcrn_jax.model.motion import local_motion

    rng = np.random.default_rng(0)
    P, N, TAU = 3, 4, 5
    ang = rng.uniform(-np.pi, np.pi, (P, N))
    v = rng.normal(size=(P, N, 2))
    d = rng.normal(size=(P, N, TAU, 2))
    state = np.concatenate(
        [np.zeros((P, N, 2)), v, np.cos(ang)[..., None], np.sin(ang)[..., None]], -1
    )
    disp = np.concatenate([d, np.ones((P, N, TAU, 1))], -1).reshape(P, N, -1)
    vel, loc = local_motion(jnp.asarray(state), jnp.asarray(disp))
    turn = 1.1  # the whole scene turned: the agent-frame features stay the same
    c, s = np.cos(turn), np.sin(turn)
    rot = lambda x: np.stack([c * x[..., 0] - s * x[..., 1], s * x[..., 0] + c * x[..., 1]], -1)  # noqa: E731
    state2 = np.concatenate([np.zeros((P, N, 2)), rot(v), rot(state[..., 4:6])], -1)
    disp2 = np.concatenate([rot(d), np.ones((P, N, TAU, 1))], -1).reshape(P, N, -1)
    vel2, loc2 = local_motion(jnp.asarray(state2), jnp.asarray(disp2))
    np.testing.assert_allclose(np.asarray(vel2), np.asarray(vel), atol=1e-5)
    np.testing.assert_allclose(np.asarray(loc2), np.asarray(loc), atol=1e-5)
    # an agent heading +y moving +y has a purely forward velocity
    np.testing.assert_allclose(
        np.asarray(local_motion(jnp.asarray([[[0, 0, 0, 2.0, 0, 1.0]]]), jnp.zeros((1, 1, 15)))[0]),
        [[[2.0, 0.0]]],
        atol=1e-6,
    )


def test_static_objects_are_left_out_of_the_loss():
    from hgcrn_jax.model.losses import loss_fn
    from hgcrn_jax.scenario import OBJECT_TYPES

    B, A, K, F = 1, 2, 6, 60
    traj = jnp.zeros((B, A, K, F, 2))
    batch = {
        "target": jnp.ones((B, A, F, 2)).at[:, 1].set(50.0),  # agent 1 is far off
        "target_valid": jnp.ones((B, A, F), bool),
        "agent_mask": jnp.ones((B, A), bool),
        "agent_valid": jnp.ones((B, 10, A), bool),
        "agent_type": jnp.array([[0, OBJECT_TYPES.index("static")]], jnp.int8),
    }
    scores = jnp.zeros((B, A, K))
    no_map = replace(SMALL.train, lambda_road=0.0, lambda_road_path=0.0)  # a batch without a map
    dyn, p1 = loss_fn(traj, scores, batch, no_map)
    every, p2 = loss_fn(traj, scores, batch, replace(no_map, loss_agents="all"))
    assert float(p1["agents"]) == 1.0 and float(p2["agents"]) == 2.0
    assert float(every) > 10 * float(dyn)


def test_unknown_named_choices_are_refused_when_the_config_is_built():
    from hgcrn_jax.model import registry

    # named parts are checked against the registry (plugins may add to it) before a build
    with pytest.raises(ValueError, match="no decoder named 'mlp'"):
        registry.check(override(SMALL, ["model.decoder=mlp"]))
    with pytest.raises(ValueError, match="train.score_loss"):
        override(SMALL, ["train.score_loss=hinge"])


def test_the_road_term_judges_only_untrained_modes_within_the_lane_crop():
    from hgcrn_jax.model.losses import ROAD_MARGIN, road_loss

    lanes = jnp.stack([jnp.arange(0.0, 52.0, 2.0), jnp.zeros(26)], -1)  # a road along x
    P, E = 2, 26
    batch = {
        "e1": jnp.zeros((P, 2, E), jnp.int32).at[:, 1].set(jnp.arange(E)),  # agent 0 -> all
        "e1_mask": jnp.ones((P, E), bool),
        "lane_coord": lanes,
        "agent_slots": jnp.zeros((1,), jnp.int32),  # its one agent row is slot 0
        "agent_state": jnp.zeros((1, P, 1, 6)).at[..., 2].set(5.0),  # moving at 5 m/s
        "agent_type": jnp.zeros((1, 1), jnp.int8),  # a vehicle
    }
    goals = jnp.array([[40.0, 8.0], [20.0, 10.0], [0.0, 70.0]])  # k*, off by 10, far out
    traj = jnp.repeat(goals[:, None], 2, axis=1)[None, None]  # (1, 1, K=3, F=2, 2)
    w, k_star = jnp.ones((1, 1)), jnp.zeros((1, 1), jnp.int32)
    inside = float(road_loss(traj, batch, w, k_star, lane_radius=60.0))
    assert inside == pytest.approx(10.0 - ROAD_MARGIN)  # k* and the far goal are not judged
    everywhere = float(road_loss(traj, batch, w, k_star, lane_radius=float("inf")))
    assert everywhere == pytest.approx(((10.0 - ROAD_MARGIN) + (70.0 - ROAD_MARGIN)) / 2)
    parked = {**batch, "agent_state": jnp.zeros((1, P, 1, 6))}
    assert float(road_loss(traj, parked, w, k_star, lane_radius=60.0)) == 0.0


def test_the_path_road_term_judges_every_second_of_the_untrained_modes():
    from hgcrn_jax.model.losses import PATH_EVERY, PATH_MARGIN, road_path_loss_and_count

    # one lane piece of 100 m along x (mid (50, 0)); a vehicle moving at 5 m/s
    batch = {
        "lane_coord": jnp.array([[50.0, 0.0]]),
        "lane_feat": jnp.zeros((1, 8)).at[0, 2].set(100.0),
        "lane_rows": jnp.zeros((1, 1), jnp.int32),
        "agent_state": jnp.zeros((1, 2, 1, 6)).at[..., 2].set(5.0),
        "agent_type": jnp.zeros((1, 1), jnp.int8),
    }
    F = 3 * PATH_EVERY
    x = jnp.linspace(1.0, 30.0, F)
    on = jnp.stack([x, jnp.zeros(F)], -1)  # along the centerline
    # a mode that leaves the lane by 4 m at the middle point only (its goal on the lane):
    # the goal term does not see it
    bulge = on.at[2 * PATH_EVERY - 1, 1].set(4.0)
    beside = on.at[:, 1].set(1.0)  # within the lane's half width all along
    traj = jnp.stack([bulge, bulge, beside])[None, None]  # (1, 1, K=3, F, 2)
    w, k_star = jnp.ones((1, 1)), jnp.zeros((1, 1), jnp.int32)  # mode 0 is k*
    mean, count = road_path_loss_and_count(traj, batch, w, k_star, lane_radius=60.0)
    assert float(count) == 2 * 3  # modes 1 and 2, three points each
    assert float(mean) == pytest.approx((4.0 - PATH_MARGIN) / 6)
    # a point beyond the lane crop is not judged; a parked vehicle not at all
    _, near = road_path_loss_and_count(traj, batch, w, k_star, lane_radius=25.0)
    assert float(near) == 2 * 2
    parked = {**batch, "agent_state": jnp.zeros((1, 2, 1, 6))}
    assert float(road_path_loss_and_count(traj, parked, w, k_star, 60.0)[1]) == 0.0
    # the gradient pulls the bulge back towards the lane
    grad = jax.grad(lambda t: road_path_loss_and_count(t, batch, w, k_star, 60.0)[0])(traj)
    assert float(grad[0, 0, 1, 2 * PATH_EVERY - 1, 1]) > 0.0
    assert float(jnp.abs(grad[0, 0, 0]).sum()) == 0.0  # k* is left to the regression


def _braking_history(speed_now, accel, ang, P=10, tau=5):
    """Displacements (P, N, TAU * 3) of agents that brake steadily at ``accel`` to reach
    ``speed_now`` at the last step, heading ``ang`` (N,)."""
    from hgcrn_jax.scenario import STEP_S

    n = len(speed_now)
    steps = np.arange(P * tau) - (P * tau - 1)  # ..., -1, 0: step times in steps
    v = speed_now[:, None] + accel[:, None] * steps[None] * STEP_S  # (N, H) m/s
    d = v * STEP_S  # (N, H) metres per step along the heading
    xy = d[..., None] * np.stack([np.cos(ang), np.sin(ang)], -1)[:, None]  # (N, H, 2)
    disp = np.concatenate([xy, np.ones_like(xy[..., :1])], -1)  # with validity
    return disp.reshape(n, P, tau * 3).transpose(1, 0, 2).astype(np.float32)


def test_the_acceleration_is_read_from_the_history_along_the_heading():
    """``longitudinal_accel`` gives back a steady braking or accelerating history's rate at
    any heading, 0 where a step of the last two snapshots is unobserved, and clips rates
    no car reaches; ``kinematic_path`` stops a braking car at v^2 / 2a and holds it
    there, accelerates the other and leaves an agent moving backwards on its velocity."""
    from hgcrn_jax.model.decoder import ACCEL_RANGE, kinematic_path, longitudinal_accel

    ang = np.array([0.0, 2.5, -1.0, 0.7])
    accel = np.array([-2.0, -3.0, 1.5, -30.0])
    disp = _braking_history(np.array([8.0, 14.0, 5.0, 20.0]), accel, ang)
    head = jnp.asarray(np.stack([np.cos(ang), np.sin(ang)], -1), jnp.float32)
    got = np.asarray(longitudinal_accel(jnp.asarray(disp), head))
    np.testing.assert_allclose(got[:3], accel[:3], atol=1e-3)
    assert got[3] == ACCEL_RANGE[0]
    unseen = disp.copy()
    unseen[-2, 1, 2] = 0.0  # one step of agent 1's snapshot before the last
    assert float(longitudinal_accel(jnp.asarray(unseen), head)[1]) == 0.0

    t = jnp.asarray(0.1 * np.arange(1, 61), jnp.float32)
    v = jnp.asarray([[8.0, 0.5], [10.0, 0.0], [-2.0, 0.0]])
    path = np.asarray(kinematic_path(v, jnp.asarray([-2.0, 1.0, -2.0]), t))
    assert abs(path[0, -1, 0] - 8.0**2 / (2 * 2.0)) < 1e-3  # stopped at 16 m
    assert np.all(np.diff(path[0, :, 0]) >= -1e-6)  # and never reverses
    np.testing.assert_allclose(path[0, :, 1], 0.5 * np.asarray(t), rtol=1e-6)
    assert abs(path[1, -1, 0] - (10.0 * 6 + 0.5 * 36)) < 1e-3
    np.testing.assert_allclose(path[2, :, 0], -2.0 * np.asarray(t), rtol=1e-6)


def test_the_kinematic_decoder_starts_on_the_braking_path():
    """With its goal and residual heads zeroed, the kinematic decoder (without lane goals)
    puts every mode on the constant-acceleration path, stopping where a steadily braking
    car stops, where the anchored decoder would drive on at the current speed."""
    from hgcrn_jax.model.decoder import AnchoredDecoder
    from hgcrn_jax.model.graph_batch import COORD_SCALE

    d, K, F = 8, 3, 60
    ang = np.array([0.4, -2.0])
    speed, accel = np.array([10.0, 6.0]), np.array([-2.5, -2.0])
    state = np.zeros((2, 6), np.float32)
    state[:, :2] = np.array([[3.0, 1.0], [-4.0, 2.0]]) * COORD_SCALE
    state[:, 2:4] = speed[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    state[:, 4:6] = np.stack([np.cos(ang), np.sin(ang)], -1)
    disp = jnp.asarray(_braking_history(speed, accel, ang))
    h = jnp.asarray(np.random.default_rng(1).normal(size=(2, d)), jnp.float32)
    dec = AnchoredDecoder(d, K, F, kinematic=True)
    assert dec.reads_motion and not AnchoredDecoder(d, K, F).reads_motion
    params = dec.init(jax.random.key(0), h, jnp.asarray(state), disp=disp)
    zero = jax.tree.map(jnp.zeros_like, params)
    keep = {k: v for k, v in params["params"].items() if k not in ("goal_head", "reg_head")}
    zero["params"].update(keep)
    traj, _ = dec.apply(zero, h, jnp.asarray(state), disp=disp)
    stop = state[:, :2] / COORD_SCALE + (speed**2 / (2 * -accel))[:, None] * state[:, 4:6]
    for k in range(K):
        np.testing.assert_allclose(np.asarray(traj[:, k, -1]), stop, atol=2e-3)
    with pytest.raises(ValueError, match="displacements"):
        dec.apply(zero, h, jnp.asarray(state))


def test_the_worlds_decoder_needs_the_joint_loss():
    with pytest.raises(ValueError, match="train.wta=scene"):
        override(SMALL, ["model.decoder=worlds"])
    with pytest.raises(ValueError, match="train.wta"):
        override(SMALL, ["train.wta=world"])
    with pytest.raises(ValueError, match="needs train.wta=scene"):
        override(SMALL, ["train.lambda_marginal=0.5"])
    from hgcrn_jax.config import TrainConfig

    with pytest.raises(ValueError, match="needs train.wta=scene"):  # built by hand too
        TrainConfig(lambda_marginal=0.5)


def test_joint_winner_takes_all_trains_the_world_of_least_mean_error():
    """Two scored agents whose own best modes differ (0 and 1) and an unscored one: under
    train.wta=scene both scored agents train on the mode of least mean goal error over
    them (mode 1 here, though agent 0's own best is 0), the unscored agent keeps its own,
    and the score term is over the scored agents alone."""
    from hgcrn_jax.config import TrainConfig
    from hgcrn_jax.model.losses import joint_best, loss_fn

    K, F = 3, 4
    ends = np.array(
        [
            [[0.0, 0.0], [1.0, 0.0], [9.0, 0.0]],  # agent 0: mode 0 exact, mode 1 off by 1
            [[8.0, 0.0], [0.0, 0.0], [9.0, 0.0]],  # agent 1: mode 1 exact, mode 0 off by 8
            [[5.0, 0.0], [5.0, 0.0], [0.0, 0.0]],  # agent 2 (unscored): mode 2 exact
        ]
    )
    traj = np.repeat(ends[:, :, None], F, axis=2)[None].astype(np.float32)  # (1, 3, K, F, 2)
    batch = {
        "target": np.zeros((1, 3, F, 2), np.float32),
        "target_valid": np.ones((1, 3, F), bool),
        "agent_mask": np.ones((1, 3), bool),
        "agent_valid": np.ones((1, 2, 3), bool),
        "agent_type": np.zeros((1, 3), np.int32),
        "agent_scored": np.array([[True, True, False]]),
    }
    batch = {k: jnp.asarray(v) for k, v in batch.items()}
    from hgcrn_jax.model.losses import smooth_l1

    err = smooth_l1(jnp.asarray(traj)[..., -1, :]).sum(-1)  # (1, 3, K): target at 0
    own = jnp.argmin(err, -1)
    assert own.tolist() == [[0, 1, 2]]
    k, scored = joint_best(err, own, batch, jnp.ones((1, 3)))
    assert k.tolist() == [[1, 1, 2]] and scored.tolist() == [[1.0, 1.0, 0.0]]
    scores = jnp.zeros((1, 3, K))
    _, agent_parts = loss_fn(jnp.asarray(traj), scores, batch, TrainConfig(lambda_road=0))
    _, joint_parts = loss_fn(
        jnp.asarray(traj), scores, batch, TrainConfig(lambda_road=0, wta="scene")
    )
    assert float(agent_parts["goal"]) == pytest.approx(0.0, abs=1e-6)
    assert float(joint_parts["goal"]) == pytest.approx(float(smooth_l1(jnp.asarray(1.0))) / 3)
    assert float(joint_parts["score_count"]) == 2.0
    # with the per-agent terms beside the joint ones: each agent's own best mode as well
    from hgcrn_jax.model.losses import across_devices

    # (every target 0.25 m further on, so that even the agents' own best modes miss)
    batch = {**batch, "target": batch["target"].at[..., 0].set(0.25)}
    both = TrainConfig(lambda_road=0, wta="scene", lambda_marginal=0.5)
    total, parts = loss_fn(jnp.asarray(traj), scores, batch, both)
    _, agent_parts = loss_fn(jnp.asarray(traj), scores, batch, TrainConfig(lambda_road=0))
    _, joint_parts = loss_fn(
        jnp.asarray(traj), scores, batch, TrainConfig(lambda_road=0, wta="scene")
    )
    own_terms = float(agent_parts["goal"] + agent_parts["reg"])
    assert own_terms > 0.0
    assert float(parts["marginal"]) == pytest.approx(own_terms, abs=1e-6)
    assert float(total) == pytest.approx(float(joint_parts["loss"]) + 0.5 * own_terms)
    one = {k: v[None] for k, v in parts.items()}  # one device: the same loss
    assert float(across_devices(total[None], one, both)[0]) == pytest.approx(float(total))


def test_the_collision_term_keeps_actors_of_a_world_apart_as_the_truth_does():
    """Three actors walk in parallel, the truth 2 m apart; a fourth, unscored, agent
    stands on actor 0's path. Mode 0 (world 0) puts actors 0 and 1 0.5 m apart at every
    step: the term counts both of them, 0.5 m inside the 1 m at each step, and its
    gradient pushes them apart. Mode 1 keeps everyone where the truth is: nothing. Where
    the truth itself has two actors 0.5 m apart, the same forecast costs nothing, and
    the unscored agent never counts."""
    from hgcrn_jax.config import TrainConfig
    from hgcrn_jax.model.losses import collision_loss, loss_fn

    F = 5
    x = np.arange(1, F + 1, dtype=np.float32)
    truth = np.stack([np.stack([x, np.full(F, y, np.float32)], -1) for y in (0, 2, 4)])
    truth = np.concatenate([truth, np.zeros((1, F, 2), np.float32)])  # (4, F, 2)
    world0 = truth.copy()
    world0[1, :, 1] = 0.5  # actor 1 drifts to 0.5 m of actor 0
    world0[3] = truth[0]  # the unscored agent on actor 0's path
    traj = np.stack([world0, truth], axis=1)[None]  # (1, 4, K=2, F, 2)
    batch = {
        "target": truth[None],
        "target_valid": np.ones((1, 4, F), bool),
        "agent_mask": np.ones((1, 4), bool),
        "agent_valid": np.ones((1, 2, 4), bool),
        "agent_type": np.zeros((1, 4), np.int32),
        "agent_scored": np.array([[True, True, True, False]]),
    }
    batch = {k: jnp.asarray(v) for k, v in batch.items()}
    w = jnp.ones((1, 4))
    term, actors = collision_loss(jnp.asarray(traj), batch, w)
    # 2 ordered pairs (0-1, 1-0) x F steps x 0.5 m, over 3 actors x 2 worlds
    assert float(actors) == 3.0
    assert float(term) == pytest.approx(2 * F * 0.5 / 6, rel=1e-3)
    grad = jax.grad(lambda t: collision_loss(t, batch, w)[0])(jnp.asarray(traj))
    # actor 1 is above actor 0: lower loss with it further up and actor 0 further down
    assert float(grad[0, 1, 0, :, 1].sum()) < 0 < float(grad[0, 0, 0, :, 1].sum())
    assert float(jnp.abs(grad[0, :, 1]).max()) == 0.0  # the truthful world: no push
    assert float(jnp.abs(grad[0, 3]).max()) == 0.0  # the unscored agent: never judged
    near_truth = {**batch, "target": batch["target"].at[0, 1, :, 1].set(0.5)}
    assert float(collision_loss(jnp.asarray(traj), near_truth, w)[0]) == pytest.approx(0.0)
    cfg = TrainConfig(lambda_road=0, wta="scene", lambda_collision=2.0)
    total, parts = loss_fn(jnp.asarray(traj), jnp.zeros((1, 4, 2)), batch, cfg)
    _, without = loss_fn(
        jnp.asarray(traj), jnp.zeros((1, 4, 2)), batch, TrainConfig(lambda_road=0, wta="scene")
    )
    assert float(total) == pytest.approx(float(without["loss"]) + 2.0 * float(term), rel=1e-5)
    with pytest.raises(ValueError, match="needs train.wta=scene"):
        TrainConfig(lambda_collision=1.0)


def test_the_smooth_decoder_draws_smooth_paths_from_the_same_anchor():
    """The smooth decoder's residual lives in a Bernstein basis that vanishes at the
    start and at the goal: untrained, its paths bend gently where free per-step
    residuals zigzag, and with its heads zeroed it is constant velocity, as anchored is."""
    from hgcrn_jax.model.decoder import AnchoredDecoder, bernstein_interior
    from hgcrn_jax.model.registry import get

    d, K, F = 16, 6, 60
    basis = np.asarray(bernstein_interior(F, 8))
    assert basis.shape == (F - 1, 7) and np.all(basis > 0)
    # the interior polynomials with b_0 and b_n sum to one: the basis is Bernstein's
    s = np.arange(1, F) / F
    np.testing.assert_allclose(basis.sum(-1) + (1 - s) ** 8 + s**8, 1.0, atol=1e-6)

    rng = np.random.default_rng(1)
    h = jnp.asarray(rng.normal(size=(4, d)), jnp.float32)
    state = np.zeros((4, 6), np.float32)
    state[:, 2], state[:, 4] = 1.0, 1.0  # 1 m/s along +x
    smooth, free = get("decoder", "smooth")(d, K, F), AnchoredDecoder(d, K, F)
    ps = smooth.init(jax.random.key(0), h, jnp.asarray(state))
    pf = free.init(jax.random.key(0), h, jnp.asarray(state))
    ts, _ = smooth.apply(ps, h, jnp.asarray(state))
    tf, _ = free.apply(pf, h, jnp.asarray(state))

    def zigzag(traj):  # mean size of the second difference along the path, metres
        return float(np.abs(np.diff(np.asarray(traj), n=2, axis=2)).mean())

    assert zigzag(ts) * 5 < zigzag(tf)
    zero = jax.tree.map(jnp.zeros_like, ps)
    zero["params"].update(
        {k: v for k, v in ps["params"].items() if k not in ("goal_head", "reg_head")}
    )
    tz, _ = smooth.apply(zero, h, jnp.asarray(state))
    cv = 0.1 * np.arange(1, F + 1)[:, None] * np.array([1.0, 0.0])
    np.testing.assert_allclose(np.asarray(tz), np.broadcast_to(cv, tz.shape), atol=1e-4)


def _lane_scene(rng, B=2, A=3, L=5, d=8):
    """B scenes of A agents and L lane slots (the last slot of each empty), packed."""
    from hgcrn_jax.model.decoder import Lanes
    from hgcrn_jax.model.graph_batch import COORD_SCALE

    Nl = B * (L - 1)
    rows = np.full((B, L), Nl, np.int32)
    rows[:, : L - 1] = np.arange(Nl).reshape(B, L - 1)
    lanes = Lanes(
        h=jnp.asarray(rng.normal(size=(Nl, d)), jnp.float32),
        coord=jnp.asarray(rng.uniform(-50, 50, (Nl, 2)) * COORD_SCALE, jnp.float32),
        mask=jnp.ones((Nl,), bool),
        rows=jnp.asarray(rows),
    )
    ang = rng.uniform(-np.pi, np.pi, B * A)
    state = np.zeros((B * A, 6), np.float32)
    state[:, :2] = rng.uniform(-20, 20, (B * A, 2)) * COORD_SCALE
    state[:, 2:4] = rng.uniform(0, 10, (B * A, 1)) * np.stack([np.cos(ang), np.sin(ang)], -1)
    state[:, 4:6] = np.stack([np.cos(ang), np.sin(ang)], -1)
    h = jnp.asarray(rng.normal(size=(B * A, d)), jnp.float32)
    return h, jnp.asarray(state), lanes


def test_lane_goals_point_at_the_lanes_of_the_agents_own_scene():
    """The lanes decoder's untrained anchor, with the goal offsets zeroed and the width of
    its prior made huge, is the plain mean of the candidates: every lane node of the
    agent's own scene and its constant-velocity endpoint. Another scene's lanes and empty
    slots never count, and the anchor turns with the scene."""
    from hgcrn_jax.model.graph_batch import COORD_SCALE
    from hgcrn_jax.model.registry import get

    rng = np.random.default_rng(3)
    B, A, L, d, K, F = 2, 3, 5, 8, 4, 60
    h, state, lanes = _lane_scene(rng, B, A, L, d)
    dec = get("decoder", "lanes")(d, K, F)
    assert dec.reads_lanes and not get("decoder", "anchored")(d, K, F).reads_lanes
    params = dec.init(jax.random.key(0), h, state, lanes)
    p = jax.tree.map(lambda x: x, params)
    p["params"]["goal_head"] = jax.tree.map(jnp.zeros_like, p["params"]["goal_head"])
    p["params"]["lane_anchor"]["log_width"] = jnp.full((K,), 20.0)  # a flat prior
    traj, _ = dec.apply(p, h, state, lanes)
    s = np.asarray(state)
    xy = np.asarray(lanes.coord).reshape(B, L - 1, 2) / COORD_SCALE
    cv_end = s[:, :2] / COORD_SCALE + 6.0 * s[:, 2:4]
    want = (xy.repeat(A, 0).sum(1) + cv_end) / L  # L - 1 lane nodes and the CV endpoint
    for k in range(K):
        np.testing.assert_allclose(np.asarray(traj[:, k, -1]), want, atol=1e-3)

    # another scene's lanes do not move an agent's forecast; its own do
    traj, _ = dec.apply(params, h, state, lanes)
    moved = lanes._replace(coord=lanes.coord.at[L - 1 :].add(3.0))  # scene 1's nodes
    t2, _ = dec.apply(params, h, state, moved)
    np.testing.assert_array_equal(np.asarray(t2[:A]), np.asarray(traj[:A]))
    assert not np.allclose(np.asarray(t2[A:]), np.asarray(traj[A:]))

    # the prior alone (offsets zeroed, 10 m width): the goals sit near the CV endpoint,
    # pulled towards the lane nodes near it, and turn with the scene (agents, velocities,
    # headings and lanes turned together)
    p = jax.tree.map(lambda x: x, params)
    p["params"]["goal_head"] = jax.tree.map(jnp.zeros_like, p["params"]["goal_head"])
    goals = np.asarray(dec.apply(p, h, state, lanes)[0][:, :, -1])
    c, sn = np.cos(0.7), np.sin(0.7)
    rot = lambda v: np.stack([c * v[..., 0] - sn * v[..., 1], sn * v[..., 0] + c * v[..., 1]], -1)  # noqa: E731
    s2 = s.copy()
    for sl in (slice(0, 2), slice(2, 4), slice(4, 6)):
        s2[:, sl] = rot(s[:, sl])
    turned = lanes._replace(coord=jnp.asarray(rot(np.asarray(lanes.coord)), jnp.float32))
    g3 = np.asarray(dec.apply(p, h, jnp.asarray(s2), turned)[0][:, :, -1])
    np.testing.assert_allclose(g3, rot(goals), atol=1e-3)
    # each goal is the prior-weighted mean of its scene's candidates
    cand = np.concatenate([xy.repeat(A, 0), cv_end[:, None]], 1)  # (B*A, L, 2)
    logit = -np.sum((cand - cv_end[:, None]) ** 2, -1) / (2 * 10.0**2)
    w = np.exp(logit - logit.max(1, keepdims=True))
    w /= w.sum(1, keepdims=True)
    np.testing.assert_allclose(goals[:, 0], np.einsum("nl,nlc->nc", w, cand), atol=1e-3)


def test_lane_candidates_keep_the_real_nodes_nearest_the_cv_endpoint():
    """model.lane_candidates=C: with a flat prior and the goal offsets zeroed, each anchor
    is the plain mean of the C real lane nodes of its scene nearest its constant-velocity
    endpoint and that endpoint (an empty or masked node is never one of them); with C at
    least the scene's count of real nodes the forecast is that of every node (C = 0)."""
    from hgcrn_jax.model.graph_batch import COORD_SCALE
    from hgcrn_jax.model.registry import get

    rng = np.random.default_rng(5)
    B, A, L, d, K, F, C = 2, 3, 9, 8, 2, 60, 3
    h, state, lanes = _lane_scene(rng, B, A, L, d)
    lanes = lanes._replace(mask=lanes.mask.at[0].set(False))  # scene 0's first node
    dec = get("decoder", "lanes")(d, K, F)
    params = dec.init(jax.random.key(0), h, state, lanes)
    p = jax.tree.map(lambda x: x, params)
    p["params"]["goal_head"] = jax.tree.map(jnp.zeros_like, p["params"]["goal_head"])
    p["params"]["lane_anchor"]["log_width"] = jnp.full((K,), 20.0)  # a flat prior
    traj, _ = dec.apply(p, h, state, lanes._replace(candidates=C))
    s = np.asarray(state)
    xy = np.asarray(lanes.coord).reshape(B, L - 1, 2) / COORD_SCALE
    real = np.asarray(lanes.mask).reshape(B, L - 1)
    cv_end = s[:, :2] / COORD_SCALE + 6.0 * s[:, 2:4]
    for n in range(B * A):
        nodes = xy[n // A][real[n // A]]
        near = nodes[np.argsort(np.linalg.norm(nodes - cv_end[n], axis=-1))[:C]]
        want = (near.sum(0) + cv_end[n]) / (C + 1)
        np.testing.assert_allclose(np.asarray(traj[n, :, -1]), [want] * K, atol=1e-3)
    # every real node kept: the same forecast as the unrestricted pointer, trained weights
    trained = jax.tree.map(lambda x: x + 0.1 * jnp.ones_like(x), params)
    full, full_s = dec.apply(trained, h, state, lanes)
    some, some_s = dec.apply(trained, h, state, lanes._replace(candidates=L - 1))
    np.testing.assert_allclose(np.asarray(some), np.asarray(full), atol=1e-4)
    np.testing.assert_allclose(np.asarray(some_s), np.asarray(full_s), atol=1e-4)
    with pytest.raises(ValueError, match="model.lane_candidates=-1 must be >= 0"):
        override(SMALL, ["model.lane_candidates=-1"])


def test_switches_a_variant_would_ignore_are_refused():
    with pytest.raises(ValueError, match="model.recurrent=false needs model.dynamic=true"):
        override(SMALL, ["model.dynamic=false", "model.recurrent=false"])
    with pytest.raises(ValueError, match="model.gate='max' has no snapshot to gate"):
        override(SMALL, ["model.num_gcm_layers=0", "model.gate=max"])
    with pytest.raises(ValueError, match="num_gcm_layers=0 has no GCM"):
        override(SMALL, ["model.num_gcm_layers=0", "model.dynamic=false"])


def test_a_bfloat16_step_runs_and_keeps_the_float32_loss(trainer_and_data):
    """model.dtype=bfloat16: the same parameters give a loss within 3% of float32's on a
    fixed batch (stated tolerance: bf16 keeps 8 bits of mantissa, the encoder's rounding
    moves the forecast by centimetres), the matmuls of the step are bf16, and parameters,
    optimizer state and the outputs stay float32."""
    from hgcrn_jax.config import override
    from hgcrn_jax.train_step import Trainer

    trainer, data, budgets = trainer_and_data
    batch = _batch(data, budgets)
    half = Trainer(override(SMALL, ["model.dtype=bfloat16"]), 100)
    state = trainer.init(batch)
    s16 = jax.tree.map(jnp.array, state)
    _, p32 = trainer.train_step(jax.tree.map(jnp.array, state), batch)
    s16, p16 = half.train_step(s16, batch)
    l32, l16 = float(p32["loss"]), float(p16["loss"])
    assert np.isfinite(l16) and abs(l16 - l32) < 0.03 * abs(l32), (l16, l32)
    assert {x.dtype for x in jax.tree.leaves(s16["params"])} == {jnp.dtype("float32")}
    assert {x.dtype for x in jax.tree.leaves(s16["opt_state"]) if x.ndim} == {jnp.dtype("float32")}
    traj, scores = half.predict(s16["params"], batch)
    assert traj.dtype == scores.dtype == jnp.float32
    dots = [
        x for x in half.train_step.lower(s16, batch).as_text().splitlines() if "dot_general" in x
    ]
    # the encoder's matmuls (most of them) in bf16; the decoder's stay float32
    assert sum("xbf16>" in x for x in dots) > len(dots) / 2, len(dots)
