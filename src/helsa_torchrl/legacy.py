"""Stored training configs written by earlier versions, read in today's keys (checkpoints keep the
config they were trained with; the schema moves on)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

# the root keys of the decision rule before the `decision` group (0.1.0's files and the shipped ones)
DECISION_KEYS = {
    "eval_greedy": "greedy",
    "eval_temperature": "temperature",
    "eval_occupied_penalty": "occupied_penalty",
    "eval_no_return": "no_return",
    "shield": "shield",
}
REMOVED_ENV_KEYS = ("heuristic_margin",)  # env options that had no effect


def migrate_config(data: Mapping[str, Any]) -> dict[str, Any]:
    """`data` in today's keys: the decision rule's root keys moved into ``decision``, removed env
    options dropped, the model's comm/attention switches made one ``comm`` mode, ``hierarchy: false``
    made ``meta_controller: goal``; a config in today's keys comes back equal."""
    out = dict(data)
    legacy = {new: out.pop(old) for old, new in DECISION_KEYS.items() if old in out}
    if legacy:
        out["decision"] = {**legacy, **dict(out.get("decision") or {})}
    if isinstance(out.get("env"), Mapping) and any(key in out["env"] for key in REMOVED_ENV_KEYS):
        out["env"] = {k: v for k, v in out["env"].items() if k not in REMOVED_ENV_KEYS}
    if "hierarchy" in out:  # the flat switch of before the one meta_controller field
        if not out.pop("hierarchy"):
            out["meta_controller"] = "goal"
    model = out.get("model")
    if isinstance(model, Mapping) and isinstance(model.get("comm"), bool):
        model = dict(model)
        comm, attention = model.pop("comm"), model.pop("attention", True)  # the switches of before
        out["model"] = {**model, "comm": "attention" if comm and attention else "mean" if comm else "none"}
    return out
