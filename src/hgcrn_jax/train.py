"""Train HeteroGCN: ``python -m hgcrn_jax.train --data data/processed/tiny --preset tiny``.

A thin CLI over ``hgcrn_jax.training``: rerunning the same command resumes the run from
its latest checkpoint; ``--stop-after N`` ends an invocation after N steps (checkpointed).
A multi-host job runs this command once per host with ``--coordinator HOST:PORT
--num-processes N --process-id I`` (or JAX's environment variables; ``--coordinator auto``
under SLURM, Open MPI or Kubernetes), see ``hgcrn_jax.distributed``: the job's network must
be trusted, and a process the job loses ends the others with one line naming it (exit 2).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

from hgcrn_jax import distributed
from hgcrn_jax.checkpoints import quiet_checkpoint_logs
from hgcrn_jax.cli import add_config_args, add_run_dir_arg, config_from_args
from hgcrn_jax.distributed import Cluster
from hgcrn_jax.errors import MissingFileError, UserError
from hgcrn_jax.hostenv import use_hugepages, use_xla_flags
from hgcrn_jax.train_log import NonFiniteLossError
from hgcrn_jax.training import train


def main(argv: list[str] | None = None) -> int:
    use_xla_flags()  # XLA's CPU flags, before this command's first JAX computation
    quiet_checkpoint_logs()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--data",
        type=Path,
        default=Path("data/processed/tiny"),
        help="preprocessed dataset root (with train/ and val/)",
    )
    add_run_dir_arg(
        ap, default=Path("runs/default"), help="checkpoints, config and logs (runs/default)"
    )
    ap.add_argument(
        "--stop-after",
        type=int,
        default=0,
        metavar="N",
        help="stop this invocation after N steps (checkpointed; rerun resumes)",
    )
    ap.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        help="multi-host job: the first process's address (or 'auto': from SLURM, Open MPI, "
        "Kubernetes); default $JAX_COORDINATOR_ADDRESS, none: one process",
    )
    ap.add_argument("--num-processes", type=int, help="multi-host job: the processes in it")
    ap.add_argument("--process-id", type=int, help="multi-host job: this process, 0..N-1")
    add_config_args(ap)
    args = ap.parse_args(argv)
    try:
        cluster = Cluster.from_args(args.coordinator, args.num_processes, args.process_id)
        distributed.initialize(cluster)
        cfg = config_from_args(args)
        if args.stop_after < 0:
            raise ValueError(f"--stop-after={args.stop_after} must be >= 0 (0: no stop)")
        if not args.data.is_dir():
            raise MissingFileError(args.data, "data directory does not exist")
        final = train(cfg, args.data, args.run_dir, stop_after=args.stop_after)
    except (UserError, NonFiniteLossError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except (ValueError, jax.errors.JaxRuntimeError) as err:
        lost = distributed.lost_process(err)  # a multi-process job that lost a process
        if lost is None and not isinstance(err, ValueError):
            raise
        print(f"error: {lost or err}", file=sys.stderr)
        return 2
    if distributed.is_primary():
        print(json.dumps(final, indent=1))
    return 0


def cli() -> None:
    """The command (``python -m hgcrn_jax.train``, ``hgcrn-train``): started again once
    with glibc's huge-page tunable, then ``main`` on the command line's arguments."""
    use_hugepages()  # XLA's buffers on huge pages: started again once with the tunable
    distributed.end(main())


if __name__ == "__main__":
    cli()
