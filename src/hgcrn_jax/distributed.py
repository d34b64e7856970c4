"""Multi-host training on JAX's own runtime: ``jax.distributed`` joins the processes,
the mesh spans every process's devices, and orbax writes one checkpoint together.

One process runs per host (or per accelerator group); each is given the coordinator's
address, the process count and its own id, by flags or by the environment variables JAX
itself reads (``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``), or
all three are detected from a SLURM, Open MPI or Kubernetes job (``auto``). On the CPU
backend the processes talk through gloo, which is how the tests run two processes on one
machine.

Only the primary process (index 0) writes the run's files beside the checkpoints (config,
budgets, logs, TensorBoard, calibration); orbax coordinates the checkpoint writes of all
processes itself. The run directory must be on a file system every process sees.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np

from hgcrn_jax.errors import InputError

AUTO = "auto"


@dataclass(frozen=True)
class Cluster:
    """How this process joins a multi-host job: ``coordinator`` ``host:port`` (or
    ``auto``: detected from the job's environment), the process count and this process's
    id. No coordinator: a single-process job."""

    coordinator: str | None = None
    num_processes: int | None = None
    process_id: int | None = None

    @staticmethod
    def from_args(
        coordinator: str | None = None,
        num_processes: int | None = None,
        process_id: int | None = None,
        env: Mapping[str, str] = os.environ,
    ) -> Cluster:
        """Flags first, then JAX's environment variables; refuses half a description."""

        def number(flag: int | None, var: str) -> int | None:
            if flag is not None:
                return flag
            raw = env.get(var)
            if raw is None or raw == "":
                return None
            try:
                return int(raw)
            except ValueError:
                raise InputError(var, f"not an integer: {raw!r}") from None

        c = Cluster(
            coordinator or env.get("JAX_COORDINATOR_ADDRESS") or None,
            number(num_processes, "JAX_NUM_PROCESSES"),
            number(process_id, "JAX_PROCESS_ID"),
        )
        c.check()
        return c

    def check(self) -> None:
        if self.coordinator in (None, AUTO):
            if self.coordinator is None and (self.num_processes or 0) > 1:
                raise InputError(
                    "--coordinator", f"{self.num_processes} processes need a coordinator address"
                )
            return
        if self.num_processes is None or self.process_id is None:
            raise InputError(
                "--coordinator",
                "a coordinator needs --num-processes and --process-id "
                "(or JAX_NUM_PROCESSES and JAX_PROCESS_ID)",
            )
        if self.num_processes < 1 or not 0 <= self.process_id < self.num_processes:
            raise InputError(
                "--process-id",
                f"process {self.process_id} of {self.num_processes}: "
                f"not in 0..{self.num_processes - 1}",
            )

    @property
    def distributed(self) -> bool:
        return self.coordinator is not None


def initialize(cluster: Cluster) -> None:
    """Join the job ``cluster`` describes (nothing for a single process). Must run before
    any JAX computation. The CPU backend gets gloo collectives, so that CPU hosts (and
    the tests) can run collectives across processes."""
    if not cluster.distributed:
        return
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU backend only
    if cluster.coordinator == AUTO:
        jax.distributed.initialize()
    else:
        jax.distributed.initialize(
            cluster.coordinator,
            num_processes=cluster.num_processes,
            process_id=cluster.process_id,
        )


def process_count() -> int:
    return jax.process_count()


def process_index() -> int:
    return jax.process_index()


def is_primary() -> bool:
    """Whether this process writes the run's files (the first process)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process has come here (nothing in a single-process job)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def from_primary(value: Any) -> Any:
    """The primary process's ``value`` (a pytree of numbers) on every process, so that
    decisions such as "is this the best checkpoint" are the same everywhere even where
    hosts' floating-point results could differ."""
    if jax.process_count() == 1:
        return value
    from jax.experimental import multihost_utils

    out = multihost_utils.broadcast_one_to_all(jax.tree.map(np.asarray, value))
    return jax.tree.map(lambda x: x.item() if np.ndim(x) == 0 else np.asarray(x), out)


def local_copy(tree: Any) -> Any:
    """A replicated (possibly multi-process) pytree as arrays on this process's first
    device: what process-local work (validation, calibration) computes with, on one
    device instead of every replica."""

    def one(x):
        if isinstance(x, jax.Array) and len(x.sharding.device_set) > 1:
            return x.addressable_data(0)
        return x

    return jax.tree.map(one, tree)
