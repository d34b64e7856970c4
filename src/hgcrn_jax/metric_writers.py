"""Training metrics for people to look at: TensorBoard event files beside ``log.jsonl``.

The writer follows ``clu.metric_writers``' shape (``write_scalars(step, scalars)``,
``flush``, ``close``) so another backend can take its place. Event files are written by
tensorboardX (a small, well-kept writer that needs neither TensorFlow nor PyTorch) into
``<run>/tensorboard/``; view them with ``tensorboard --logdir runs``. A resumed run appends
a new event file to the same folder, and TensorBoard joins them by step.

Scalars written by training (``training._loop``):
    train/loss, train/lr                        every ``LOG_EVERY`` steps (and at checkpoints)
    train/edges_dropped                         the same: edges dropped so far in the epoch
    perf/steps_per_s, perf/scenes_per_s          the same, measured over those steps
    val/<who>/<group>/<metric>                   every epoch (the log.jsonl row)

TensorBoard tags allow only letters, digits and ``_ . / -``: other characters become
``_`` (``tag``), so ``val/model/focal/minFDE@6`` is shown as ``val/model/focal/minFDE_6``.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Protocol

TENSORBOARD_DIR = "tensorboard"


def tag(name: str) -> str:
    """The TensorBoard tag of a metric name."""
    return re.sub(r"[^\w./-]", "_", name)


class MetricWriter(Protocol):
    def write_scalars(self, step: int, scalars: dict[str, float]) -> None: ...

    def flush(self) -> None: ...

    def close(self) -> None: ...


class TensorBoardWriter:
    """Scalars as TensorBoard events in ``logdir`` (non-finite and None values skipped)."""

    def __init__(self, logdir: Path) -> None:
        from tensorboardX import SummaryWriter

        self._w = SummaryWriter(logdir=str(logdir), flush_secs=30)

    def write_scalars(self, step: int, scalars: dict[str, float]) -> None:
        for k, v in scalars.items():
            if v is not None and math.isfinite(float(v)):
                self._w.add_scalar(tag(k), float(v), global_step=int(step))

    def flush(self) -> None:
        self._w.flush()

    def close(self) -> None:
        self._w.close()


class NullWriter:
    """Writes nothing: the writer of a multi-host job's processes other than the first."""

    def write_scalars(self, step: int, scalars: dict[str, float]) -> None:
        pass

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


def create_writer(run: Path) -> MetricWriter:
    """The metric writer of a run directory."""
    return TensorBoardWriter(Path(run) / TENSORBOARD_DIR)
