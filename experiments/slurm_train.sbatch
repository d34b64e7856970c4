#!/usr/bin/env bash
# Multi-host training under SLURM: one process per node, joined by jax.distributed, which
# reads the coordinator, the process count and each process's id from SLURM itself
# (--coordinator auto). As a job array, each array task is one training run of its own
# seed, in its own run directory.
#
#   sbatch --nodes=4 --array=0-2 experiments/slurm_train.sbatch DATA RUN_PREFIX [TRAIN ARGS...]
#
#SBATCH --job-name=hgcrn-train
#SBATCH --ntasks-per-node=1
#SBATCH --time=48:00:00
set -euo pipefail
data="$1"
prefix="$2"
shift 2
seed="${SLURM_ARRAY_TASK_ID:-0}"
srun python -m hgcrn_jax.train --data "$data" --preset av2 \
    --run-dir "${prefix}-s${seed}" --coordinator auto --set "train.seed=${seed}" "$@"
