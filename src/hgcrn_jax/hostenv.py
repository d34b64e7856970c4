"""Large host buffers on transparent huge pages (glibc's ``glibc.malloc.hugetlb=1``).

XLA's CPU backend allocates each execution's temporary buffers with malloc and frees them
after: at the standard preset a train step maps and unmaps gigabytes, and with 4 KiB pages
the kernel takes a fault for every page it zeroes (a quarter of the training process's CPU
time was system time, about 150 000 faults a second). With the tunable, glibc asks for
transparent huge pages on what it maps (``madvise(MADV_HUGEPAGE)``, glibc 2.35+), 512
times fewer faults; the arithmetic is the same (``experiments/bench_malloc.py``).

glibc reads tunables once, when the process starts, so the training entry points
(``python -m hgcrn_jax.train``, ``experiments.quality``, ``experiments.run``) call
``use_hugepages()`` before their ``main``: it starts the same command again with the
tunable added to ``GLIBC_TUNABLES`` (a second import, seconds against a training run;
inference gains nothing measurable, so eval does not). The Makefile exports it for every
target.
``HGCRN_JAX_HUGEPAGES=0`` leaves the process as it is. Elsewhere (not Linux, another C
library, glibc before 2.35) nothing changes.
"""

from __future__ import annotations

import os
import platform
import sys
from collections.abc import Mapping

TUNABLE = "glibc.malloc.hugetlb=1"
OPT_OUT = "HGCRN_JAX_HUGEPAGES"


def glibc_supports_hugetlb() -> bool:
    """Whether this process runs on glibc 2.35 or newer on Linux."""
    if not sys.platform.startswith("linux"):
        return False
    lib, version = platform.libc_ver()
    try:
        major, minor = (int(x) for x in version.split(".")[:2])
    except ValueError:
        return False
    return lib == "glibc" and (major, minor) >= (2, 35)


def with_hugepages(env: Mapping[str, str]) -> dict[str, str] | None:
    """``env`` with the tunable added to ``GLIBC_TUNABLES`` (other tunables kept), or None
    where nothing is to change: already set (to any value), or opted out."""
    if env.get(OPT_OUT, "1") == "0":
        return None
    current = env.get("GLIBC_TUNABLES", "")
    if any(t.split("=")[0] == "glibc.malloc.hugetlb" for t in current.split(":") if t):
        return None
    return {**env, "GLIBC_TUNABLES": f"{current}:{TUNABLE}" if current else TUNABLE}


def use_hugepages() -> None:
    """Re-execute this command (same interpreter, same arguments, same PID) with the
    tunable, where glibc supports it and it is not set; otherwise return."""
    env = with_hugepages(os.environ)
    if env is None or not glibc_supports_hugetlb():
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, sys.orig_argv, env)
