"""Episode recordings: frames of `render_rgb` collected while an episode runs, saved as GIF or MP4,
and single frames as PNG (regions, goals, subgoal markers and agents drawn)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .render import render_rgb

if TYPE_CHECKING:
    from .envs.core import MAPFCore


def save_png(image: np.ndarray, path: str | Path) -> None:
    """Write an (H, W, 3) uint8 image as PNG (needs Pillow: pip install 'helsa-mapf[render]')."""
    try:
        from PIL import Image
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("writing PNG needs Pillow: pip install 'helsa-mapf[render]'") from err
    Image.fromarray(image).save(path)


class EpisodeRecorder:
    """Call it with the core after every primitive step (and once after reset) to collect frames;
    keeps every `every`-th step so long episodes stay a reasonable size."""

    def __init__(self, every: int = 1, cell_px: int | None = None):
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self.every = every
        self.cell_px = cell_px
        self.frames: list[np.ndarray] = []

    def __call__(self, core: MAPFCore) -> None:
        if core.sim.t % self.every == 0 or core.terminated or core.truncated:
            self.frames.append(render_rgb(core, self.cell_px))

    def save(self, path: str | Path, fps: int = 8) -> Path:
        """Write the frames as `.gif` (Pillow) or `.mp4` (needs imageio-ffmpeg), and the last frame as
        a PNG next to it; returns the animation's path."""
        path = Path(path)
        if not self.frames:
            raise ValueError("no frames recorded")
        if path.suffix not in (".gif", ".mp4"):
            raise ValueError(f"animation path must end in .gif or .mp4, got {path.name!r}")
        try:
            import imageio.v3 as iio
        except ImportError as err:  # pragma: no cover - depends on the install
            raise ImportError("writing animations needs imageio: pip install 'helsa-mapf[render]'") from err
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix == ".gif":
            iio.imwrite(path, np.stack(self.frames), duration=1000 / fps, loop=0)
        else:
            iio.imwrite(path, np.stack(self.frames), fps=fps, codec="libx264")
        save_png(self.frames[-1], path.with_suffix(".png"))
        return path
