"""Benchmark output: a printed markdown table plus JSON and markdown files."""

from __future__ import annotations

import os
import platform
from pathlib import Path

from hgcrn_jax.fsutil import write_bytes_atomic, write_json_atomic
from hgcrn_jax.hostenv import ynn_fusions_active
from hgcrn_jax.provenance import cpu_name

OUT = Path("bench_results")


def machine() -> dict:
    return {
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        # the host settings that move speed (hostenv)
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES"),
        "xla_flags": os.environ.get("XLA_FLAGS"),
        "ynn_fusions": ynn_fusions_active(),
    }


def markdown(rows: list[dict], columns: list[str]) -> str:
    head = "| " + " | ".join(columns) + " |\n|" + "---|" * len(columns) + "\n"
    body = "".join("| " + " | ".join(_fmt(r.get(c)) for c in columns) + " |\n" for r in rows)
    return head + body


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"
    return "" if v is None else str(v)


def write(name: str, rows: list[dict], columns: list[str], extra: dict | None = None) -> str:
    table = markdown(rows, columns)
    info = {"machine": machine(), **(extra or {}), "rows": rows}
    write_json_atomic(OUT / f"{name}.json", info)
    write_bytes_atomic(
        OUT / f"{name}.md",
        (
            f"machine: {info['machine']['cpu']}, {info['machine']['cores']} cores, "
            f"YNNPACK fusions {'on' if info['machine']['ynn_fusions'] else 'off'}\n\n" + table
        ).encode(),
    )
    print(table)
    return table
