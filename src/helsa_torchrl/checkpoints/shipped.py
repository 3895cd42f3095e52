"""Checkpoints shipped with the package: ``<name>.pt`` in this package's folder (package data).

`resolve_checkpoint` is the one place where a checkpoint argument becomes a file: a value without a path
separator or suffix (``pretrained``) names a shipped file, anything else is a path. Every entry point
(`load_helsa_policy`, ``evaluate checkpoint=``, ``reproduce``, ``train resume=``) goes through it.
`SHIPPED` states each shipped file's role, recipe and headline figures; ``python -m
helsa_torchrl.checkpoints`` prints them beside what each file records (its command and commit).
Torch-free, so configs are checked without importing torch (reading a file's record imports it).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "DIR",
    "RENAMED",
    "SHIPPED",
    "Shipped",
    "is_name",
    "main",
    "resolve_checkpoint",
    "shipped_checkpoints",
    "table",
]

DIR = Path(__file__).resolve().parent


@dataclass(frozen=True)
class Shipped:
    """What a shipped checkpoint is for: its role, the command that makes it, its measured figures."""

    role: str
    recipe: str
    figures: str


_TRAIN = "python -m helsa_torchrl.train +experiment="
# name -> role, recipe and headline figures (docs/reproduction.md: Table II, the 100-case rows, Table III)
SHIPPED: dict[str, Shipped] = {
    "pretrained": Shipped(
        "the model to use: both levels learned (the IQL upper level over the imitated controller)",
        _TRAIN + "pretrained",
        "SR 1.00 / 1.00 / 0.99 / 0.94 / 1.00 / 0.87 at 40-400 (20 / 20 / 100 / 100 / 20 / 15 cases; "
        "the paper's HELSA 1.0 / 1.0 / 0.97 / 0.93 / 0.87 / 0.74)",
    ),
    "pretrained_flat": Shipped(
        "the controller trained and run flat (the whole map one region): Table III's w/o hierarchy, "
        "small maps",
        _TRAIN + "pretrained_flat",
        "SR 1.00 / 1.00 / 1.00 / 0.80 / 0.60 / 0.80 at 40-400 (20 / 20 / 20 / 5 / 5 / 5 cases); "
        "AS 60.55 at 80x80/32 (the paper's HELSA 65.85)",
    ),
    "variant_coma": Shipped(
        "Table III's COMA variant (no communication, no attention), imitated under the region route",
        _TRAIN + "variant_coma",
        "Table III SR with / without the hierarchy at 80-400: 1.00 / 1.00 / 0.80 / 1.00 / 0.80 and "
        "1.00 / 1.00 / 0.80 / 1.00 / 1.00 (20 / 20 / 5 / 5 / 5 cases)",
    ),
    "variant_coma_comm": Shipped(
        "Table III's COMA+Comm variant (no attention), imitated under the region route",
        _TRAIN + "variant_coma_comm",
        "Table III SR with / without the hierarchy at 80-400: 1.00 / 1.00 / 0.80 / 1.00 / 0.80 and "
        "1.00 / 1.00 / 0.80 / 1.00 / 1.00 (20 / 20 / 5 / 5 / 5 cases)",
    ),
}

# the names before 0.2.0 that no file has now -> what became of them
RENAMED: dict[str, str] = {
    "pretrained_helsa": "is called 'pretrained' since 0.2.0",
    "pretrained_route": (
        "was removed in 0.2.0: it is the lower level of 'pretrained', which runs it under the route "
        "with meta_controller=shortest_route"
    ),
    "pretrained_route_coma": "is called 'variant_coma' since 0.2.0",
    "pretrained_route_coma_comm": "is called 'variant_coma_comm' since 0.2.0",
    "pretrained_coma": "was removed in 0.2.0 (a flat-trained variant): use 'variant_coma'",
    "pretrained_coma_comm": "was removed in 0.2.0 (a flat-trained variant): use 'variant_coma_comm'",
}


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
    An unknown name raises `ValueError` naming `field`, the value and the shipped names (a name of
    before 0.2.0: what it became)."""
    if not is_name(checkpoint):
        return Path(checkpoint)
    name, names = os.fspath(checkpoint), shipped_checkpoints()
    if name not in names and name in RENAMED:
        raise ValueError(f"{field} = {name!r} {RENAMED[name]}")
    if name not in names:
        raise ValueError(
            f"{field} = {name!r} is not a shipped checkpoint (shipped: {names}); "
            "a file is given by its path, e.g. runs/NAME/TIME/policy.pt or ./FILE"
        )
    return DIR / f"{name}.pt"


def table() -> str:
    """The shipped checkpoints as a markdown table: name, role, recipe, the command and commit the file
    records, size and headline figures (one row per file here, registered or not)."""
    from .files import checkpoint_info  # torch: only when the files are read

    out = [
        "| name | role | recipe | made by (recorded command @ commit) | size | headline figures |",
        "|---|---|---|---|---|---|",
    ]
    for name in shipped_checkpoints():
        info = checkpoint_info(name)
        entry = SHIPPED.get(name, Shipped("(not registered)", "", ""))
        commit = (info["git_commit"] or "?")[:7]
        made = f"`{info['command'] or '?'}` @ {commit}"
        size = f"{info['size_bytes'] / 1e6:.2f} MB"
        recipe = f"`{entry.recipe}`" if entry.recipe else ""
        out.append(f"| {name} | {entry.role} | {recipe} | {made} | {size} | {entry.figures} |")
    total = sum((DIR / f"{name}.pt").stat().st_size for name in shipped_checkpoints())
    out.append(f"\n{len(shipped_checkpoints())} files, {total / 1e6:.2f} MB in all, in {DIR}")
    return "\n".join(out)


def main() -> None:
    """``python -m helsa_torchrl.checkpoints``: print `table`."""
    print(table())
