"""hostenv: the process starts again once with glibc's huge-page tunable added, keeping
its arguments, its other tunables and its PID; opted out or already set, nothing moves."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from hgcrn_jax.hostenv import OPT_OUT, TUNABLE, glibc_supports_hugetlb, with_hugepages


def test_the_tunable_is_added_beside_others_and_never_twice():
    assert with_hugepages({})["GLIBC_TUNABLES"] == TUNABLE
    kept = with_hugepages({"GLIBC_TUNABLES": "glibc.malloc.tcache_count=0", "X": "1"})
    assert kept == {"GLIBC_TUNABLES": f"glibc.malloc.tcache_count=0:{TUNABLE}", "X": "1"}
    assert with_hugepages({"GLIBC_TUNABLES": TUNABLE}) is None
    assert with_hugepages({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}) is None  # the user's
    assert with_hugepages({OPT_OUT: "0"}) is None


SCRIPT = """
import json, os, sys
from hgcrn_jax.hostenv import use_hugepages
print(json.dumps({"pid": os.getpid(), "argv": sys.argv[1:],
                  "tunables": os.environ.get("GLIBC_TUNABLES")}), flush=True)
use_hugepages()
"""


@pytest.mark.parametrize("opt_out", [False, True])
def test_a_command_starts_again_with_the_tunable_and_its_arguments(opt_out):
    if not glibc_supports_hugetlb():
        pytest.skip("not glibc 2.35+ on Linux: use_hugepages leaves the process alone")
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", OPT_OUT)}
    if opt_out:
        env[OPT_OUT] = "0"
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, "a b", "--x"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    lines = [json.loads(x) for x in out.splitlines()]
    if opt_out:
        assert lines == [{"pid": lines[0]["pid"], "argv": ["a b", "--x"], "tunables": None}]
        return
    first, again = lines  # printed once before and once after the re-execution
    assert first["tunables"] is None and again["tunables"] == TUNABLE
    assert again["pid"] == first["pid"] and again["argv"] == first["argv"] == ["a b", "--x"]
