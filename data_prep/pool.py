"""The process-pool context of the batch jobs."""

from __future__ import annotations

import multiprocessing
from multiprocessing.context import BaseContext


def worker_context() -> BaseContext:
    """``forkserver``: children start from a clean process, so a parent that already runs
    threads (JAX, in tests or notebooks) cannot deadlock them the way ``fork`` can."""
    return multiprocessing.get_context("forkserver")
