"""A run records the library versions, code revision and machine it was trained with
(provenance.py), one entry per training invocation."""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest

from hgcrn_jax.errors import CorruptFileError
from hgcrn_jax.hostenv import ynn_fusions_active
from hgcrn_jax.provenance import (
    ENVIRONMENT_FILE,
    cpu_name,
    read_environment,
    record_environment,
)


def test_a_trained_run_records_the_versions_it_was_trained_with(trained_run, tiny_processed):
    from hgcrn_jax.shards import read_manifest

    entries = read_environment(trained_run)
    assert len(entries) == 1
    e = entries[0]
    assert e["packages"]["jax"] == jax.__version__
    assert e["packages"]["numpy"] == np.__version__
    assert e["backend"] == jax.default_backend() and e["devices"]
    assert e["python"].count(".") == 2
    assert e["glibc_tunables"] == os.environ.get("GLIBC_TUNABLES")  # the allocator's settings
    assert e["xla_flags"] == os.environ.get("XLA_FLAGS")
    assert e["ynn_fusions"] is ynn_fusions_active()  # what this process compiles with
    # the content fingerprints of the data it trained on, as the manifests give them
    for split in ("train", "val"):
        m = read_manifest(tiny_processed / split)
        assert e["data"][split] == {
            "fingerprint": m["fingerprint"],
            "source_fingerprint": m["source_fingerprint"],
        }
        assert len(m["fingerprint"]) == len(m["source_fingerprint"]) == 64
    assert e["data"]["train"] != e["data"]["val"]


def test_each_invocation_adds_an_entry_and_a_broken_record_is_refused(tmp_path):
    assert read_environment(tmp_path) == []
    first = record_environment(tmp_path)
    record_environment(tmp_path)
    entries = json.loads((tmp_path / ENVIRONMENT_FILE).read_text())
    assert len(entries) == 2 and entries[0] == first
    (tmp_path / ENVIRONMENT_FILE).write_text("[{")
    with pytest.raises(CorruptFileError, match="environment.json: the run's environment record"):
        record_environment(tmp_path)
    (tmp_path / ENVIRONMENT_FILE).write_text('{"jax": "0.4"}')
    with pytest.raises(CorruptFileError, match="not a list"):
        read_environment(tmp_path)


def test_the_cpu_is_named_with_its_generation_and_vector_extension():
    """Two hosts that both call themselves "AMD EPYC" are told apart by family, model and
    the widest vector extension XLA compiles for; the first processor's block is read."""
    block = "processor\t: {i}\nmodel name\t: AMD EPYC\ncpu family\t: {fam}\nmodel\t\t: {m}\n"
    zen3 = block.format(i=0, fam=25, m=1) + "flags\t\t: fpu sse2 avx avx2 fma\n"
    zen4 = block.format(i=0, fam=25, m=17) + "flags\t\t: fpu avx avx2 avx512f avx512bw\n"
    assert cpu_name(zen3) == "AMD EPYC (family 25, model 1, AVX2)"
    assert cpu_name(zen4) == "AMD EPYC (family 25, model 17, AVX-512)"
    other = "\n" + block.format(i=1, fam=23, m=49) + "flags\t\t: avx\n"
    assert cpu_name(zen3 + other) == cpu_name(zen3)
    arm = "processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd crc32\n"
    assert cpu_name(arm).endswith("(NEON)")
    assert cpu_name("model name : Some CPU\n") == "Some CPU"
