"""The decision rule: how a learned HELSA policy turns its networks' outputs into moves and subgoals.

One value, `DecisionRule`, travels from the config (``decision.*``) and each checkpoint (the rule it
was evaluated with after training) to the policy, the evaluation, the reproduction and the labels of
their rows. It imports neither torch nor torchrl.

    python -m helsa_torchrl.evaluate checkpoint=pretrained decision.shield=pibt
    python -m helsa_torchrl.evaluate checkpoint=pretrained_flat decision.greedy=true
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from .legacy import migrate_config

SHIELDS = ("pibt",)  # collision shields (`shield=None`: none)

__all__ = ["SHIELDS", "DecisionRule", "stored_rule"]


@dataclass(frozen=True)
class DecisionRule:
    """greedy: the actor's masked argmax (False: a sample, seeded per case).
    temperature: sampled moves are drawn from logits / temperature (> 1: flatter).
    occupied_penalty: > 0 lowers the logits of moves into cells the agent sees occupied (its own
        observation, not a shield).
    no_return: a learned upper level's choice straight back into the region the agent came from
        becomes the shortest route's (not in the paper).
    shield: "pibt" resolves the actor's moves into conflict-free ones (`PIBTShield`); None: none.
    """

    greedy: bool = True
    temperature: float = 1.0
    occupied_penalty: float = 0.0
    no_return: bool = False
    shield: str | None = None

    def __post_init__(self) -> None:
        for name in ("greedy", "no_return"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} = {getattr(self, name)!r} (must be true or false)")
        for name, low in (("temperature", 0.0), ("occupied_penalty", None)):
            value = getattr(self, name)
            number = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            if not number or (value <= 0 if low is not None else value < 0):
                rule = "must be a finite number > 0" if low is not None else "must be a finite number >= 0"
                raise ValueError(f"{name} = {value!r} ({rule})")
            object.__setattr__(self, name, float(value))
        if self.shield not in (None, *SHIELDS):
            raise ValueError(f"shield = {self.shield!r} (must be null or one of {list(SHIELDS)})")

    @classmethod
    def of(cls, data: Mapping[str, Any] | DecisionRule | None) -> DecisionRule:
        """The rule of a ``decision`` mapping (a config group or a dict; None: the default rule)."""
        if data is None or isinstance(data, DecisionRule):
            return data or cls()
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"decision: unknown key(s) {unknown}; known: {sorted(known)}")
        return cls(**{key: data[key] for key in data})

    def replace(self, **given: Any) -> DecisionRule:
        """This rule with each of `given` that is not None in its place (None: keep this one's)."""
        return DecisionRule.of({**self.as_dict(), **{k: v for k, v in given.items() if v is not None}})

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def label(self) -> str:
        """The rule as a row label's tail: ``:sampled`` (``:sampled-T<t>`` at a temperature other than
        1), ``:occupied-<penalty>``, ``:no-return`` and ``:<shield>-shielded`` where they apply ("" for
        the plain argmax)."""
        label = ""
        if not self.greedy:
            label += ":sampled" + (f"-T{self.temperature:g}" if self.temperature != 1 else "")
        label += f":occupied-{self.occupied_penalty:g}" if self.occupied_penalty else ""
        label += ":no-return" if self.no_return else ""
        return label + (f":{self.shield}-shielded" if self.shield else "")


def stored_rule(config: Mapping[str, Any] | None) -> DecisionRule:
    """The rule a checkpoint's stored training config holds (the default rule without one)."""
    return DecisionRule.of(migrate_config(config or {}).get("decision"))
