"""Environment options, validated once, shared by every facade (PettingZoo, gymnasium, options level)."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

from .goal_files import GoalSequences, read_goal_file
from .instances import TABLE_I, Instance, as_shape

REWARD_MODES = ("team", "individual")
ON_GOAL = ("stay", "restart")
INVALID_SUBGOAL = ("shortest_route", "raise")


@dataclass
class EnvConfig:
    """Every option of the environment. `None` means "the paper's value for this map" (Table I).

    map_size: side or (height, width); taken from `instance` when one is given.
    num_agents: None -> Table I's count (robot density 0.005 off the table).
    max_episode_steps: None -> Table I's limit (6.4 x the longer side off the table).
    region_size: side or (H_r, W_r) of the regions; the last row/column of regions may be smaller.
    reward_mode: "team" (paper: mean reward, -5 for all on any collision) or "individual".
    subgoal_reward_once: pay the subgoal reward at most once per agent and target per episode, which
        closes the "step off and back onto the goal" loop; False pays every accomplishment.
    goal_approach: when the next part is the agent's goal part, the heuristic channels already point
        at the goal vertex, measured over the goal part and the parts next to it (the option still ends
        on entering that region). False gives the literal reading: channels toward the border until
        the agent is inside its goal part, then toward the goal inside that part.
    leave_part_farther: the heuristic channels count the cells just outside each map's domain (the
        agent's part, or the goal part and its neighbours) as infinitely far, so they point back into
        it and stepping out of the part, other than across the subgoal's border, reads as a step away
        from the subgoal, as every step away does on a flat map. False (default: the layer the shipped
        checkpoints were trained under) leaves those cells blank: such a step shows no channel either
        way, so PIBT ranks it like waiting and a blocked agent may wander into regions off its route.
    progress_reward: reward shaping, not in the paper (0 = off, the paper's rewards): +value for a
        move along one of the agent's heuristic channels (one step closer to its subgoal), -value for
        any other move, 0 for staying or being sent back by a collision. That is the potential-based
        shaping on -distance (Ng et al. 1999) except that moves keeping the distance also cost, so no
        cycle of moves earns anything; it gives the controller a dense signal (used by the quickstart).
    heuristic_cache_mb: bound on the memory of cached heuristic maps.
    on_goal: "stay" (one-shot: the episode ends when every agent is on its goal) or "restart"
        (lifelong: an agent that reaches its goal gets its next one at once; the episode only
        truncates at `max_episode_steps`). Next goals come from each agent's own seeded stream
        (`goal_streams.SeededGoals`) or from `goal_sequences`.
    goal_sequences: "" (none) or, with "restart", a goal-sequence file (`goal_files`, its path or a read
        `GoalSequences`) that gives each agent's start and goals; needs a fixed instance with those
        starts and first goals (`GoalSequences.instance`).
    """

    map_size: int | tuple[int, int] | None = None
    num_agents: int | None = None
    obstacle_density: float = 0.2
    fov: int = 11
    region_size: int | tuple[int, int] = 10
    max_episode_steps: int | None = None
    reward_mode: str = "team"
    step_penalty: float = -0.025
    subgoal_reward: float = 5.0
    collision_penalty: float = -5.0
    subgoal_reward_once: bool = True
    goal_approach: bool = True
    leave_part_farther: bool = False
    progress_reward: float = 0.0
    heuristic_cache_mb: float = 256.0
    on_goal: str = "stay"
    goal_sequences: str | GoalSequences = ""

    def resolve(self, instance: Instance | None) -> EnvConfig:
        """Check every field and fill the `None` defaults; returns a new config."""
        _check_int("fov", self.fov, minimum=1)  # also rejects 0 and negatives
        if self.fov % 2 == 0:
            raise ValueError(f"fov must be odd so the agent sits at the centre, got {self.fov}")
        region = as_shape(self.region_size, "region_size")
        if not (isinstance(self.obstacle_density, (int, float)) and 0.0 <= self.obstacle_density < 1.0):
            raise ValueError(f"obstacle_density must be in [0, 1), got {self.obstacle_density!r}")
        if self.reward_mode not in REWARD_MODES:
            raise ValueError(f"reward_mode must be one of {REWARD_MODES}, got {self.reward_mode!r}")
        for name in ("step_penalty", "subgoal_reward", "collision_penalty", "progress_reward"):
            _check_finite(name, getattr(self, name))
        if not self.heuristic_cache_mb > 0:
            raise ValueError(f"heuristic_cache_mb must be positive, got {self.heuristic_cache_mb!r}")
        if self.on_goal not in ON_GOAL:
            raise ValueError(f"on_goal must be one of {ON_GOAL}, got {self.on_goal!r}")
        sequences = self.goal_sequences
        if isinstance(sequences, str) and not sequences:
            sequences = None
        if sequences is not None:
            if self.on_goal != "restart":
                raise ValueError(f"goal_sequences needs on_goal='restart', got on_goal={self.on_goal!r}")
            if instance is None:
                raise ValueError("goal_sequences needs a fixed instance (GoalSequences.instance(obstacles))")
            if not isinstance(sequences, GoalSequences):
                sequences = read_goal_file(sequences, instance.obstacles)
            sequences.check_instance(instance)
        if instance is not None:
            if not isinstance(instance, Instance):
                raise ValueError(f"instance must be an Instance, got {type(instance).__name__}")
            shape = instance.shape
            if self.map_size is not None and as_shape(self.map_size, "map_size") != shape:
                raise ValueError(f"map_size {self.map_size!r} does not match the instance's map {shape}")
            if self.num_agents is not None and self.num_agents != instance.num_agents:
                raise ValueError(
                    f"num_agents {self.num_agents} does not match the instance's {instance.num_agents} agents"
                )
            agents = instance.num_agents
        else:
            shape = as_shape(40 if self.map_size is None else self.map_size, "map_size")
            table = TABLE_I.get(shape[0]) if shape[0] == shape[1] else None
            if self.num_agents is None:
                agents = table[0] if table else max(1, round(0.005 * shape[0] * shape[1]))
            else:
                agents = _check_int("num_agents", self.num_agents, minimum=1)
            free = shape[0] * shape[1] - round(self.obstacle_density * shape[0] * shape[1])
            if agents > free:
                raise ValueError(
                    f"num_agents = {agents} exceeds the {free} free cells of a {shape[0]}x{shape[1]} map "
                    f"at obstacle_density {self.obstacle_density}"
                )
        if self.max_episode_steps is None:
            table = TABLE_I.get(shape[0]) if shape[0] == shape[1] else None
            steps = table[2] if table else round(6.4 * max(shape))
        else:
            steps = _check_int("max_episode_steps", self.max_episode_steps, minimum=1)
        fields = dict(self.__dict__)
        fields.update(map_size=shape, num_agents=agents, region_size=region, max_episode_steps=steps)
        fields["goal_sequences"] = sequences
        return EnvConfig(**fields)


@dataclass
class OptionsConfig:
    """The options level's own options, on top of `EnvConfig` (see docs/options.md).

    region_view: side (odd) of the v x v window of regions each agent observes.
    extrinsic_reward: F per arrival on the goal vertex.
    region_progress_reward: opt-in shaping of F, not in the paper (0 = off): +c for an option that
        ends in a region closer to the goal region, -c for one that ends farther or as far.
    invalid_subgoal: what a subgoal direction the region graph does not allow does (the action space
        is Discrete(5) for every agent, `action_mask` tells the valid ones): "shortest_route" takes
        the env's shortest-route direction instead and flags it in `info["invalid_subgoal"]`;
        "raise" raises a ValueError (strict).
    """

    region_view: int = 5
    extrinsic_reward: float = 1.0
    region_progress_reward: float = 0.0
    invalid_subgoal: str = "shortest_route"

    def check(self) -> OptionsConfig:
        """Raise a ValueError naming the first bad field; returns self."""
        view = self.region_view
        if isinstance(view, bool) or not isinstance(view, numbers.Integral) or view < 1 or view % 2 == 0:
            raise ValueError(f"region_view must be a positive odd int, got {self.region_view!r}")
        for name in ("extrinsic_reward", "region_progress_reward"):
            _check_finite(name, getattr(self, name))
        if self.invalid_subgoal not in INVALID_SUBGOAL:
            raise ValueError(
                f"invalid_subgoal must be one of {INVALID_SUBGOAL}, got {self.invalid_subgoal!r}"
            )
        return self


def _check_finite(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")


def _check_int(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)
