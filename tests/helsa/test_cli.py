"""The commands' output (`helsa_torchrl.cli`): the main job prints no third-party warning, no TorchRL
INFO log and no empty progress bar; bad input prints one line naming the field and the value, in the
syntax of the command that raised it, without Hydra's trailer, and exits with status 2."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from helsa_torchrl.cli import one_line
from helsa_torchrl.config import load_config, validate

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
ENV.pop("HYDRA_FULL_ERROR", None)
ENV.pop("RL_LOGGING_LEVEL", None)
# the main job (+experiment=quickstart) with its imitation cut to a few episodes and one short
# evaluation case: the same phases (imitation, DAgger, no COMA frames, evaluation) in seconds
QUICK = [
    "+experiment=quickstart",
    "algorithm.imitation.episodes=4",
    "algorithm.imitation.dagger_rounds=1",
    "algorithm.imitation.dagger_episodes=2",
    "eval_cases=1",
    "eval_scales=[40]",
]


def run(module: str, *args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", module, *args]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600, env=ENV)


def test_the_main_job_prints_no_warning_and_no_empty_progress_bar(tmp_path):
    proc = run("helsa_torchrl.train", *QUICK, f"hydra.run.dir={tmp_path}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    output = proc.stdout + proc.stderr
    lines = output.replace("\r", "\n").splitlines()
    assert not [line for line in lines if re.search("warning", line, re.IGNORECASE)], output[-3000:]
    assert "0frame" not in output and "[torchrl][INFO]" not in output, output[-3000:]
    assert "| 40x40/8 | helsa:quickstart:sampled:occupied-6 (ours) | 1 |" in proc.stdout
    assert (tmp_path / "policy.pt").is_file()


BAD_INPUT = [
    # an unknown scale: the Hydra command's own field, not the harness's --map-size
    ("evaluate", ["checkpoint=pretrained", "eval_scales=[41]"], ["eval_scales = [41]", "eval_scales=[40,"]),
    ("train", ["+experiment=smoke", "eval_scales=[41]"], ["eval_scales = [41]", "eval_scales=[40,"]),
    ("reproduce", ["table2", "scales=[41]"], ["scales = [41]", "scales=[40,"]),
    # composing: an unknown key, a value of the wrong type, a missing experiment
    ("evaluate", ["checkpoint=pretrained", "nosuchkey=1"], ["'nosuchkey'", "+nosuchkey=1"]),
    ("train", ["+experiment=smoke", "env.region_size=x"], ["env.region_size=x", "Value 'x'"]),
    ("train", ["+experiment=nope"], ["experiment/nope", "smoke, upper"]),
    ("evaluate", ["checkpoint=pretrained", "eval_scales=[41"], ["cannot parse 'eval_scales=[41'"]),
    # the config check, and a name of before 0.2.0
    ("train", ["+experiment=smoke", "total_frames=-1"], ["total_frames = -1 (must be"]),
    ("evaluate", ["checkpoint=pretrained_helsa"], ["checkpoint = 'pretrained_helsa'", "'pretrained'"]),
]


@pytest.mark.parametrize(("command", "args", "words"), BAD_INPUT)
def test_bad_input_prints_one_line_naming_the_field_and_value(tmp_path, command, args, words):
    module = f"helsa_torchrl.{command}"
    proc = run(module, *args, f"out_dir={tmp_path / 'out'}", f"hydra.run.dir={tmp_path / 'hydra'}")
    assert proc.returncode == 2, proc.stderr[-3000:]
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{module}: "), proc.stderr
    for word in words:
        assert word in lines[0], lines[0]
    assert "--map-size" not in lines[0] and "HYDRA_FULL_ERROR" not in proc.stderr
    assert proc.stdout == "" and not (tmp_path / "out").exists()


def test_hydra_full_error_still_gives_the_traceback(tmp_path):
    env = {**ENV, "HYDRA_FULL_ERROR": "1"}
    cmd = [sys.executable, "-m", "helsa_torchrl.train", "+experiment=smoke", "total_frames=-1"]
    cmd += [f"hydra.run.dir={tmp_path}"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode != 0 and "Traceback" in proc.stderr
    assert "ValueError: invalid HELSA config:" in proc.stderr


def test_one_line_joins_a_composition_error_and_its_cause():
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException

    from helsa_torchrl.config import conf_dir

    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        with pytest.raises(HydraException) as info:
            compose("config", ["env.region_size=x"])
    assert one_line(info.value) == (
        "Error merging override env.region_size=x; Value 'x' of type 'str' could not be converted to Integer"
    )
    with pytest.raises(ValueError) as info:
        validate(load_config(["+experiment=smoke", "eval_cases=0", "eval_workers=0"]))
    assert "\n" in str(info.value) and one_line(info.value) == (
        "invalid HELSA config: eval_cases = 0 (must be an int >= 1); eval_workers = 0 (must be an int >= 1)"
    )
