"""What made a run: the versions of the libraries behind its numbers, the code revision
and the machine, recorded once per training invocation (a resumed run may have been
continued under other versions, and a table built from it should say so).

    environment.json     [{"started": ..., "packages": {...}, "git": ..., "data": ...}, ...]
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from importlib import metadata
from pathlib import Path
from typing import Any

from hgcrn_jax.errors import CorruptFileError
from hgcrn_jax.fsutil import write_json_atomic
from hgcrn_jax.hostenv import ynn_fusions_active

ENVIRONMENT_FILE = "environment.json"
PACKAGES = (
    "hgcrn_jax",
    "jax",
    "jaxlib",
    "flax",
    "optax",
    "orbax-checkpoint",
    "numpy",
    "scipy",
    "pandas",
    "scikit-learn",
)


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def git_revision() -> str | None:
    """The commit of the checkout this package was imported from (with ``-dirty`` when it
    has uncommitted changes), or None when it was not imported from one (an installed
    wheel: its folder is no ``src/hgcrn_jax`` beside a ``pyproject.toml``)."""
    where = Path(__file__).resolve().parents[2]
    if not (where / "pyproject.toml").is_file():
        return None
    try:
        rev = subprocess.run(
            ["git", "-C", str(where), "describe", "--always", "--dirty", "--abbrev=12"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return rev or None


def cpu_name(cpuinfo: str | None = None) -> str:
    """The CPU's model name with its family, model and widest vector extension, from
    ``cpuinfo`` (the text of /proc/cpuinfo; read here when None). A virtual machine's name
    can be as short as "AMD EPYC" for several generations, and XLA compiles for the host's
    vector extensions, so two hosts of one name may differ in speed and in rounding: the
    family and model tell them apart."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            if fields:  # the first processor's block is enough
                break
            continue
        fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name") or platform.processor() or "unknown"
    flags = set((fields.get("flags") or fields.get("Features", "")).split())  # x86, Arm
    vector = next((v for f, v in VECTOR_EXTENSIONS if f in flags), None)
    parts = [
        f"{label} {fields[k]}"
        for k, label in (("cpu family", "family"), ("model", "model"))
        if k in fields
    ]
    parts += [vector] if vector else []
    return f"{name} ({', '.join(parts)})" if parts else name


# the widest vector extension first: what XLA's CPU code is compiled for
VECTOR_EXTENSIONS = (("avx512f", "AVX-512"), ("avx2", "AVX2"), ("avx", "AVX"), ("asimd", "NEON"))


def environment() -> dict[str, Any]:
    """This process's library versions, code revision, accelerator and machine."""
    import jax

    return {
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "python": platform.python_version(),
        "packages": {p: _version(p) for p in PACKAGES},
        "git": git_revision(),
        "backend": jax.default_backend(),
        "devices": [d.device_kind for d in jax.local_devices()],
        "cpu": cpu_name(),
        "platform": platform.platform(),
        # the allocator's settings (hostenv: huge pages move speed, not numbers)
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES"),
        # XLA's flags and whether YNNPACK fusions compiled in (hostenv: they move rounding)
        "xla_flags": os.environ.get("XLA_FLAGS"),
        "ynn_fusions": ynn_fusions_active(),
    }


def read_environment(run: Path) -> list[dict[str, Any]]:
    """The entries recorded in ``run`` (oldest first); none for a run made before them."""
    path = run / ENVIRONMENT_FILE
    if not path.is_file():
        return []
    try:
        entries = json.loads(path.read_text())
    except ValueError as err:
        raise CorruptFileError(path, f"the run's environment record is not JSON ({err})") from err
    if not isinstance(entries, list):
        raise CorruptFileError(path, "the run's environment record is not a list of entries")
    return entries


def record_environment(run: Path, data: dict[str, Any] | None = None) -> dict[str, Any]:
    """Append this invocation's environment to ``run``'s record and return it; ``data``:
    the content fingerprints of the splits it trains on (``shards.split_fingerprints``),
    so that two runs on different data show it at once."""
    entry = environment()
    if data is not None:
        entry["data"] = data
    write_json_atomic(run / ENVIRONMENT_FILE, [*read_environment(run), entry])
    return entry
