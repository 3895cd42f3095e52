"""The golden traces replay exactly: every case of tests/golden/record.py, rerun now, gives the arrays
its .npz file recorded (actions, positions, rewards, flags, durations, metrics, and the per-step CRCs
of the observations and infos). Rerecord only for an intended change of behaviour."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

GOLDEN = Path(__file__).parent / "golden"
_spec = importlib.util.spec_from_file_location("golden_record", GOLDEN / "record.py")
record = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(record)

ENV_CASES = [name for name in record.CASES if name != "learned_40"]


def assert_replays(name: str) -> None:
    stored = np.load(GOLDEN / f"{name}.npz")
    now = record.CASES[name]()
    assert sorted(now) == sorted(stored.files), name
    for key in stored.files:
        want, got = stored[key], now[key]
        assert got.shape == want.shape, f"{name}/{key}: shape {got.shape}, recorded {want.shape}"
        same = (got == want) | (np.isnan(got) & np.isnan(want) if got.dtype.kind == "f" else False)
        if not same.all():
            first = np.argwhere(~same)[0]
            raise AssertionError(
                f"{name}/{key} differs first at index {tuple(first)}: {got[tuple(first)]!r}, "
                f"recorded {want[tuple(first)]!r}"
            )


def test_every_case_has_a_file_and_the_files_are_small():
    files = sorted(p.stem for p in GOLDEN.glob("*.npz"))
    assert files == sorted(record.CASES)
    assert max(p.stat().st_size for p in GOLDEN.glob("*.npz")) < 64 * 1024


def test_cases_cover_both_levels_single_and_batched():
    stored = {name: np.load(GOLDEN / f"{name}.npz") for name in ENV_CASES}
    vector = [n for n in stored if "vector" in n]
    assert {stored[n]["actions"].shape[1] for n in vector} >= {1, 2, 3}  # B = 1 and B > 1
    assert any(n.startswith("options") for n in vector) and any(n.startswith("vector") for n in vector)
    # episodes end inside the traces, by termination and by truncation, and the vector envs autoreset
    assert all(len(stored[n]["metrics"]) >= 1 for n in stored)
    assert any(stored[n]["terminated"].any() for n in stored)
    assert any(stored[n]["truncated"].any() for n in stored)
    assert any(len(stored[n]["metrics"]) > stored[n]["actions"].shape[1] for n in vector)


@pytest.mark.parametrize("name", ENV_CASES)
def test_golden_trace_replays(name):
    assert_replays(name)


def test_learned_checkpoint_trace_replays(one_torch_thread):
    if record.find_checkpoint() is None:
        pytest.skip(
            f"no shipped checkpoint has the recorded sha256 {record.CHECKPOINT_SHA256} "
            f"({record.CHECKPOINT_NAME} when recorded): the learned trace cannot replay"
        )
    assert_replays("learned_40")
