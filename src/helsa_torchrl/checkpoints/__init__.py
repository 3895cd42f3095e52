"""Checkpoints shipped with the package: ``<name>.pt`` in this folder (package data, in the wheel).

`resolve_checkpoint` is the one place where a checkpoint argument becomes a file: a value without a path
separator or suffix (``pretrained``) names a shipped file, anything else is a path. Every entry point
(`load_helsa_policy`, ``evaluate checkpoint=``, ``reproduce``, ``train resume=``) goes through it.
Torch-free, so configs are checked without importing torch.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["DIR", "is_name", "resolve_checkpoint", "shipped_checkpoints"]

DIR = Path(__file__).resolve().parent


def shipped_checkpoints() -> list[str]:
    """The names of the shipped checkpoints (their file names without ``.pt``), sorted."""
    return sorted(path.stem for path in DIR.glob("*.pt"))


def is_name(checkpoint: str | os.PathLike) -> bool:
    """Whether `checkpoint` is a name (no path separator, no suffix) rather than a path."""
    text = os.fspath(checkpoint)
    seps = {"/", os.sep, os.altsep} - {None}
    return bool(text) and not any(sep in text for sep in seps) and not Path(text).suffix


def resolve_checkpoint(checkpoint: str | os.PathLike, field: str = "checkpoint") -> Path:
    """The file of `checkpoint`: a shipped one's for a name, else the path itself (not checked here).
    An unknown name raises `ValueError` naming `field`, the value and the shipped names."""
    if not is_name(checkpoint):
        return Path(checkpoint)
    name, names = os.fspath(checkpoint), shipped_checkpoints()
    if name not in names:
        raise ValueError(
            f"{field} = {name!r} is not a shipped checkpoint (shipped: {names}); "
            "a file is given by its path, e.g. runs/NAME/TIME/policy.pt or ./FILE"
        )
    return DIR / f"{name}.pt"
