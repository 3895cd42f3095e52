"""The README's main job: one episode at 40x40 / 8 agents, metrics printed, frames written as PNG."""

from __future__ import annotations

import json

import numpy as np
from PIL import Image

from mapf_regions_env import demo


def test_demo_writes_frames_and_prints_metrics(tmp_path, capsys):
    metrics = demo.main(["--out", str(tmp_path), "--seed", "3"])
    out = capsys.readouterr().out
    printed = json.loads(out[: out.rindex("}") + 1])
    assert set(printed) == set(metrics)
    assert printed["average_steps_lb"] <= printed["average_steps"] <= printed["steps"] <= 256
    image = np.asarray(Image.open(tmp_path / "episode.png"))
    assert image.shape == (40 * 16, 2 * 40 * 16 + 8, 3)  # first and last frame side by side
    assert (image == [64, 64, 72]).all(axis=-1).any()  # obstacles drawn
