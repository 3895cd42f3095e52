"""Frames of an episode: an RGB array (regions, goals, subgoal targets, agents) and ANSI text."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .envs.core import MAPFCore

FREE = np.array([250, 250, 250], dtype=np.uint8)
OBSTACLE = np.array([64, 64, 72], dtype=np.uint8)
BORDER = np.array([120, 160, 220], dtype=np.uint8)


def agent_colors(m: int) -> np.ndarray:
    """(m, 3) uint8 distinct-ish colours: golden-ratio hues at full saturation."""
    hue = (np.arange(m) * 0.618033988749895) % 1.0
    k = (np.array([5.0, 3.0, 1.0])[None, :] + hue[:, None] * 6.0) % 6.0
    rgb = 1.0 - np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0) * 0.85
    return (rgb * 230).astype(np.uint8)


def default_cell_px(shape: tuple[int, int]) -> int:
    return int(np.clip(800 // max(shape), 2, 16))


def render_rgb(core: MAPFCore, cell_px: int | None = None) -> np.ndarray:
    """(H*px, W*px, 3) uint8 frame: obstacles, region borders, goals (hollow), agents (filled), and a
    dot in each agent's colour on the nearest cell of its subgoal region."""
    inst = core.instance
    h, w = inst.shape
    px = cell_px or default_cell_px((h, w))
    cells = np.where(inst.obstacles[..., None], OBSTACLE, FREE)
    img = np.repeat(np.repeat(cells, px, axis=0), px, axis=1)
    hr, wr = core.regions.region_shape
    if px >= 3:
        img[np.arange(hr, h, hr) * px, :] = BORDER
        img[:, np.arange(wr, w, wr) * px] = BORDER
    colors = agent_colors(core.num_agents)
    goals = inst.goals
    positions = core.positions()
    ring = np.ones((px, px), dtype=bool)
    if px >= 4:
        ring[1:-1, 1:-1] = False
    _stamp(img, goals, ring, colors, px)
    inner = np.zeros((px, px), dtype=bool)
    m = max(1, px // 5) if px >= 4 else 0
    inner[m : px - m, m : px - m] = True
    _stamp(img, positions, inner, colors, px)
    if px >= 6:
        # subgoal marker: the cell of the target region nearest to the agent
        origin = core.regions.origin[core.sub_target]
        extent = core.regions.extent[core.sub_target]
        near = np.clip(positions, origin, origin + extent - 1)
        dot = np.zeros((px, px), dtype=bool)
        c = px // 2
        dot[c - 1 : c + 1, c - 1 : c + 1] = True
        away = core.sub_dir != 0
        _stamp(img, near[away], dot, colors[away], px)
    return img


def _stamp(img: np.ndarray, cells: np.ndarray, shape: np.ndarray, colors: np.ndarray, px: int) -> None:
    """Paint `shape` (px, px bool) at each cell in its colour, all cells at once."""
    dr, dc = np.nonzero(shape)
    rows = cells[:, 0, None] * px + dr[None, :]
    cols = cells[:, 1, None] * px + dc[None, :]
    img[rows, cols] = colors[:, None, :]


def render_ansi(core: MAPFCore) -> str:
    """Text frame: `@` obstacle, `.` free, `A` agent, `*` agent on its goal, `g` an empty goal cell."""
    inst = core.instance
    h, w = inst.shape
    grid = np.where(inst.obstacles, "@", ".").astype("<U1")
    grid[inst.goals[:, 0], inst.goals[:, 1]] = "g"
    pos = core.positions()
    grid[pos[:, 0], pos[:, 1]] = np.where(core.sim.on_goal, "*", "A")
    sim = core.sim
    head = (
        f"step {sim.t}/{core.config.max_episode_steps}  on goal {int(sim.on_goal.sum())}/"
        f"{core.num_agents}  CA {sim.collisions_agents}  CO {sim.collisions_obstacles}"
    )
    return "\n".join([head, *("".join(row) for row in grid)]) + "\n"


def render(core: MAPFCore, mode: str) -> np.ndarray | str | None:
    """A frame in `mode`: "rgb_array" (array), "ansi" (string) or "human" (printed, returns None)."""
    if mode == "rgb_array":
        return render_rgb(core)
    text = render_ansi(core)
    if mode == "human":
        print(text, end="")
        return None
    return text
