"""`python -m helsa_torchrl.plot RUN_DIR`: a tiny run (imitation, then COMA and IQL) -> one PNG per level;
a folder without logs -> a clear error. Also checks the imitation rounds' scalars the figures read."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from helsa_torchrl.config import load_config
from helsa_torchrl.plot import plot_run, read_scalars
from helsa_torchrl.train import train

plt = pytest.importorskip("matplotlib.pyplot")

REPO = Path(__file__).resolve().parents[2]
TINY = [
    "+experiment=smoke",
    "total_frames=64",
    "eval_after_train=false",
    "checkpoint_interval=0",
    "max_train_time_s=null",
    "algorithm.imitation.episodes=2",
    "algorithm.imitation.dagger_rounds=1",
    "algorithm.imitation.dagger_episodes=1",
]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    with pytest.MonkeyPatch.context() as mp:  # tiny networks: one torch thread (train sets the count)
        mp.setenv("OMP_NUM_THREADS", "1")
        threads = torch.get_num_threads()
        try:
            train(load_config(TINY), out_dir=out, progress=False)
        finally:
            torch.set_num_threads(threads)
    return out


def plot_cli(*args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "helsa_torchrl.plot", *args]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)


def test_imitation_rounds_log_their_scalars(run_dir):
    imitation = read_scalars(run_dir)["imitation"]
    for name in (
        "loss_bc",
        "accuracy",
        "entropy",
        "driver_success",
        "driver_conflict_rate",
        "driver_stay_share",
    ):
        assert imitation[name].shape == (2, 2), name  # the expert round, then one DAgger round
    assert imitation["driver_conflict_rate"][0, 1] == 0.0  # PIBT drove round 0: no conflicts
    assert 0 < imitation["entropy"][0, 1] <= np.log(5)  # five moves at most


def test_one_figure_per_level(run_dir, tmp_path):
    proc = plot_cli(str(run_dir))
    assert proc.returncode == 0, proc.stderr[-3000:]
    paths = [Path(line) for line in proc.stdout.split()]
    assert [p.name for p in paths] == ["imitation.png", "lower.png", "upper.png"]
    for path in paths:
        assert path.parent == run_dir / "logs"
        image = plt.imread(path)
        assert image.shape[0] >= 300 and image.shape[1] >= 400, image.shape
        assert image[..., :3].std() > 0.05  # lines and text, not a blank canvas
    with pytest.raises(ValueError, match="no CSV logs under"):
        plot_run(tmp_path)
    proc = plot_cli(str(tmp_path))
    assert proc.returncode == 2 and f"run_dir = '{tmp_path}': no CSV logs" in proc.stderr
    assert not list(tmp_path.iterdir())
