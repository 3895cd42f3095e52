"""The one epsilon schedule (`helsa_torchrl.schedules`) and the explorers that take its values."""

from __future__ import annotations

import pytest

from helsa_torchrl import schedules, train
from helsa_torchrl.config import load_config
from helsa_torchrl.schedules import LinearEpsilon, epsilon_at


def test_linear_epsilon_values():
    s = LinearEpsilon(1.0, 0.05, 100)
    assert [s(d) for d in (0, 50, 100, 500)] == [1.0, pytest.approx(0.525), 0.05, 0.05]
    assert LinearEpsilon(1.0, 0.0, 100)(25) == 0.75
    assert LinearEpsilon(0.5, 0.1, 0)(0) == 0.1  # no annealing: the end value from the start
    assert epsilon_at(50, 1.0, 0.0, 100) == 0.5 and epsilon_at(3, 1.0, 0.05, 0) == 0.05
    assert train.epsilon_at is schedules.epsilon_at  # the trainer uses this schedule, no copy


def test_linear_epsilon_from_the_config():
    cfg = load_config(["+experiment=smoke"])
    s = LinearEpsilon.from_config(cfg.algorithm.upper)
    up = cfg.algorithm.upper
    assert (s.start, s.end, s.anneal_steps) == (up.eps_start, up.eps_end, up.eps_anneal_steps)
    assert s(up.eps_anneal_steps // 2) == pytest.approx((up.eps_start + up.eps_end) / 2)
    paper = LinearEpsilon.from_config(load_config([]).algorithm.upper)
    assert (paper.start, paper.end, paper.anneal_steps) == (1.0, 0.05, 50_000)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(start=1.2), "start must be a number in \\[0, 1\\], got 1.2"),
        (dict(end=-0.1), "end must be a number in \\[0, 1\\], got -0.1"),
        (dict(start=0.1, end=0.5), "end must be <= start = 0.1, got 0.5"),
        (dict(anneal_steps=-1), "anneal_steps must be an int >= 0, got -1"),
        (dict(anneal_steps=2.5), "anneal_steps must be an int >= 0, got 2.5"),
    ],
)
def test_linear_epsilon_rejects_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        LinearEpsilon(**kwargs)


def test_decisions_must_not_be_negative():
    with pytest.raises(ValueError, match="decisions must be >= 0, got -1"):
        LinearEpsilon()(-1)
