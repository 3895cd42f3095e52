"""Checkpoints: the file format (`files`: save, load, inspect, export a policy file) and the ones
shipped with the package (`shipped`: ``<name>.pt`` in this folder, `resolve_checkpoint`).

Importing this package is torch-free (configs are checked without torch); the file functions import
torch when first used. ``python -m helsa_torchrl.checkpoints`` prints the shipped checkpoints.
"""

from __future__ import annotations

from typing import Any

from .shipped import (
    DIR,
    RENAMED,
    SHIPPED,
    Shipped,
    is_name,
    main,
    resolve_checkpoint,
    shipped_checkpoints,
    table,
)

__all__ = [
    "DIR",
    "RENAMED",
    "SHIPPED",
    "Shipped",
    "checkpoint_info",
    "command_line",
    "export_policy",
    "is_name",
    "load_checkpoint",
    "main",
    "resolve_checkpoint",
    "save_checkpoint",
    "shipped_checkpoints",
    "source_commit",
    "table",
]

_FILES = (
    "checkpoint_info",
    "command_line",
    "export_policy",
    "load_checkpoint",
    "save_checkpoint",
    "source_commit",
)


def __getattr__(name: str) -> Any:
    """The file functions of `files`, imported (with torch) on first use."""
    if name in _FILES:
        from . import files

        return getattr(files, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
