"""Data parallelism over a ``data`` mesh axis, on 2 CPU devices in a subprocess
(``--xla_force_host_platform_device_count=2``): the same global batch gives the same
loss and parameters as on one device."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
from conftest import TEST_XLA_FLAGS

SCRIPT = """
import json, sys
from hgcrn_jax.hostenv import use_xla_flags
use_xla_flags()  # XLA's CPU flags, as the entry points set them
from dataclasses import replace
from pathlib import Path
import jax, numpy as np
from hgcrn_jax.config import override
from hgcrn_jax.configs import preset
from hgcrn_jax.batching import full_budgets, pack, take, train_batches
from hgcrn_jax.shards import load_split
from hgcrn_jax.train_step import Trainer

assert jax.local_device_count() == 2


def update_diff(before, a, b):
    # |u_b - u_a| / |u_a| of the two parameter updates from `before` (L2 over every
    # parameter; 0 where both are zero, as at the warm-up's first step)
    h = jax.tree.leaves(before)
    ua, ub = (np.concatenate([(np.asarray(x) - y).ravel() for x, y in zip(jax.tree.leaves(t), h)])
              for t in (a, b))
    na = float(np.linalg.norm(ua))
    return float(np.linalg.norm(ub - ua)) / na if na else float(np.linalg.norm(ub) > 0)

from hgcrn_jax.configs.tiny import LANE_60
cfg = override(preset("tiny"), [*LANE_60, "model.hidden=16", "model.num_gcm_layers=1",
                                "train.batch_size=4", "train.warmup_steps=2"])
data = load_split(Path(sys.argv[1]), cfg.graph, cfg.graph_hash())
one, two = full_budgets(data, 4), replace(full_budgets(data, 2), devices=2)
t1, t2 = Trainer(cfg, 100, 1), Trainer(cfg, 100, 2)
s1 = t1.init(pack(take(data, np.arange(4)), one))
s2 = t2.init(pack(take(data, np.arange(2)), two))
same_init = max(float(np.abs(np.asarray(a) - np.asarray(b)).max())
                for a, b in zip(jax.tree.leaves(s1["params"]), jax.tree.leaves(s2["params"])))
# each of 8 steps from the same parameters on both (a free-running pair drifts apart
# once float rounding flips a discrete choice, the best mode k*, somewhere)
losses, diffs, steps, epoch = [], [], 0, 0
while steps < 8:
    pairs = zip(train_batches(data, one, 0, epoch), train_batches(data, two, 0, epoch))
    for (_, b1), (_, b2) in pairs:
        host = jax.tree.map(np.asarray, s1)
        s1, p1 = t1.train_step(jax.device_put(host), b1)
        s2, p2 = t2.step(t2.place(host), t2.put(b2))
        losses.append([float(p1["loss"]), float(p2["loss"])])
        diffs.append(update_diff(host["params"], s1["params"], s2["params"]))
        steps += 1
        if steps == 8:
            break
    epoch += 1
leaf = jax.tree.leaves(s2["params"])[0]
print(json.dumps({"same_init": same_init, "losses": losses, "param_diff": max(diffs),
                  "replicated": leaf.sharding.is_fully_replicated,
                  "devices": len(leaf.sharding.device_set)}))
"""


def test_two_devices_train_like_one(tiny_processed):
    """One subprocess: the step on the same global batches. A streamed data-parallel run
    that checkpoints, stops and resumes is tested over two processes (test_multihost)."""
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count=2 {TEST_XLA_FLAGS}"}
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(tiny_processed / "train")],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(next(x for x in out.stdout.splitlines() if x.startswith('{"same_init"')))
    assert res["same_init"] == 0.0
    assert res["replicated"] and res["devices"] == 2  # parameters on both, in full
    losses = np.array(res["losses"])  # (8, 2): one device, two devices
    np.testing.assert_allclose(losses[:, 1], losses[:, 0], rtol=1e-5)
    # every step's parameter update, as a whole, within 1% of the one-device update. Not
    # element by element: Adam's normalised early updates turn the rounding of a near-zero
    # gradient into up to a learning-rate step of that one parameter (up to 1.6e-4 here
    # of one step's 2e-3; measured relative differences 1e-4 to 2.3e-3 over 20 steps)
    assert res["param_diff"] < 1e-2
