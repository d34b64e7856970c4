"""Command-line glue shared by the entry points: the configuration flags (``--preset``,
``--set``, ``--plugin``), the trust flags of a command that opens a run or model folder,
and the one run-directory flag."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from hgcrn_jax.config import Config, override
from hgcrn_jax.configs import PRESETS, preset


def add_config_args(ap: argparse.ArgumentParser, default_preset: str = "tiny") -> None:
    ap.add_argument(
        "--preset",
        default=default_preset,
        choices=sorted(PRESETS),
        help=f"configuration preset ({default_preset})",
    )
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override a config field, e.g. --set model.hidden=64 (repeatable)",
    )
    _add_plugin_arg(ap, "import parts of your own (model.registry) before building (repeatable)")


def _add_plugin_arg(ap: argparse.ArgumentParser, h: str) -> None:
    ap.add_argument(
        "--plugin", dest="plugins", action="append", default=[], metavar="FILE.py|MODULE", help=h
    )


def add_trust_args(ap: argparse.ArgumentParser) -> None:
    """The flags of a command that opens a run or model folder: a folder's plugins (code
    it holds) are imported only with ``--trust-plugins`` (``runs.load_run_plugins``)."""
    ap.add_argument(
        "--trust-plugins",
        action="store_true",
        help="import the plugin files the run or model folder holds (its own code: read them "
        "first); without it such a folder is refused",
    )
    _add_plugin_arg(
        ap,
        "a plugin of yours to import first (repeatable): a module the folder's config names, "
        "or your copy of a plugin file it holds (same sha256; no --trust-plugins needed)",
    )


def add_run_dir_arg(ap, *aliases: str, dest: str = "run_dir", **kw) -> None:
    """The one run-directory flag, ``--run-dir RUN_DIR`` (a training run, or a model
    folder where a command reads one), with a command's older names for it kept as
    ``aliases``. ``ap`` is a parser or a group of one; ``kw`` are argparse's keywords."""
    ap.add_argument("--run-dir", *aliases, dest=dest, type=Path, metavar="RUN_DIR", **kw)


def config_from_args(args: argparse.Namespace) -> Config:
    cfg = override(preset(args.preset), args.overrides)
    plugins = tuple(getattr(args, "plugins", ()) or ())
    return replace(cfg, plugins=plugins) if plugins else cfg
