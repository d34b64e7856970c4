"""Trained models that ship with the package, as model folders (``package.py``), so eval,
the API and the figures work right after install with no training.

    standard/   the ``standard`` recipe (``make standard``), seed 0

``path(name)`` is the folder; ``Forecaster.pretrained(name)`` and ``python -m
hgcrn_jax.eval`` without ``--checkpoint`` load it.
"""

from __future__ import annotations

from pathlib import Path

from hgcrn_jax.errors import MissingFileError

DEFAULT = "standard"
_HERE = Path(__file__).resolve().parent


def names() -> list[str]:
    """The shipped models' names."""
    return sorted(p.name for p in _HERE.iterdir() if (p / "params.npz").is_file())


def path(name: str = DEFAULT) -> Path:
    """The model folder of the shipped model ``name``."""
    folder = _HERE / name
    if not (folder / "params.npz").is_file():
        raise MissingFileError(
            folder, f"no shipped model {name!r}; shipped: {', '.join(names()) or 'none'}"
        )
    return folder
