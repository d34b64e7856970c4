"""The process pools of the batch jobs: their start method, and workers that end with
their parent."""

from __future__ import annotations

import _thread
import multiprocessing
import os
import threading
import time
from multiprocessing.context import BaseContext

POLL_S = 0.5  # how often a worker checks that its parent is alive
GRACE_S = 5.0  # time a worker gets to clean up (remove temporaries) before it exits


def worker_context() -> BaseContext:
    """``forkserver``: children start from a clean process, so a parent that already runs
    threads (JAX, in tests or notebooks) cannot deadlock them the way ``fork`` can."""
    return multiprocessing.get_context("forkserver")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _watch(parent: int) -> None:
    while _alive(parent):
        time.sleep(POLL_S)
    # the parent is gone (killed): stop the job in the main thread, so that the atomic
    # writes under way remove their temporaries, then leave for good
    _thread.interrupt_main()
    time.sleep(GRACE_S)
    os._exit(1)


def exit_with_parent(parent: int) -> None:
    """Pool initializer: a daemon thread ends this worker when process ``parent`` dies.
    (A forkserver child's parent is the fork server, not the job, so the kernel's
    parent-death signal cannot be used; polling the job's pid can.)"""
    threading.Thread(target=_watch, args=(parent,), daemon=True).start()


def worker_setup(parent: int, env: dict[str, str]) -> None:
    """Pool initializer: ``env`` into this worker's environment, then ``exit_with_parent``.
    A forkserver child inherits the environment of the fork server, which started with
    the first pool of the process; what the parent sets in ``os.environ`` later (XLA
    flags for one pool) reaches the workers only this way."""
    os.environ.update(env)
    exit_with_parent(parent)
