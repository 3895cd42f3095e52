"""`helsa_torchrl.decision.DecisionRule`: checks beside its fields, one label, the config group and
the keys of files written before it."""

from __future__ import annotations

import pytest

from helsa_torchrl.config import config_from_dict, config_to_dict, load_config, validate
from helsa_torchrl.decision import DecisionRule, stored_rule
from helsa_torchrl.legacy import DECISION_KEYS, migrate_config


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"greedy": "yes"}, "greedy = 'yes' (must be true or false)"),
        ({"no_return": 1}, "no_return = 1 (must be true or false)"),
        ({"temperature": 0}, "temperature = 0 (must be a finite number > 0)"),
        ({"temperature": float("inf")}, "temperature = inf (must be a finite number > 0)"),
        ({"occupied_penalty": -1.0}, "occupied_penalty = -1.0 (must be a finite number >= 0)"),
        ({"occupied_penalty": True}, "occupied_penalty = True (must be a finite number >= 0)"),
        ({"shield": "cbs"}, "shield = 'cbs' (must be null or one of ['pibt'])"),
    ],
)
def test_a_bad_field_fails_naming_it_and_its_value(fields, message):
    with pytest.raises(ValueError) as info:
        DecisionRule(**fields)
    assert str(info.value) == message


def test_label_names_what_differs_from_the_plain_argmax():
    assert DecisionRule().label() == ""
    assert DecisionRule(greedy=False).label() == ":sampled"
    rule = DecisionRule(greedy=False, temperature=1.5, occupied_penalty=6, no_return=True, shield="pibt")
    assert rule.label() == ":sampled-T1.5:occupied-6:no-return:pibt-shielded"
    assert DecisionRule(temperature=2.0).label() == ""  # the argmax ignores the temperature
    assert rule.occupied_penalty == 6.0 and isinstance(rule.occupied_penalty, float)


def test_replace_keeps_the_fields_given_as_none_and_of_rejects_unknown_keys():
    rule = DecisionRule(greedy=False, occupied_penalty=6.0)
    assert rule.replace(temperature=None, greedy=None) == rule
    assert rule.replace(occupied_penalty=0, no_return=True) == DecisionRule(False, 1.0, 0.0, True)
    assert DecisionRule.of(None) == DecisionRule() and DecisionRule.of(rule) is rule
    with pytest.raises(ValueError, match=r"decision: unknown key\(s\) \['temp'\]; known: \["):
        DecisionRule.of({"temp": 2.0})


def test_the_config_group_is_the_rule_and_validate_names_decision_fields():
    cfg = load_config(["decision.greedy=false", "decision.occupied_penalty=6", "decision.shield=pibt"])
    assert DecisionRule.of(cfg.decision) == DecisionRule(greedy=False, occupied_penalty=6.0, shield="pibt")
    assert DecisionRule.of(load_config([]).decision) == DecisionRule()  # the schema's defaults
    with pytest.raises(ValueError, match=r"decision\.temperature = -1\.0 \(must be a finite number > 0\)"):
        validate(load_config(["decision.temperature=-1"]))
    with pytest.raises(ValueError, match="eval_greedy"):  # the root keys of before are gone
        load_config(["eval_greedy=false"])


def test_a_config_written_before_the_group_keeps_its_rule():
    """0.1.0's and the shipped files' stored configs hold the rule in root keys; read, they move into
    ``decision`` and nothing else changes."""
    new = config_to_dict(load_config(["+experiment=smoke"]))
    old = {key: value for key, value in new.items() if key != "decision"}
    old.update(eval_greedy=False, eval_temperature=1.5, eval_occupied_penalty=6.0, eval_no_return=True)
    old["shield"] = None
    assert set(DECISION_KEYS) <= set(old)
    moved = migrate_config(old)
    assert not set(DECISION_KEYS) & set(moved) and {k: v for k, v in moved.items() if k != "decision"} == {
        k: v for k, v in new.items() if k != "decision"
    }
    want = DecisionRule(greedy=False, temperature=1.5, occupied_penalty=6.0, no_return=True)
    assert stored_rule(old) == want == DecisionRule.of(config_from_dict(old).decision)
    assert migrate_config(new) == new and stored_rule(None) == DecisionRule()


def test_removed_env_options_leave_stored_configs():
    """``heuristic_margin`` (no effect, removed): a stored config that has it still loads."""
    old = config_to_dict(load_config([]))
    old["env"]["heuristic_margin"] = 10
    assert "heuristic_margin" not in migrate_config(old)["env"]
    assert config_from_dict(old).env == load_config([]).env
    with pytest.raises(ValueError, match="heuristic_margin"):
        load_config(["env.heuristic_margin=10"])


@pytest.mark.parametrize(
    ("comm", "attention", "mode"),
    [(False, False, "none"), (False, True, "none"), (True, False, "mean"), (True, True, "attention")],
)
def test_the_comm_switches_of_before_become_one_mode(comm, attention, mode):
    """A stored config with the boolean ``comm`` / ``attention`` pair of before 0.2.0 reads as the one
    ``model.comm`` mode (attention without comm was rejected then: no communication); the new key is
    the only one on the command line."""
    old = config_to_dict(load_config(["+experiment=smoke"]))
    old["model"] = {
        **{k: v for k, v in old["model"].items() if k != "comm"},
        "comm": comm,
        "attention": attention,
    }
    moved = migrate_config(old)["model"]
    assert moved["comm"] == mode and "attention" not in moved
    assert config_from_dict(old).model == load_config(["+experiment=smoke", f"model.comm={mode}"]).model
    with pytest.raises(ValueError, match="attention"):
        load_config(["model.attention=false"])
    with pytest.raises(ValueError, match="model.comm"):
        validate(load_config(["model.comm=gossip"]))


@pytest.mark.parametrize(
    ("hierarchy", "meta", "mode"),
    [(False, "learned", "goal"), (True, "learned", "learned"), (True, "shortest_route", "shortest_route")],
)
def test_the_flat_switch_of_before_becomes_the_goal_upper_level(hierarchy, meta, mode):
    """A stored config with ``hierarchy`` (before 0.2.0) reads as one ``meta_controller``: false is
    ``goal`` (flat), true keeps its upper level; ``hierarchy`` is no longer a key."""
    old = config_to_dict(load_config(["+experiment=smoke"]))
    old.update(hierarchy=hierarchy, meta_controller=meta)
    moved = migrate_config(old)
    assert moved["meta_controller"] == mode and "hierarchy" not in moved
    assert config_from_dict(old).meta_controller == mode
    with pytest.raises(ValueError, match="hierarchy"):
        load_config(["hierarchy=false"])
    with pytest.raises(
        ValueError,
        match=r"meta_controller = 'flat' \(must be one of \['learned', 'shortest_route', 'goal'\]\)",
    ):
        validate(load_config(["meta_controller=flat"]))
