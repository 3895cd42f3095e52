"""The primitive level as whole arrays: simulator + regions + subgoals + observations + rewards.

Every facade (PettingZoo ParallelEnv, gymnasium joint view, options level, the evaluation harness)
drives this one object; it never builds per-agent dicts.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..config import EnvConfig
from ..goal_streams import goal_stream
from ..heuristics import HeuristicCache
from ..instances import Instance, generate_instance
from ..observations import FovObserver, centre_channels
from ..regions import RegionRoutes, Regions
from ..rewards import IntrinsicReward
from ..routing import next_route_step, shortest_route
from ..simulator import Simulator, StepEvents

MetaControllerFn = Callable[["MAPFCore", np.ndarray], np.ndarray]


def allowed_directions(core, agents: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """(k,) bool: each direction is in 0..4 and allowed for its agent (``core.valid_directions``: a
    `MAPFCore` and its agents, or a `BatchedCore` and global agents)."""
    d = np.asarray(directions)
    in_range = (d >= 0) & (d <= 4)
    return in_range & core.valid_directions(agents)[np.arange(agents.size), np.clip(d, 0, 4)]


def valid_directions(part_edges: np.ndarray, part: np.ndarray, goal_part: np.ndarray) -> np.ndarray:
    """(k, 5) bool subgoal directions of agents in parts `part` (`part_edges`: their parts' rows of
    `Regions.part_edges`, a fresh array): 0 only in the goal part, 1..4 where the part has an edge."""
    part_edges[:, 0] = part == goal_part
    return part_edges


def check_directions(core, agents: np.ndarray, d: np.ndarray, what: str = "subgoal directions") -> None:
    """A ValueError unless `d` holds one allowed integer direction per agent of `agents`
    (``core.agent_name`` names the first bad one); `what` names the directions' source."""
    if d.shape != agents.shape or (d.size and d.dtype.kind not in "iu"):
        raise ValueError(f"{what} must be {agents.shape} integers, got {d.dtype} {d.shape}")
    ok = allowed_directions(core, agents, d)
    if not ok.all():
        k = int(np.flatnonzero(~ok)[0])
        valid = np.flatnonzero(core.valid_directions(agents[k : k + 1])[0]).tolist()
        raise ValueError(
            f"subgoal direction {int(d[k])} for {core.agent_name(int(agents[k]))} in region "
            f"{int(core.region[agents[k]])} is not allowed (valid: {valid})"
        )


def check_actions(actions: object, shape: tuple[int, ...]) -> np.ndarray:
    """`shape` ((M,) or (B, M)) int64 moves in 0..4, or a ValueError naming the bad value and agent."""
    a = np.asarray(actions)
    if a.shape != shape:
        raise ValueError(f"actions must have shape {shape}, got {a.shape}")
    if a.dtype.kind not in "iu":
        raise ValueError(f"actions must be integers in [0, 5), got dtype {a.dtype}")
    if a.min() < 0 or a.max() > 4:
        where = np.argwhere((a < 0) | (a > 4))[0]
        name = f"agent {where[-1]}" + (f" of env {where[0]}" if a.ndim == 2 else "")
        raise ValueError(f"action {a[tuple(where)].item()!r} for {name} is outside the action space [0, 5)")
    return a.astype(np.int64, copy=False)


def assign_subgoals(
    core,
    regions: Regions,
    agents: np.ndarray,
    d: np.ndarray,
    next_part: np.ndarray,
    goal_part: np.ndarray,
    reach: int,
) -> np.ndarray:
    """New subgoals for `agents` of either core (directions `d` from their regions, next parts
    `next_part`, goal parts `goal_part`): writes ``sub_dir``, ``sub_target``, ``sub_part``,
    ``needs_subgoal`` and ``heuristic_offset`` (the offset from an agent's cell to its FoV block in
    its heuristic map, which is centred on the goal's or the agent's region). Returns (k,) which read
    the goal vertex's map (in the goal part and, with ``goal_approach``, when the next part is the
    goal part); the others read the crossings' of the part edge taken."""
    region = core.region[agents]
    gm = next_part == goal_part if core.config.goal_approach else d == 0
    anchor = np.where(gm[:, None], core.goal_origin[agents], regions.origin[region])
    core.sub_dir[agents] = d
    core.sub_target[agents] = regions.neighbor[region, d]  # (neighbor[r, 0] is r)
    core.sub_part[agents] = next_part
    core.needs_subgoal[agents] = False
    core.heuristic_offset[agents] = reach - anchor
    return gm


def after_moves(
    core,
    state,
    ev: StepEvents,
    region: np.ndarray,
    cell_part: np.ndarray,
    channels: np.ndarray | None,
    actions: np.ndarray,
    frozen: np.ndarray | None = None,
) -> np.ndarray:
    """The rules after the moves, for either core (`MAPFCore` with its `Simulator` as `state`, or a
    `BatchedCore` as both): the intrinsic reward (II-B.3: step penalty off the goal, bonus per
    accomplished subgoal), then the options that end: on entering another region (`region`: each
    agent's now, int64; `cell_part`: the part of each cell) the agent gets a new subgoal
    (``core.new_subgoals``; `frozen`: instances that draw nothing), and at the options level its
    ``needs_subgoal`` is set, as on arriving at the goal vertex while heading for it. Returns the
    rewards."""
    changed = region != core.region
    any_changed = np.count_nonzero(changed) > 0  # count_nonzero: the cheapest "any" on small arrays
    any_arrived = np.count_nonzero(ev.arrived) > 0
    events = any_changed or any_arrived
    rewards = core.reward(
        changed & (region == core.sub_target) if events else None,
        region,
        ev.arrived if events else None,
        channels,
        actions,
        ev.moved,
        ev.collisions_agents + ev.collisions_obstacles > 0,
        ev.collided,
        state.on_goal,
        state.num_on_goal,
    )
    renewed = restart_goals(core, state, ev.arrived, frozen) if any_arrived and core.lifelong else None
    if core.lifelong:  # who got a new goal this step (a low level such as PIBT restarts its priority)
        core.renewed = renewed if renewed is not None else np.zeros(ev.arrived.size, dtype=bool)
    if any_changed:
        core.came_from[changed] = core.region[changed]
        core.region = region
        moved_on = np.flatnonzero(changed)
        core.part[moved_on] = cell_part[state.pos[moved_on]]
    if renewed is not None:  # a new goal is a new region route at once
        changed = changed | renewed
    if any_changed or renewed is not None and renewed.any():
        core.new_subgoals(np.flatnonzero(changed), frozen)
    if not core.auto_subgoals and events:
        core.needs_subgoal |= changed | (ev.arrived & (core.sub_dir == 0))
    return rewards


def restart_goals(core, state, arrived: np.ndarray, frozen: np.ndarray | None = None) -> np.ndarray:
    """The lifelong rule (``on_goal="restart"``) for either core, after the step's rewards: each
    agent that `arrived` counts a goal reached (``state.goals_reached``; a goal file's last goal
    once) and gets its next goal from its instance's stream (``core.next_goals``), with its goal
    tables, region route and heuristic map (``core.change_goals``) and fresh "paid once" bookkeeping.
    Agents of `frozen` instances (about to be reset) draw nothing. Returns (N,) bool: who got one."""
    g = np.flatnonzero(arrived)
    if frozen is not None:
        g = g[~frozen[core.inst[g]]]
    renewed = np.zeros(arrived.size, dtype=bool)
    if not g.size:
        return renewed
    counted, cells = core.next_goals(g)
    state.goals_reached[g[counted]] += 1
    g, cells = g[cells >= 0], cells[cells >= 0]
    if g.size:
        renewed[g] = True
        core.change_goals(g, cells)
        core.reward.forget(g)
        state.on_goal[g] = False
        if isinstance(state.num_on_goal, int):
            state.num_on_goal = int(np.count_nonzero(state.on_goal))
        else:
            state.num_on_goal = np.count_nonzero(state.on_goal.reshape(state.num_envs, -1), axis=1)
    return renewed


class MAPFCore:
    """One MAPF episode at the primitive level, vectorised over agents.

    Each agent always has a subgoal: its goal vertex (direction 0) inside its goal part, otherwise
    the neighbouring region in direction 1..4 picked by `meta_controller` when it entered its region
    (the env's own `routing.shortest_route` unless one is given; a given one's directions are checked).
    With `auto_subgoals=False` (the options level) the caller sets subgoals with `set_subgoals`.
    """

    def __init__(
        self,
        config: EnvConfig,
        instance: Instance | None = None,
        meta_controller: MetaControllerFn | None = None,
        auto_subgoals: bool = True,
    ):
        if meta_controller is not None and not callable(meta_controller):
            raise ValueError(
                f"meta_controller must be a callable (core, agents) -> directions, got {meta_controller!r}"
            )
        self.config = config.resolve(instance)
        self.reward = IntrinsicReward(self.config)
        self.fixed_instance = instance
        self.meta_controller = meta_controller or shortest_route
        self._check_meta = meta_controller is not None  # the built-in rule only returns valid directions
        self.auto_subgoals = auto_subgoals
        self.lifelong = self.config.on_goal == "restart"
        self.num_agents = self.config.num_agents
        self.np_random = np.random.default_rng()
        self.instance: Instance | None = None

    # ------------------------------------------------------------------ setup
    def _build(self, instance: Instance) -> None:
        """Per-map structures; kept across resets while the instance stays the same."""
        if instance is not self.instance:
            cfg = self.config
            self.instance = instance
            self.sim = Simulator(instance, self.lifelong)
            self.regions = Regions(instance.obstacles, cfg.region_size, instance.components)
            # Goal-vertex maps reach into the parts next to the goal part, so that an agent heading into
            # its goal part already follows the shortest path to its goal (see EnvConfig.goal_approach).
            approach = cfg.goal_approach and self.regions.num_regions > 1
            self.cache = HeuristicCache(
                instance.obstacles,
                instance.components,
                self.regions,
                cfg.fov,
                reach=max(self.regions.region_shape) if approach else 0,
                max_bytes=int(cfg.heuristic_cache_mb * 2**20),
                fence=cfg.leave_part_farther,
            )
            self.observer = FovObserver(instance.obstacles, self.cache, cfg.fov, self.sim.blocked)
            self._goals_moved = True
            # Paper III-B.1: every subgoal is known once the map is partitioned, so compute all the
            # heuristic maps now when they fit the cache budget (otherwise lazily, as agents need them).
            keys = np.concatenate([np.arange(self.regions.num_edges), self.cache.goal_key(self.sim.goal)])
            if keys.size <= self.cache.max_slots:
                self.cache.slots(keys)
        self.sim.reset()
        if self._goals_moved:  # a new map, or a lifelong episode moved the goals: the instance's routes
            self.routes = RegionRoutes(self.regions, self.sim.goal)
            self.goal_origin = self.regions.origin[self.routes.goal_region]
            self._goals_moved = False
        self.observer.place(self.sim.pos)

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        """Start an episode; a new instance is drawn from the seeded generator unless one is fixed."""
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        cfg = self.config
        instance = self.fixed_instance or generate_instance(
            cfg.map_size, cfg.num_agents, cfg.obstacle_density, seed=self.np_random
        )
        self._build(instance)
        m = self.num_agents
        self.region = self.regions.cell_region_flat[self.sim.pos].astype(np.int64)
        self.part = self.regions.cell_part[self.sim.pos]
        self.sub_part = self.part.copy()
        self.sub_dir = np.zeros(m, dtype=np.int64)
        self.sub_target = self.region.copy()
        self.needs_subgoal = np.zeros(m, dtype=bool)
        self.came_from = np.full(m, -1, dtype=np.int64)  # the region each agent was in before this one
        # each agent's heuristic map: its key, its cache slot, and the offset from the agent's cell to
        # its FoV block inside that slot (the slot is centred on the agent's or the goal's region)
        self.keys = np.zeros(m, dtype=np.int64)
        self.slots = np.zeros(m, dtype=np.int64)
        self.heuristic_offset = np.zeros((m, 2), dtype=np.int64)
        self.last_events: StepEvents | None = None
        self.rewards = np.zeros(m, dtype=np.float64)
        self.reward.reset(m, self.regions.num_regions)
        self.new_subgoals(np.arange(m))
        self.needs_subgoal[:] = not self.auto_subgoals
        if self.lifelong:  # each agent's next goals: seeded by (seed, agent), or the goal file's
            goal_seed = seed if seed is not None else int(self.np_random.integers(2**63))
            self.goal_stream = goal_stream(instance, goal_seed, cfg.goal_sequences)
            self.renewed = np.zeros(m, dtype=bool)
        return self.observe()

    # ------------------------------------------------------------- lifelong
    def next_goals(self, agents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For `agents` that arrived on their goals: which arrivals count, and their next goal cells
        (flat, -1: none) from the episode's goal stream (`goal_streams`)."""
        return self.goal_stream.arrive(agents, self.sim.pos[agents])

    def change_goals(self, agents: np.ndarray, cells: np.ndarray) -> None:
        """New goal cells (flat) for `agents`: the simulator's goals, the region routes and the goal
        regions' origins (their heuristic maps are computed when their subgoals are set)."""
        self.sim.goal[agents] = cells
        self.routes.set_goals(agents, cells)
        self.goal_origin[agents] = self.regions.origin[self.routes.goal_region[agents]]
        self._goals_moved = True

    # --------------------------------------------------------------- subgoals
    def _meta_directions(self, agents: np.ndarray, controller: MetaControllerFn | None = None) -> np.ndarray:
        """Directions for `agents`: 0 in the goal part, else what the meta controller says."""
        dirs = np.zeros(agents.size, dtype=np.int64)
        away = self.part[agents] != self.routes.goal_part[agents]
        if away.any():
            dirs[away] = (controller or self.meta_controller)(self, agents[away])
        return dirs

    def route_directions(self, agents: np.ndarray) -> np.ndarray:
        """The env's own rule's directions for `agents` (`routing.shortest_route`; 0 in the goal part)."""
        return self._meta_directions(agents, shortest_route)

    def new_subgoals(self, agents: np.ndarray, frozen: None = None) -> None:
        """Subgoals for `agents` whose option ended: the meta controller's, or the env's own rule (at
        the options level until it decides); `frozen` as `BatchedCore.new_subgoals` (always None)."""
        if self.auto_subgoals and self._check_meta:
            self.set_subgoals(agents, self._meta_directions(agents))
        else:
            self._route_subgoals(agents)

    def _route_subgoals(self, agents: np.ndarray) -> None:
        """Subgoals from the env's own rule (`routing.shortest_route`), reading the next edges once."""
        away = self.part[agents] != self.routes.goal_part[agents]
        if away.all():
            dirs, edge = next_route_step(self, agents)
        else:
            dirs = np.zeros(agents.size, dtype=np.int64)
            edge = np.full(agents.size, -1, dtype=np.int64)
            if away.any():
                dirs[away], edge[away] = next_route_step(self, agents[away])
        self.set_subgoals(agents, dirs, check=False, edge=edge)

    def valid_directions(self, agents: np.ndarray) -> np.ndarray:
        """(k, 5) bool: 0 valid only in the goal part, 1..4 where the agent's part has an edge."""
        part = self.part[agents]
        return valid_directions(self.regions.part_edges[part], part, self.routes.goal_part[agents])

    def agent_name(self, agent: int) -> str:
        return f"agent {agent}"

    def set_subgoals(
        self, agents: np.ndarray, directions: np.ndarray, check: bool = True, edge: np.ndarray | None = None
    ) -> None:
        """Give `agents` new subgoals (0 = goal vertex, 1..4 = neighbouring region); `check=False`
        skips validation, for directions from the built-in rule (`edge`: the part edge it chose).
        Direction d leads to the part of that region, next to the agent's part, closest to the goal."""
        agents = np.asarray(agents, dtype=np.int64)
        d = np.asarray(directions)
        if check:
            check_directions(self, agents, d)
        d = d.astype(np.int64, copy=False)
        part = self.part[agents]
        if edge is None:
            table = self.routes.next_edges(agents, part)[0]
            edge = table.ravel()[np.maximum(d - 1, 0) + 4 * np.arange(agents.size)]
        if self.regions.num_edges:
            next_part = np.where(d == 0, part, self.regions.edge_dst[edge])  # (edge -1 only where d == 0)
        else:
            next_part = part
        goal_part = self.routes.goal_part[agents]
        gm = assign_subgoals(self, self.regions, agents, d, next_part, goal_part, self.cache.reach)
        keys = np.where(gm, self.cache.goal_key(self.sim.goal[agents]), edge)
        self.keys[agents] = keys
        evictions = self.cache.stats["evictions"]
        self.slots[agents] = self.cache.slots(keys, in_use=lambda: self.keys)
        if self.cache.stats["evictions"] != evictions:  # the live slots moved: everyone's, anew
            self.slots = self.cache.key_slot[self.keys].astype(np.int64)

    # ------------------------------------------------------------------- step
    def step(self, actions: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Advance one primitive step with a validated (M,) action array; returns (obs, rewards)."""
        cfg = self.config
        sim = self.sim
        old = sim.pos
        channels = None
        if cfg.progress_reward:  # heuristic channels at each agent's own cell, before the move
            r = self.observer.radius
            channels = centre_channels(
                self.cache.store, self.slots, sim.row, sim.col, self.heuristic_offset, r
            )
        ev = sim.step(actions)
        self.observer.move(old, sim.pos)
        region = self.regions.cell_region_flat[sim.pos].astype(np.int64)
        self.rewards = after_moves(self, sim, ev, region, self.regions.cell_part, channels, actions)
        self.last_events = ev
        return self.observe(), self.rewards

    @property
    def terminated(self) -> bool:
        return self.sim.num_on_goal == self.num_agents and not self.lifelong

    @property
    def truncated(self) -> bool:
        over = self.sim.t >= self.config.max_episode_steps
        return over and (self.lifelong or self.sim.num_on_goal < self.num_agents)

    # ---------------------------------------------------------------- reading
    def observe(self) -> dict[str, np.ndarray]:
        sim = self.sim
        return self.observer.observe(sim.row, sim.col, sim.pos, self.slots, self.heuristic_offset)

    def check_actions(self, actions: object) -> np.ndarray:
        """(M,) int64 actions, or a ValueError naming the bad value (`check_actions`)."""
        return check_actions(actions, (self.num_agents,))

    def metrics(self) -> dict[str, float]:
        return self.sim.metrics()

    def positions(self) -> np.ndarray:
        return self.sim.positions()

    def state(self) -> np.ndarray:
        """Global state (3, H, W) uint8: obstacles, agents, goals."""
        h, w = self.instance.shape
        out = np.zeros((3, h * w), dtype=np.uint8)
        out[0] = self.instance.obstacles.ravel()
        out[1, self.sim.pos] = 1
        out[2, self.sim.goal] = 1
        return out.reshape(3, h, w)

    def agent_info(self) -> dict[str, np.ndarray]:
        """Per-agent arrays (fresh copies): position, region, subgoal region and direction, collided
        this step (positions let communication modules find the neighbours within range)."""
        ev = self.last_events
        collided = ev.collided if ev is not None else np.zeros(self.num_agents, dtype=bool)
        return {
            "row": self.sim.row.copy(),
            "col": self.sim.col.copy(),
            "region": self.region.copy(),
            "subgoal_region": self.sub_target.copy(),
            "subgoal_direction": self.sub_dir.copy(),
            "collided": collided,
        }
