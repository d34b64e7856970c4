"""The experiments' harness: what every benchmark and experiment shares, so that each
script holds only its own measurement.

- ``parser``: the command line, with the arguments the scripts share (``--data``,
  ``--preset``, ``--out``, ``--seeds``, ``--rounds`` ...: ``SHARED``) given each script's
  own defaults, beside the script's own arguments.
- ``alternate``: the alternating A/B timing loop. Two (or more) sides are timed in
  rounds, the order reversed every other round (A B, B A, A B, ...), so that a drift of
  the machine's speed favours neither; ``ratio`` summarises the per-round ratio of two
  sides measured in the same run (mean, spread, range), ``samples`` times repeated calls.
- ``write_results`` / ``write_table``: the one writer into ``experiments/results/``: a
  markdown file and a JSON beside it, each written atomically (``hgcrn_jax.fsutil``).
- ``resume`` / ``run_cells``: the seeds x variants runner with resume, used by the sweeps
  (``run.py``) and the quality table (``quality.py``): cells already finished are taken
  as they are, the others trained (one at a time, or in worker processes), each result
  handed back as soon as it is there, so an interrupted grid resumes where it stopped.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hgcrn_jax.cli import add_run_dir_arg

RESULTS = Path("experiments/results")  # where every script writes by default (from the root)

# ---------------------------------------------------------------- shared arguments

# name -> argparse keywords, without the default (each script gives its own)
SHARED: dict[str, dict[str, Any]] = {
    "data": {"type": Path, "help": "the data folder"},
    "preset": {"help": "a preset name (hgcrn_jax.config.PRESETS)"},
    "presets": {"help": "preset names, comma-separated"},
    "batch": {"type": int, "help": "scenes a batch"},
    "steps": {"type": int, "help": "train steps a round"},
    "rounds": {"type": int, "help": "timing rounds, the sides' order alternating"},
    "alternations": {"type": int, "help": "A/B turns per side, the order alternating"},
    "reps": {"type": int, "help": "repetitions a turn (the turn's time is their median)"},
    "seeds": {"type": int, "nargs": "+", "help": "training seeds"},
    "jobs": {"type": int, "help": "runs trained at once, each in a process of its own"},
    "out": {"type": Path, "help": "where the results are written"},
    "runs": {"type": Path, "help": "the folder of the run directories"},
    "set": {
        "action": "append",
        "dest": "sets",
        "metavar": "KEY=VALUE",
        "help": "a config override (repeatable)",
    },
    "against": {"metavar": "REV", "help": "A/B against this git revision"},
    "real": {"type": Path, "help": "raw AV2 scenes to score too"},
    "limit": {"type": int, "help": "scenes read"},
    "scenes": {"type": int, "help": "scenes measured"},
    "checkpoint": {"type": Path, "help": "a run or model folder"},
    "models": {"type": Path, "nargs": "+", "help": "runs or model folders"},
}
# shared arguments that name run directories: spelt ``--run-dir`` as in the library's
# commands (``cli.add_run_dir_arg``), their older names kept as aliases
RUN_DIR_ARGS = frozenset({"checkpoint", "models"})


@dataclass(frozen=True)
class Arg:
    """A shared argument with what this script says of it beyond the default: its own
    help, ``required``, another ``dest``, further names (``aliases``) or argparse keywords."""

    default: Any = None
    help: str | None = None
    required: bool = False
    dest: str | None = None
    aliases: tuple[str, ...] = ()
    more: tuple[tuple[str, Any], ...] = ()


def add_shared(ap: argparse.ArgumentParser, name: str, spec: Any = None) -> None:
    """Add the shared argument ``--name`` to ``ap``, with ``spec`` its default or an ``Arg``."""
    arg = spec if isinstance(spec, Arg) else Arg(spec)
    kw = {**SHARED[name], **dict(arg.more)}
    if arg.help is not None:
        kw["help"] = arg.help
    if arg.dest is not None:
        kw["dest"] = arg.dest
    if arg.required:
        kw["required"] = True
    else:
        kw["default"] = list(arg.default) if isinstance(arg.default, list) else arg.default
    flag = "--" + name.replace("_", "-")
    if name in RUN_DIR_ARGS:
        del kw["type"]
        add_run_dir_arg(ap, flag, *arg.aliases, **{"dest": name, **kw})
    else:
        ap.add_argument(flag, *arg.aliases, **kw)


def parser(doc: str | None, **shared: Any) -> argparse.ArgumentParser:
    """The script's parser (its docstring as the description, kept as written) with the
    shared arguments named in ``shared``, each given its default (or an ``Arg``), in
    that order; the script adds its own arguments after."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawTextHelpFormatter)
    for name, spec in shared.items():
        add_shared(ap, name, spec)
    return ap


# ---------------------------------------------------------------- the A/B timing loop


def alternate(
    sides: Iterable[Hashable],
    turn: Callable[[Any], Mapping[str, float] | float],
    rounds: int,
    log: Callable[[int, dict[str, dict[Any, list[float]]]], None] | None = None,
) -> dict[str, dict[Any, list[float]]]:
    """Time the ``sides`` in ``rounds`` rounds, the order reversed every other round
    (A B, B A, A B, ...). A turn is ``turn(side)``: its seconds, or a mapping of seconds
    by what it timed ("modes": a train step, a forecast). Returns times[mode][side], one
    value a round (mode "seconds" for a plain number); ``log`` is called after every
    round with the round's index and the times so far."""
    names = list(sides)
    times: dict[str, dict[Any, list[float]]] = {}
    for r in range(rounds):
        for name in names if r % 2 == 0 else names[::-1]:
            got = turn(name)
            got = got if isinstance(got, Mapping) else {"seconds": got}
            for mode, t in got.items():
                times.setdefault(mode, {n: [] for n in names})[name].append(float(t))
        if log is not None:
            log(r, times)
    return times


def ratio(times: Mapping[str, Sequence[float]], num: str, den: str, ddof: int = 1) -> dict:
    """Both sides' per-round times and the ratio num / den per round:
    its mean, standard deviation (``ddof``), range. Below 1: ``num`` is faster."""
    r = np.asarray(times[num], float) / np.asarray(times[den], float)
    return {
        f"{num} s": list(times[num]),
        f"{den} s": list(times[den]),
        "ratio mean": float(r.mean()),
        "ratio std": float(r.std(ddof=ddof)) if len(r) > ddof else 0.0,
        "ratio min": float(r.min()),
        "ratio max": float(r.max()),
    }


def mean_std(times: Mapping[str, Sequence[float]], num: str, den: str) -> list[float]:
    """[mean, std] of the per-round ratio num / den (numpy's std, ddof 0): the pair the
    single-process benchmarks record."""
    s = ratio(times, num, den, ddof=0)
    return [s["ratio mean"], s["ratio std"]]


def median_ms(values: Sequence[float]) -> float:
    return 1e3 * float(np.median(values))


def samples(f: Callable, *args, reps: int) -> list[float]:
    """Seconds of each of ``reps`` calls of ``f(*args)``, each waited for (JAX arrays)."""
    import jax

    out = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        out.append(time.perf_counter() - t)
    return out


# ---------------------------------------------------------------- the results writer


def machine() -> dict:
    """The host the numbers were measured on, and the host settings that move speed."""
    from hgcrn_jax.hostenv import ynn_fusions_active
    from hgcrn_jax.provenance import cpu_name

    return {
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES"),
        "xla_flags": os.environ.get("XLA_FLAGS"),
        "ynn_fusions": ynn_fusions_active(),
    }


def markdown(rows: list[dict], columns: list[str]) -> str:
    """A markdown table of ``rows`` (dicts) in ``columns``."""
    head = "| " + " | ".join(columns) + " |\n|" + "---|" * len(columns) + "\n"
    body = "".join("| " + " | ".join(_fmt(r.get(c)) for c in columns) + " |\n" for r in rows)
    return head + body


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"
    return "" if v is None else str(v)


def write_results(
    out: Path, md: str | None = None, data: Any = None, *, echo: bool = False
) -> None:
    """Write ``md`` to ``out``.md and ``data`` to ``out``.json (the suffix replaced), each
    atomically (a reader sees the old file or the new, never a part); either may be None.
    ``echo`` prints the markdown too."""
    from hgcrn_jax.fsutil import write_bytes_atomic, write_json_atomic

    out = Path(out)
    if data is not None:
        write_json_atomic(out.with_suffix(".json"), data)
    if md is not None:
        write_bytes_atomic(out.with_suffix(".md"), md.encode())
        if echo:
            print(md)


def write_markdown(path: Path, text: str, *, echo: bool = False) -> None:
    """Write ``text`` to exactly ``path``, atomically (the reports that are one file)."""
    from hgcrn_jax.fsutil import write_bytes_atomic

    write_bytes_atomic(Path(path), text.encode())
    if echo:
        print(text)


def write_lines(out: Path, lines: list[str], rows: list[dict]) -> None:
    """Print the markdown ``lines`` and write them to ``out``.md, the rows to ``out``.json
    with the CPU they were measured on (the A/B benchmarks' files)."""
    from hgcrn_jax.provenance import cpu_name

    text = "\n".join(lines) + "\n"
    print(text)
    write_results(out, text, {"cpu": cpu_name(), "rows": rows})


def write_table(
    name: str,
    rows: list[dict],
    columns: list[str],
    extra: dict | None = None,
    out: Path = RESULTS,
    note: str | None = None,
) -> str:
    """A benchmark's table: ``out/name``.md (the machine, then the table, then ``note``)
    and ``out/name``.json (the machine, ``extra``, the rows); the table is printed."""
    table = markdown(rows, columns)
    table = f"{table.rstrip()}\n\n{note}\n" if note else table
    info = {"machine": machine(), **(extra or {}), "rows": rows}
    m = info["machine"]
    head = (
        f"machine: {m['cpu']}, {m['cores']} cores, "
        f"YNNPACK fusions {'on' if m['ynn_fusions'] else 'off'}\n\n"
    )
    write_results(Path(out) / f"{name}.md", head + table, info)
    print(table)
    return table


# ---------------------------------------------------------------- seeds x variants, resumed


def grid(variants: Iterable[str], seeds: Iterable[int]) -> list[tuple[str, int]]:
    """Every (variant, seed), variant by variant."""
    seeds = list(seeds)
    return [(v, s) for v in variants for s in seeds]


def resume(cells: Iterable[Hashable], kept: Callable[[Any], Any]) -> tuple[dict, list]:
    """Split ``cells`` into those finished, {cell: ``kept(cell)``}, and those to run
    (``kept`` gave None), both in the cells' order. Nothing is trained here."""
    done, todo = {}, []
    for cell in cells:
        r = kept(cell)
        if r is None:
            todo.append(cell)
        else:
            done[cell] = r
    return done, todo


def run_cells(
    todo: Sequence,
    train: Callable[[Any], Any],
    finished: Callable[[Any, Any], None],
    jobs: int = 1,
    log: Callable[[Any], None] | None = None,
) -> None:
    """Train every cell of ``todo`` (``train(cell)`` returns its result) and hand each
    result to ``finished(cell, result)`` as it comes, in the cells' order, so a caller
    keeps it before the next ends. With ``jobs`` > 1 (and more than one cell) ``jobs``
    worker processes share the cores, one thread of Eigen each; ``train`` and the cells
    must then be picklable (a module's function, plain tuples). ``log`` is told of each
    cell started in this process."""
    if jobs > 1 and len(todo) > 1:
        from data_prep.pool import worker_context, worker_setup

        flags = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
        with ProcessPoolExecutor(
            jobs,
            mp_context=worker_context(),
            initializer=worker_setup,
            initargs=(os.getpid(), {"XLA_FLAGS": flags}),
        ) as pool:
            for cell, r in zip(todo, pool.map(train, todo)):
                finished(cell, r)
        return
    for cell in todo:
        if log is not None:
            log(cell)
        finished(cell, train(cell))
