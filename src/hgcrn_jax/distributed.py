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

JAX's coordinator (a gRPC service on process 0) authenticates no one: any process that
reaches its port can join the job as a peer, and so can the collectives' connections. The
job's network must be trusted, as for NCCL and gloo jobs; the coordinator listens on the
address it is given only (``JAX_COORDINATOR_BIND_ADDRESS`` binds it elsewhere), not on
every interface as JAX's default does. A process that leaves the job (or a peer that was
never one) fails the others' collectives: ``lost_process`` makes that one line naming the
process, and ``end`` exits without JAX's shutdown, which would wait for the lost process
and then abort.
"""

from __future__ import annotations

import os
import re
import sys
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NoReturn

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
    bind: str | None = None  # where process 0's coordinator listens: the coordinator's address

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
            env.get("JAX_COORDINATOR_BIND_ADDRESS") or None,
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


# whether this process joined a multi-process job, and whether that job lost a process
_STATE = {"joined": False, "lost": False}
# the runtime's status codes of a failed collective or coordinator call (not, say, an
# out-of-memory RESOURCE_EXHAUSTED or an INVALID_ARGUMENT)
_LOST = ("UNKNOWN", "UNAVAILABLE", "DEADLINE_EXCEEDED", "INTERNAL", "ABORTED", "CANCELLED")
_STATUS = re.compile(r"^([A-Z_]+): ")
_TASK = re.compile(r"[Tt]ask:?\s?(\d+)|stopped sending heartbeats\):\s*(\d+)")


def initialize(cluster: Cluster) -> None:
    """Join the job ``cluster`` describes (nothing for a single process). Must run before
    any JAX computation. The CPU backend gets gloo collectives, so that CPU hosts (and
    the tests) can run collectives across processes. Process 0's coordinator listens on
    the coordinator's address only (``Cluster.bind`` elsewhere)."""
    if not cluster.distributed:
        return
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU backend only
    address, n, me, local = cluster.coordinator, cluster.num_processes, cluster.process_id, None
    if address == AUTO:
        address, n, me, local = _detect()
    try:
        jax.distributed.initialize(
            address,
            num_processes=n,
            process_id=me,
            local_device_ids=local,
            coordinator_bind_address=cluster.bind or address,
        )
    except (jax.errors.JaxRuntimeError, ValueError) as err:
        if address is None:
            raise InputError("--coordinator", f"auto: no job to join ({err})") from None
        _STATE["lost"] = True  # a half-made client: JAX's shutdown would wait for the job
        raise InputError(
            "--coordinator", f"{address}: process {me} of {n} could not join ({_brief(err)})"
        ) from err
    _STATE["joined"] = True


def _detect() -> tuple[str | None, int | None, int | None, Any]:
    """The coordinator address, process count, process id and local devices of a SLURM,
    Open MPI or Kubernetes job, as ``jax.distributed.initialize()`` would detect them (so
    that its coordinator can be bound to that address)."""
    try:
        from jax._src.clusters import ClusterEnv  # JAX's own job detection

        return ClusterEnv.auto_detect_unset_distributed_params(None, None, None, None, None, 300)
    except (ImportError, AttributeError, TypeError):  # another JAX: it detects, binds widely
        warnings.warn(
            "--coordinator auto: the coordinator listens on every interface "
            "(set JAX_COORDINATOR_BIND_ADDRESS to bind it narrowly)",
            stacklevel=2,
        )
        return None, None, None, None


def _brief(err: BaseException, limit: int = 300) -> str:
    """The first line of a runtime error, at most ``limit`` characters."""
    text = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def lost_process(err: BaseException) -> str | None:
    """For a runtime error in a multi-process job (a collective or coordinator call that
    failed, as when another process left or was killed): one line naming this process
    and, where the runtime's message says, the process that was lost; None for any other
    error. ``end`` then exits without waiting for the lost process."""
    if not _STATE["joined"] or not isinstance(err, (jax.errors.JaxRuntimeError, ValueError)):
        return None
    status = _STATUS.match(str(err))
    if status is None or status.group(1) not in _LOST:
        return None
    _STATE["lost"] = True
    me, n = jax.process_index(), jax.process_count()
    ids = sorted({int(a or b) for a, b in _TASK.findall(str(err))} - {me})
    who = f"process {', '.join(map(str, ids))}" if ids else "a process (it left or is unreachable)"
    return f"process {me} of {n}: the job lost {who}: {_brief(err)}"


def end(rc: int) -> NoReturn:
    """Exit with ``rc``. After ``lost_process``, without JAX's shutdown at exit: that waits
    for every process (up to 5 minutes) and then aborts this one with a fatal log. What is
    checkpointed stays whole (orbax commits a checkpoint by a rename)."""
    if _STATE["lost"]:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    raise SystemExit(rc)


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
