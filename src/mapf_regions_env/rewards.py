"""Every reward of both levels, vectorised over agents; `MAPFCore` and `OptionsCore` call these.

Primitive level (paper II-B.3, `EnvConfig`): the intrinsic reward, a step penalty off the goal plus
`subgoal_reward` per accomplished subgoal (entering the subgoal region, arriving on the goal vertex),
`collision_penalty` on a collision, and the opt-in `progress_reward` shaping. Options level (paper
II-A, `OptionsConfig`): the extrinsic reward F per arrival on the goal vertex and the opt-in
`region_progress_reward` shaping. A joint (gymnasium) view's scalar reward is `team_reward`.
"""

from __future__ import annotations

import numpy as np

from .config import EnvConfig, OptionsConfig
from .regions import RegionRoutes


class IntrinsicReward:
    """The primitive level's per-agent rewards of B instances (B * M agents, instance b's at
    [b * M, (b + 1) * M)); holds the "paid once" bookkeeping of their episodes."""

    def __init__(self, config: EnvConfig):
        self.config = config
        self.paid_region = np.zeros((0, 0), dtype=bool)
        self.paid_goal = np.zeros(0, dtype=bool)

    def reset(self, num_agents: int, num_regions: int, agents: np.ndarray | slice | None = None) -> None:
        """Nothing paid yet for `agents` (default all) of `num_agents` with `num_regions` regions."""
        if not self.config.subgoal_reward_once:
            return
        if agents is None or self.paid_region.shape != (num_agents, num_regions):
            self.paid_region = np.zeros((num_agents, num_regions), dtype=bool)
            self.paid_goal = np.zeros(num_agents, dtype=bool)
        else:
            self.forget(agents)

    def forget(self, agents: np.ndarray) -> None:
        """Nothing paid yet for `agents`, which got new goals (lifelong): new targets, new payments."""
        if self.config.subgoal_reward_once:
            self.paid_region[agents] = False
            self.paid_goal[agents] = False

    def __call__(
        self,
        entered: np.ndarray | None,
        region: np.ndarray,
        arrived: np.ndarray | None,
        channels: np.ndarray | None,
        actions: np.ndarray,
        moved: np.ndarray | None,
        hit: np.ndarray | bool,
        collided: np.ndarray,
        on_goal: np.ndarray,
        num_on_goal: np.ndarray | int,
    ) -> np.ndarray:
        """(B, M) rewards of one primitive step, from (B * M,) agent arrays and (B,) `hit` (any
        collision in the instance) and `num_on_goal`; for one instance a plain bool and int give (M,)
        rewards (scalar arithmetic, the single env's cheap path).

        entered: agents that entered their subgoal region this step, `region` their region now;
        arrived: agents that arrived on their goal vertex (None for neither, the common step);
        channels: with `progress_reward`, the (B * M, 4) heuristic channels at each agent's cell before
        the move (a move is closer to the subgoal where its channel is set); actions: the moves;
        moved: who changed cell; collided: who collided.
        """
        cfg = self.config
        one = isinstance(num_on_goal, (int, np.integer))
        b = 1 if one else num_on_goal.size
        m = on_goal.size // b
        bonus = None
        if entered is not None:
            if cfg.subgoal_reward_once:
                ids = np.flatnonzero(entered)
                entered[ids] = ~self.paid_region[ids, region[ids]]
                self.paid_region[ids, region[ids]] = True
                paid = arrived & ~self.paid_goal
                self.paid_goal |= arrived
                arrived = paid
            bonus = cfg.subgoal_reward * (entered.astype(np.float64) + arrived)
        if cfg.progress_reward:
            closer = channels[np.arange(actions.size), np.maximum(actions - 1, 0)] > 0
            progress = cfg.progress_reward * np.where(moved, np.where(closer, 1.0, -1.0), 0.0)
            bonus = progress if bonus is None else bonus + progress
        if cfg.reward_mode == "team":
            if one:
                if hit:
                    return np.full(m, cfg.collision_penalty)
                value = cfg.step_penalty * (m - num_on_goal) / m
                return np.full(m, value if bonus is None else value + bonus.sum() / m)
            value = cfg.step_penalty * (m - num_on_goal) / m
            if bonus is not None:
                value = value + bonus.reshape(b, m).sum(axis=1) / m
            value = np.where(hit, cfg.collision_penalty, value)
            return np.repeat(value[:, None], m, axis=1)
        rewards = cfg.step_penalty * ~on_goal
        if bonus is not None:
            rewards = rewards + bonus
        if np.any(hit):
            rewards[collided] = cfg.collision_penalty
        return rewards if one else rewards.reshape(b, m)


def extrinsic_reward(config: OptionsConfig, arrived: np.ndarray) -> np.ndarray:
    """(M,) F of one primitive step: `extrinsic_reward` per arrival on the goal vertex."""
    return config.extrinsic_reward * arrived


def region_progress(
    config: OptionsConfig,
    routes: RegionRoutes,
    agents: np.ndarray,
    part: np.ndarray,
    decided_part: np.ndarray,
) -> np.ndarray:
    """(k,) shaping of the options of `agents` that ended in region part `part`, in another region than
    the one they decided in (part `decided_part`): +c where it is closer to the agent's goal part in the
    route graph, else -c."""
    closer = routes.distance(agents, part) < routes.distance(agents, decided_part)
    return config.region_progress_reward * np.where(closer, 1.0, -1.0)


def team_reward(rewards: np.ndarray) -> float:
    """The scalar reward of a joint view: the mean of the per-agent rewards (at the primitive level in
    team mode every agent already gets this value; at the options level it is the mean F)."""
    return float(rewards.mean())
