"""`python -m helsa_torchrl.plot RUN_DIR`: a training run's CSV logs as figures, one PNG per level.

`helsa_torchrl.train` (``logger=csv``) writes one ``step,value`` file per scalar under
``RUN_DIR/logs/scalars/<level>/``: ``imitation`` (one row per imitation round, step = imitation
updates), ``lower`` and ``upper`` (one row per logged iteration, step = frames). Each level with logs
gets ``RUN_DIR/logs/<level>.png``: success rate (and BC accuracy), conflict and stay shares,
collisions per episode, losses, entropy; a panel appears only when its scalars were logged.
Needs matplotlib (the ``[plots]`` extra).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["PANELS", "main", "plot_run", "read_scalars"]

# (title, y label, scalar-name suffixes drawn in it); a scalar goes into the first panel that takes it
PANELS = (
    ("success rate", "share", ("success", "accuracy")),
    ("conflicts and stays", "share of agent-steps", ("conflict_rate", "stay_share")),
    ("collisions per episode", "count", ("collisions_agents", "collisions_obstacles")),
    ("losses", "loss", ("loss", "loss_bc", "loss_actor", "loss_critic")),
    ("entropy", "nats", ("entropy", "neg_log_prob")),
)
X_LABEL = {"imitation": "imitation updates"}  # the other levels log against frames


def read_scalars(run_dir: str | os.PathLike) -> dict[str, dict[str, np.ndarray]]:
    """level -> scalar name -> (n, 2) array of (step, value) rows, from ``RUN_DIR/logs/scalars``.
    A folder without CSV logs raises `ValueError` naming it."""
    root = Path(run_dir) / "logs" / "scalars"
    files = sorted(root.glob("*/*.csv")) if root.is_dir() else []
    out: dict[str, dict[str, np.ndarray]] = {}
    for path in files:
        rows = np.loadtxt(path, delimiter=",", ndmin=2)
        if rows.size:
            out.setdefault(path.parent.name, {})[path.stem] = rows[:, :2]
    if not out:
        raise ValueError(
            f"run_dir = {str(run_dir)!r}: no CSV logs under {root} "
            "(the folder of a helsa_torchrl.train run with logger=csv)"
        )
    return out


def plot_run(run_dir: str | os.PathLike) -> list[Path]:
    """Write ``RUN_DIR/logs/<level>.png`` for every level with logs; returns the paths."""
    scalars = read_scalars(run_dir)  # before matplotlib: a folder without logs fails first
    plt = _pyplot()
    written = []
    for level, series in sorted(scalars.items()):
        panels = []
        taken: set[str] = set()
        for title, ylabel, suffixes in PANELS:
            names = [n for n in sorted(series) if n not in taken and any(n.endswith(s) for s in suffixes)]
            taken.update(names)
            if names:
                panels.append((title, ylabel, names))
        if not panels:
            continue
        cols = min(3, len(panels))
        rows = -(-len(panels) // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.6 * rows), squeeze=False)
        for ax, (title, ylabel, names) in zip(axes.flat, panels):
            for name in names:
                data = series[name]
                ax.plot(data[:, 0], data[:, 1], marker="o" if len(data) < 20 else None, ms=3, label=name)
            ax.set_title(title)
            ax.set_xlabel(X_LABEL.get(level, "frames"))
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        for ax in list(axes.flat)[len(panels) :]:
            ax.set_visible(False)
        fig.suptitle(f"{Path(run_dir).resolve().name}: {level}")
        fig.tight_layout()
        path = Path(run_dir) / "logs" / f"{level}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise ValueError("plotting needs matplotlib: pip install 'helsa-mapf[plots]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def main(argv: Sequence[str] | None = None) -> None:
    """Parse RUN_DIR, write the figures, print their paths; a folder without logs exits 2."""
    parser = argparse.ArgumentParser(prog="python -m helsa_torchrl.plot", description=__doc__.split("\n")[0])
    parser.add_argument("run_dir", help="a training run's folder (the one holding logs/ and last.pt)")
    args = parser.parse_args(argv)
    try:
        paths = plot_run(args.run_dir)
    except ValueError as err:
        print(f"helsa_torchrl.plot: {err}", file=sys.stderr)
        sys.exit(2)
    for path in paths:
        print(path)


if __name__ == "__main__":
    main()
