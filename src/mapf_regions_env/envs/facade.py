"""What every facade over `MAPFCore` shares: the render-mode check, per-agent dicts built from stacked
arrays, and read access to the episode (state, metrics, positions, instance, frames)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..instances import Instance
from ..render import render
from .core import MAPFCore

RENDER_MODES = ["rgb_array", "ansi", "human"]  # human: print the ANSI frame


def check_render_mode(mode: str | None) -> str | None:
    if mode is not None and mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be one of {RENDER_MODES} or None, got {mode!r}")
    return mode


def per_agent(names: list[str], arrays: dict[str, np.ndarray]) -> dict[str, dict[str, Any]]:
    """{name: {key: row}} from stacked (M, ...) arrays; iterating an array yields its rows as views."""
    keys = list(arrays)
    return {name: dict(zip(keys, rows)) for name, rows in zip(names, zip(*arrays.values()))}


def info_dicts(names: list[str], arrays: dict[str, np.ndarray], metrics: dict | None) -> dict[str, dict]:
    """Per-agent infos of plain Python scalars, with the final `metrics` in each when given."""
    infos = per_agent(names, {k: v.tolist() for k, v in arrays.items()})
    if metrics is not None:
        for info in infos.values():
            info["metrics"] = metrics
    return infos


class CoreFacade:
    """Mixin: read access to the episode that `self.core` runs."""

    core: MAPFCore
    render_mode: str | None

    def state(self) -> np.ndarray:
        """Global state (3, H, W) uint8: obstacles, agents, goals."""
        return self.core.state()

    def metrics(self) -> dict[str, float]:
        """The paper's metrics (IV-A) for the episode so far; see `Simulator.metrics`."""
        return self.core.metrics()

    def positions(self) -> np.ndarray:
        """(M, 2) int array of (row, col) in agent order."""
        return self.core.positions()

    @property
    def instance(self) -> Instance | None:
        return self.core.instance

    def render(self):
        if self.render_mode is None or self.core.instance is None:
            return None
        return render(self.core, self.render_mode)

    def close(self) -> None:
        pass
