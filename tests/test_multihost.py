"""Multi-host training: two processes on localhost joined by ``jax.distributed`` (CPU
backend, gloo collectives), one device each, in one mesh. The step over the two processes
equals the one-device step on the same global batch; a streamed two-process run with
orbax checkpoints stops, resumes and ends with the parameters of an uninterrupted one."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
from conftest import TEST_XLA_FLAGS

from hgcrn_jax.checkpoints import checkpoint_managers, close, restore
from hgcrn_jax.distributed import Cluster
from hgcrn_jax.errors import InputError
from hgcrn_jax.runs import load_model as load_trained
from hgcrn_jax.runs import load_run_config
from hgcrn_jax.shards import process_shards
from hgcrn_jax.train_step import Trainer
from hgcrn_jax.trained import empty_batch as dummy_batch

WORKER = """
import json, sys
from hgcrn_jax.hostenv import use_xla_flags
use_xla_flags()  # XLA's CPU flags, as the entry points set them
from dataclasses import replace
from pathlib import Path
import jax, numpy as np
from hgcrn_jax import distributed
from hgcrn_jax.distributed import Cluster

port, me, data, runs = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3]), Path(sys.argv[4])
# the three runs compile the same programs: reuse them (the test's time, not its subject)
jax.config.update("jax_compilation_cache_dir", str(runs / "xla-cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
distributed.initialize(Cluster(f"127.0.0.1:{port}", 2, me))
assert jax.process_count() == 2 and jax.device_count() == 2 and jax.local_device_count() == 1

from hgcrn_jax.config import override
from hgcrn_jax.configs import preset
from hgcrn_jax.batching import full_budgets, pack, take
from hgcrn_jax.runs import read_budgets
from hgcrn_jax.shards import load_split
from hgcrn_jax.train_step import Trainer
from hgcrn_jax.training import train

from hgcrn_jax.configs.tiny import LANE_60
cfg = override(preset("tiny"), [*LANE_60, "model.hidden=16", "model.num_gcm_layers=1",
                                "train.batch_size=4", "train.warmup_steps=2"])
run_cfg = override(cfg, ["train.epochs=3", "train.max_steps=2", "train.checkpoint_every=2",
                         "train.input=stream"])
log = []
# first a run stopped after its first step (mid-epoch), then the equivalence on that run's
# budgets and length: its two-device step is the program train() compiled (the test's
# time, not its subject)
assert train(run_cfg, data, runs / "resumed", log=log.append, stop_after=1)["step"] == 1
rows = load_split(data / "train", cfg.graph, cfg.graph_hash())
one, two = full_budgets(rows, 4), read_budgets(runs / "resumed")
assert two.devices == 2 and two.batch_size == 2
t2 = Trainer(run_cfg, 2, 2)
t1 = Trainer(run_cfg, 2, 1) if me == 0 else None  # the one-device reference: process 0's
s2 = t2.init(pack(take(rows, np.arange(2)), two))
host = jax.tree.map(np.asarray, distributed.local_copy(s2))
losses, diffs = [], []
for i in range(2):  # global batch i: scenes 4i..4i+3 (mod the split); this process packs two
    scenes = np.arange(4 * i, 4 * i + 4) % len(rows["agent_mask"])
    mine = pack(take(rows, scenes[2 * me : 2 * me + 2]), two)
    assert not np.asarray(mine["overflow"]).any()  # the fitted budgets hold both scenes
    s2, p2 = t2.step(t2.place(host), t2.put(mine))
    if me == 0:
        b1 = pack(take(rows, scenes), one)
        s1, p1 = t1.train_step(jax.device_put(host, jax.local_devices()[0]), b1)
        h = jax.tree.leaves(host["params"])
        u1, u2 = (np.concatenate([(np.asarray(x) - y).ravel()
                                  for x, y in zip(jax.tree.leaves(t), h)])
                  for t in (s1["params"], distributed.local_copy(s2["params"])))
        n1 = float(np.linalg.norm(u1))  # the update's relative difference (test_parallel)
        diffs.append(float(np.linalg.norm(u2 - u1)) / n1 if n1 else float(np.linalg.norm(u2) > 0))
        losses.append([float(p1["loss"]), float(distributed.local_copy(p2["loss"]))])
    host = jax.tree.map(np.asarray, distributed.local_copy(s2))

train(run_cfg, data, runs / "resumed", log=log.append)
train(run_cfg, data, runs / "straight", log=lambda *_: None)
if me == 0:
    print(json.dumps({"losses": losses, "param_diff": max(diffs), "log": log}))
"""


def _latest(run: Path) -> dict:
    """The latest checkpoint's state of a run (load_trained restores the best)."""
    cfg, budgets = load_run_config(run)
    like = Trainer(cfg, 1).init(dummy_batch(cfg, budgets))
    latest, best = checkpoint_managers(run, writable=False)
    try:
        return restore(latest, jax.tree.map(ocp.utils.to_shape_dtype_struct, like))[0]
    finally:
        close(latest, best)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _two_processes(script: str, args, timeout: float) -> tuple[list, list[tuple[str, str]]]:
    """Run ``script`` as processes 0 and 1 of a two-process job on a free port (argv:
    port, process id, then ``args(i)``), one CPU device each and no JAX_* variables of
    ours; return the processes and their (stdout, stderr)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env = {**env, "XLA_FLAGS": f"--xla_force_host_platform_device_count=1 {TEST_XLA_FLAGS}"}
    port = str(_free_port())
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", script, port, str(i), *args(i)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for i in (0, 1)
    ]
    try:
        outs = [p.communicate(timeout=timeout) for p in procs]
    finally:
        for p in procs:
            p.kill()
    return procs, outs


def test_two_processes_train_like_one_device_and_resume(tiny_processed, tmp_path):
    args = [str(tiny_processed), str(tmp_path)]
    # a hang guard, not a speed target
    procs, outs = _two_processes(WORKER, lambda i: args, timeout=1500)
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    res = json.loads(next(x for x in outs[0][0].splitlines() if x.startswith('{"losses"')))
    losses = np.array(res["losses"])  # (2, 2): one device, two processes
    np.testing.assert_allclose(losses[:, 1], losses[:, 0], rtol=1e-5)
    assert res["param_diff"] < 1e-2  # each step's update, as in test_parallel
    assert any("resumed from step 1" in line for line in res["log"])
    # the two-process checkpoints restore in this single process, as eval loads them
    a, b = (_latest(tmp_path / r) for r in ("resumed", "straight"))
    assert int(a["step"]) == int(b["step"]) == 2
    assert load_trained(tmp_path / "resumed").checkpoint["kind"] == "best"
    diff = max(
        float(np.abs(np.asarray(x) - np.asarray(y)).max())
        for x, y in zip(jax.tree.leaves(a["params"]), jax.tree.leaves(b["params"]))
    )
    assert diff < 1e-6  # resumed mid-epoch (2 scenes per process and step: 2 steps an epoch)
    # the primary process alone wrote the run's log: one line per validation
    lines = (tmp_path / "resumed" / "log.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == [1, 2]
    assert json.loads((tmp_path / "resumed" / "edge_budgets.json").read_text())["devices"] == 2
    # the other process printed nothing (gloo itself says it connected)
    assert [x for x in outs[1][0].splitlines() if not x.startswith("[Gloo]")] == []


def test_cluster_from_flags_and_environment():
    env = {"JAX_COORDINATOR_ADDRESS": "h0:1234", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "3"}
    assert Cluster.from_args(env=env) == Cluster("h0:1234", 4, 3)
    assert Cluster.from_args("h1:99", 2, 0, env=env) == Cluster("h1:99", 2, 0)  # flags first
    assert not Cluster.from_args(env={}).distributed
    assert Cluster.from_args("auto", env={}).coordinator == "auto"
    with pytest.raises(InputError, match="--num-processes"):
        Cluster.from_args("h0:1", env={})
    with pytest.raises(InputError, match="not in 0..1"):
        Cluster.from_args("h0:1", 2, 2, env={})
    with pytest.raises(InputError, match="JAX_NUM_PROCESSES"):
        Cluster.from_args(env={"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "x"})
    with pytest.raises(InputError, match="coordinator"):
        Cluster.from_args(None, 2, 0, env={})


def test_process_shards_are_disjoint_and_cover_the_split():
    names = [f"shard_{i:05d}.npz" for i in range(7)]
    parts = [process_shards(names, i, 3) for i in range(3)]
    assert sorted(sum(parts, [])) == names
    assert all(not set(a) & set(b) for a in parts for b in parts if a is not b)
    assert process_shards(names) == names


def test_train_cli_refuses_half_a_cluster(tmp_path, capsys):
    from hgcrn_jax.train import main

    rc = main(["--data", str(tmp_path), "--coordinator", "h0:1", "--num-processes", "2"])
    assert rc == 2
    assert "--process-id" in capsys.readouterr().err
    assert not Path(tmp_path / "runs").exists()


@pytest.mark.parametrize("mode", ["memory", "stream"])
def test_every_process_takes_the_same_steps_over_its_own_shards(tiny_processed, mode):
    from conftest import SMALL

    from hgcrn_jax.batching import fit_edge_budgets
    from hgcrn_jax.config import override
    from hgcrn_jax.input_pipeline import TrainData

    cfg = override(SMALL, [f"train.input={mode}"])
    split = tiny_processed / "train"
    parts = [TrainData.open(split, cfg, i, 2) for i in (0, 1)]
    steps = {p.per_epoch(2) for p in parts}
    assert len(steps) == 1  # the same on both: the fewest either's shards fill
    n = steps.pop()
    assert n == min(p.num_scenarios for p in parts) // 2 and n > 0
    budgets = fit_edge_budgets(parts[0].fit_sample(), 2)
    ids = []
    for p in parts:
        got = list(p.batches(budgets, 0, 0, stop=n))
        assert [i for i, _ in got] == list(range(n))
        # a scene by its focal agent's future (the scenario ids stay on the host)
        ids.append({b["target"][j, 0].tobytes() for _, b in got for j in range(2)})
    assert not ids[0] & ids[1]  # each scene on one process only
    # the budgets are fitted on the same scenes whichever process fits them
    np.testing.assert_array_equal(
        parts[0].fit_sample()["scenario_id"], parts[1].fit_sample()["scenario_id"]
    )


def _listening(port: int) -> set[str]:
    """The local addresses listening on TCP ``port`` (/proc/net/tcp and tcp6; an IPv6
    socket's IPv4-mapped address as the IPv4 one)."""
    import ipaddress

    out = set()
    for name in ("tcp", "tcp6"):
        path = Path("/proc/net") / name
        for line in path.read_text().splitlines()[1:] if path.exists() else []:
            fields = line.split()
            ip, p = fields[1].split(":")
            if fields[3] == "0A" and int(p, 16) == port:  # 0A: LISTEN
                raw = bytes.fromhex(ip)  # 32-bit words in host (little-endian) order
                addr = ipaddress.ip_address(
                    b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
                )
                out.add(str(getattr(addr, "ipv4_mapped", None) or addr))
    return out


def test_the_coordinator_binds_to_the_address_given(monkeypatch):
    from hgcrn_jax import distributed

    calls = []
    monkeypatch.setattr(jax.distributed, "initialize", lambda *a, **k: calls.append((a, k)))
    monkeypatch.setattr(jax.config, "update", lambda *a: None)  # no gloo in this process
    monkeypatch.setattr(distributed, "_STATE", {"joined": False, "lost": False})
    distributed.initialize(Cluster("127.0.0.1:1234", 2, 0))
    assert calls[-1] == (("127.0.0.1:1234",), calls[-1][1])
    assert calls[-1][1]["coordinator_bind_address"] == "127.0.0.1:1234"
    # JAX's own variable binds it elsewhere
    env = {"JAX_COORDINATOR_BIND_ADDRESS": "10.0.0.1:1"}
    distributed.initialize(Cluster.from_args("h0:1", 2, 1, env=env))
    assert calls[-1][1]["coordinator_bind_address"] == "10.0.0.1:1"
    # auto: the address JAX detects (here a SLURM job's first node) is the one bound
    for k in ("KUBERNETES_SERVICE_HOST", "OMPI_MCA_orte_hnp_uri", "JAX_COORDINATOR_PORT"):
        monkeypatch.delenv(k, raising=False)
    slurm = {"SLURM_JOB_ID": "4096", "SLURM_STEP_NODELIST": "node[001-004]", "SLURM_NTASKS": "4"}
    for k, v in {**slurm, "SLURM_PROCID": "2", "SLURM_LOCALID": "0"}.items():
        monkeypatch.setenv(k, v)
    distributed.initialize(Cluster("auto"))
    (address,), kw = calls[-1]
    assert address == kw["coordinator_bind_address"] == "node001:61440"
    assert (kw["num_processes"], kw["process_id"]) == (4, 2)


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads /proc/net/tcp")
def test_the_coordinator_listens_on_loopback_only(tmp_path):
    """Process 0 of a job whose others never come: while it waits, its coordinator port
    listens on 127.0.0.1, not on every interface."""
    import time

    port = _free_port()
    code = (
        "from hgcrn_jax import distributed\n"
        f"distributed.initialize(distributed.Cluster('127.0.0.1:{port}', 2, 0))\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stderr=subprocess.DEVNULL)
    try:
        for _ in range(600):
            if (seen := _listening(port)) or proc.poll() is not None:
                break
            time.sleep(0.1)
    finally:
        proc.kill()
        proc.wait()
    assert seen == {"127.0.0.1"}  # JAX's default is :: (every interface)


LOSER = """
import os, sys
from hgcrn_jax import distributed
from hgcrn_jax import train as cli

port, me, gone, data = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]


def steps(cfg, data_root, run, log=print, stop_after=0):  # a collective each step
    for i in range(100):
        if me == gone and i == 2:
            os._exit(0)  # killed: no goodbye to the job
        distributed.barrier(f"step{i}")
    return {}


cli.train = steps
argv = ["--data", data, "--run-dir", os.path.join(data, "run"), "--coordinator",
        f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(me)]
distributed.end(cli.main(argv))
"""


@pytest.mark.parametrize("gone", [1, 0])
def test_a_lost_process_ends_the_others_with_one_line(tmp_path, gone):
    """A process of a two-process job is killed between collectives (process 0: the
    coordinator itself): the other says so in one line naming itself and exits 2 at once,
    not with JAX's raw error and its shutdown's fatal abort minutes later."""
    other = 1 - gone
    procs, outs = _two_processes(LOSER, lambda i: [str(gone), str(tmp_path)], timeout=90)
    assert procs[gone].returncode == 0
    err = outs[other][1]
    assert procs[other].returncode == 2, err[-3000:]
    lines = [x for x in err.splitlines() if x.startswith("error:")]
    assert len(lines) == 1 and lines[0].startswith(f"error: process {other} of 2: the job lost ")
    assert "Traceback" not in err and "Check failure" not in err


def test_runtime_errors_of_a_job_become_one_line_naming_the_processes(
    tmp_path, monkeypatch, capsys
):
    """What the runtime raises when a peer stops (its heartbeats, here raised by hand: a
    real one takes JAX's 100 s heartbeat timeout), and when a process cannot join."""
    from hgcrn_jax import distributed
    from hgcrn_jax import train as cli

    monkeypatch.setattr(distributed, "_STATE", {"joined": False, "lost": False})
    monkeypatch.setattr(jax.config, "update", lambda *a: None)
    monkeypatch.setattr(jax.distributed, "initialize", lambda *a, **k: None)
    monkeypatch.setattr(jax, "process_count", lambda: 3)
    argv = ["--data", str(tmp_path), "--run-dir", str(tmp_path / "run")]
    argv += ["--coordinator", "127.0.0.1:1", "--num-processes", "3", "--process-id", "0"]
    heartbeats = (
        "UNAVAILABLE: The following tasks are unhealthy (stopped sending heartbeats):\n"
        "/job:jax_worker/replica:0/task:2\nThe tasks have crashed."
    )

    def fails(err):
        def train(*a, **k):
            raise err

        return train

    monkeypatch.setattr(cli, "train", fails(jax.errors.JaxRuntimeError(heartbeats)))
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err == (
        "error: process 0 of 3: the job lost process 2: UNAVAILABLE: The following tasks "
        "are unhealthy (stopped sending heartbeats):\n"
    )
    assert distributed._STATE["lost"]  # end() exits without JAX's shutdown
    # a runtime error that is not a lost process stays what it is
    oom = jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory")
    monkeypatch.setattr(cli, "train", fails(oom))
    with pytest.raises(jax.errors.JaxRuntimeError, match="Out of memory"):
        cli.main(argv)
    # a process that cannot join: one line naming it
    monkeypatch.setattr(distributed, "_STATE", {"joined": False, "lost": False})
    timeout = jax.errors.JaxRuntimeError("DEADLINE_EXCEEDED: Barrier timed out.\nmore")

    def cannot_join(*a, **k):
        raise timeout

    monkeypatch.setattr(jax.distributed, "initialize", cannot_join)
    assert cli.main([*argv[:-1], "1"]) == 2
    assert capsys.readouterr().err == (
        "error: --coordinator: 127.0.0.1:1: process 1 of 3 could not join "
        "(DEADLINE_EXCEEDED: Barrier timed out.)\n"
    )
    assert distributed._STATE["lost"]
