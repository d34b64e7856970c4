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
from hgcrn_jax.provenance import ENVIRONMENT_FILE, read_environment, record_environment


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
