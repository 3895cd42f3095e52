"""B primitive-level instances stepped together: one vectorised call per step for all B x M agents.

Every instance has the same map side and agent count but its own map, agents and seed. Instance b's
cells, agents and heuristic slots live at offsets b * H * W, b * M and b * S of flat index spaces
(parts and edges are per-instance ids into tables padded to the largest instance), so the simulator's
conflict resolution, the FoV gathers, the rewards and the subgoal rule run once over all agents: no
move, claim or gather crosses instances; they are the single env's own functions
(`simulator.move_agents` and `episode_metrics`, `core.after_moves` with `rewards.IntrinsicReward`,
`observations.fov_observation`, `centre_channels` and `move_marks`, `core.assign_subgoals`,
`valid_directions`, `check_directions` and `check_actions`). Each sub-instance is reset by its own `MAPFCore`
(same instance, same regions, heuristics and subgoals, same generator), and then behaves exactly like
the single env reset with that seed. Subgoals come from the env's own region route or from a
`meta_controller` ``f(core, agents) -> directions``, as on `MAPFCore`: at a reset each instance's own
core calls it (``f(MAPFCore, local agents)``), later this batch does (``f(BatchedCore, global
agents)``, whose `instance_core` gives the instance's core with the batch's region state). With
``auto_subgoals=False`` (the options level, `batched_options`) the caller sets subgoals with
`set_subgoals`, as on `MAPFCore`. Every heuristic map must fit the cache budget (they are all
computed at reset); in lifelong episodes a new goal's map is computed when the goal is given.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..config import EnvConfig
from ..observations import AGENT, centre_channels, fov_observation, move_marks, padded_grid
from ..rewards import IntrinsicReward
from ..simulator import episode_metrics, move_agents
from .core import MAPFCore, after_moves, assign_subgoals, check_actions, check_directions, valid_directions
from .joint import joint_observation_space
from .primitive import make_core

NO_ROUTE = np.iinfo(np.int64).max // 4  # route cost of a part slot past an instance's own parts


class BatchedCore:
    """`num_envs` independent `MAPFCore` episodes as (B, M) arrays, stepped by one vectorised call."""

    def __init__(
        self,
        config: EnvConfig,
        num_envs: int,
        headroom: float = 0.25,
        auto_subgoals: bool = True,
        meta_controller: Any = None,
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        if meta_controller is not None and not auto_subgoals:
            raise ValueError("meta_controller: with auto_subgoals=False the caller sets the subgoals")
        self.num_envs = b = int(num_envs)
        self.auto_subgoals = auto_subgoals
        self.lifelong = config.on_goal == "restart"
        self.cores = [
            MAPFCore(config, meta_controller=meta_controller, auto_subgoals=auto_subgoals) for _ in range(b)
        ]
        self.meta_controller = meta_controller  # (MAPFCore checked that it is callable)
        self.config = cfg = self.cores[0].config
        self.num_agents = m = cfg.num_agents
        self.height, self.width = h, w = cfg.map_size
        self.hw = h * w
        self.fov = cfg.fov
        self.radius = r = cfg.fov // 2
        n = b * m
        self.inst = np.repeat(np.arange(b), m)  # instance of each global agent
        self.agent_ids = np.arange(n, dtype=np.int32)  # what occ holds
        # Per-cell tables in small dtypes: the step gathers from them at random cells, so their size
        # (cache misses) matters more than a cast of the (B * M,) result.
        local = np.arange(b * self.hw) % self.hw
        rows, cols = np.divmod(local, w)
        self.cell_row, self.cell_col = rows.astype(np.int32), cols.astype(np.int32)
        self._cell_region = np.zeros(b * self.hw, dtype=np.int32)  # global cell -> its region
        self.next_cell = np.zeros(b * self.hw * 5, dtype=np.int32)
        self.blocked = np.zeros(b * self.hw * 5, dtype=bool)
        self.mask_table = np.zeros((b * self.hw, 5), dtype=np.int8)
        self.occ = np.full(b * self.hw, -1, dtype=np.int32)
        self.claim = np.empty(b * self.hw, dtype=np.int32)  # `simulator.move_agents` scratch
        self.mark = np.zeros(b * self.hw, dtype=bool)
        self.cells_per_env = self.hw
        self.no_hits = np.zeros(n, dtype=bool)
        self.no_hits.setflags(write=False)
        # one padded grid per instance for both FoV maps: 1 obstacle (and off the map), 2 agent, else 0
        self.grid = np.ones((b, h + 2 * r, w + 2 * r), dtype=np.uint8)
        self._grid_view = np.lib.stride_tricks.sliding_window_view(self.grid, (cfg.fov,) * 2, (1, 2))
        pad = (h + 2 * r) * (w + 2 * r)
        grid_index = np.arange(b * self.hw) // self.hw * pad + (rows + r) * (w + 2 * r) + cols + r
        self._grid_index = grid_index.astype(np.int32)
        self.cell_part = np.full(b * self.hw, -1, dtype=np.int32)
        self.cap = {"parts": 0, "edges": 0, "slots": 0}
        self.headroom = headroom  # spare capacity when the padded tables grow
        self.loaded = np.zeros(b, dtype=bool)
        self.t = np.zeros(b, dtype=np.int64)
        self.collisions_agents = np.zeros(b, dtype=np.int64)
        self.collisions_obstacles = np.zeros(b, dtype=np.int64)
        self.num_on_goal = np.zeros(b, dtype=np.int64)
        for name, dtype in (
            ("pos", np.int64),
            ("goal", np.int64),
            ("row", np.int32),  # int32 like the cell tables; agent_info returns int64 copies
            ("col", np.int32),
            ("on_goal", bool),
            ("arrival", np.int64),
            ("moves", np.int64),
            ("goals_reached", np.int64),
            ("lower_bound", np.float64),
            ("region", np.int64),
            ("part", np.int64),
            ("sub_part", np.int64),
            ("sub_dir", np.int64),
            ("sub_target", np.int64),
            ("came_from", np.int64),
            ("goal_part", np.int64),
            ("goal_slot", np.int64),
            ("slot", np.int64),  # global slot: instance * slot capacity + the instance's own slot
            ("collided", bool),
            ("arrived", bool),  # stepped onto its goal in the last step
            ("renewed", bool),  # lifelong: given a new goal in the last step
            ("needs_subgoal", bool),  # auto_subgoals=False: its option ended, it waits for set_subgoals
        ):
            setattr(self, name, np.zeros(n, dtype=dtype))
        self.goal_origin = np.zeros((n, 2), dtype=np.int64)
        self.heuristic_offset = np.zeros((n, 2), dtype=np.int64)
        self.rewards = np.zeros((b, m), dtype=np.float64)
        self.reward = IntrinsicReward(cfg)

    # ------------------------------------------------------------------ reset
    def reset(self, seed: int | None = None, envs: np.ndarray | None = None) -> None:
        """Reset instances `envs` (all by default): instance i with `seed + i` when a seed is given, else
        each with the next instance of its own generator (as the single env's unseeded reset)."""
        which = np.arange(self.num_envs) if envs is None else np.flatnonzero(envs)
        for i in which:
            self.cores[i].reset(None if seed is None else int(seed) + int(i))
        self._fit_capacity(which)
        for i in which:
            self._load_tables(int(i))
            self._load_state(int(i))
        self.loaded[which] = True

    def _fit_capacity(self, which: np.ndarray) -> None:
        """Grow the padded per-instance tables when an instance needs more parts, edges or slots."""
        need = dict(self.cap)
        for i in which:
            core = self.cores[i]
            keys = core.regions.num_edges + core.num_agents
            if keys > core.cache.max_slots:
                raise ValueError(
                    f"heuristic_cache_mb = {core.config.heuristic_cache_mb} holds {core.cache.max_slots} "
                    f"maps, but the batched env needs all {keys} of an instance precomputed; raise it"
                )
            reg = core.regions
            need["parts"] = max(need["parts"], reg.num_parts)
            need["edges"] = max(need["edges"], reg.num_edges, 1)
            need["slots"] = max(need["slots"], core.cache.num_used)
        if all(need[k] <= self.cap[k] for k in need):
            return
        old_slots = self.cap["slots"]
        grow = {k: v > self.cap[k] for k, v in need.items()}
        self.cap = {k: max(v, self.cap[k]) + int(grow[k] * v * self.headroom) for k, v in need.items()}
        b, n, c = self.num_envs, self.num_agents * self.num_envs, self.cap
        ih, iw = self.cores[0].cache.interior_shape
        # per agent and part of its instance: the part edge the env's rule takes in each direction 1..4
        # (`RegionRoutes.next_edges`) and that edge's route cost (hops to the goal part, then the
        # crossings' distance from the goal; `routing.next_route_step` takes the cheapest)
        self.choice_edge = np.full((n, c["parts"], 4), -1, dtype=np.int64)
        self.choice_cost = np.full((n, c["parts"], 4), NO_ROUTE, dtype=np.int64)
        self.part_edges = np.zeros((b, c["parts"], 5), dtype=bool)  # `Regions.part_edges` per instance
        self.edge_dst = np.zeros((b, c["edges"]), dtype=np.int64)
        self.edge_slot = np.zeros((b, c["edges"]), dtype=np.int64)
        self.num_edges = np.zeros(b, dtype=np.int64)
        self.store = np.zeros((b * c["slots"], ih, iw, 4), dtype=np.uint8)
        self._store_view = np.lib.stride_tricks.sliding_window_view(self.store, (self.fov,) * 2, (1, 2))
        if old_slots:  # instances already running keep their own slots, at the new offsets
            self.slot = self.slot - self.inst * old_slots + self.inst * c["slots"]
            self.goal_slot = self.goal_slot - self.inst * old_slots + self.inst * c["slots"]
        for i in np.flatnonzero(self.loaded):
            if i not in which:
                self._load_tables(int(i))

    def _load_tables(self, i: int) -> None:
        """Instance i's per-map tables into the flat / padded arrays."""
        core = self.cores[i]
        hw, m, c = self.hw, self.num_agents, self.cap
        reg, cache, sim = core.regions, core.cache, core.sim
        cells = slice(i * hw, (i + 1) * hw)
        self.next_cell[i * hw * 5 : (i + 1) * hw * 5] = sim.next_cell + i * hw
        self.blocked[i * hw * 5 : (i + 1) * hw * 5] = sim.blocked
        self.mask_table[cells] = core.observer.mask_table
        self.cell_part[cells] = reg.cell_part
        p, e = reg.num_parts, reg.num_edges
        self.num_edges[i] = e
        self.part_edges[i] = False
        self.part_edges[i, :p] = reg.part_edges
        self.edge_dst[i, :e] = reg.edge_dst
        self.edge_slot[i, :e] = cache.key_slot[:e]
        agents = slice(i * m, (i + 1) * m)
        parts = np.broadcast_to(np.arange(p), (m, p))
        edge, _, cost = core.routes.next_edges(np.arange(m)[:, None], parts)
        self.choice_edge[agents] = -1
        self.choice_edge[agents, :p] = edge
        self.choice_cost[agents] = NO_ROUTE
        self.choice_cost[agents, :p] = cost
        s = c["slots"]
        self.store[i * s : i * s + cache.num_used] = cache.store[: cache.num_used]

    def _load_state(self, i: int) -> None:
        """Instance i's episode state right after its core's reset."""
        core, sim = self.cores[i], self.cores[i].sim
        m, hw, s = self.num_agents, self.hw, self.cap["slots"]
        a = slice(i * m, (i + 1) * m)
        old = self.pos[a] if self.loaded[i] else np.zeros(0, dtype=np.int64)
        self.occ[old] = -1
        self.pos[a] = sim.pos + i * hw
        self.occ[self.pos[a]] = np.arange(i * m, (i + 1) * m)
        self.goal[a] = sim.goal + i * hw
        self.row[a], self.col[a] = sim.row, sim.col
        self.on_goal[a] = sim.on_goal
        self.arrival[a] = 0
        self.moves[a] = 0
        self.goals_reached[a] = 0
        self.lower_bound[a] = sim.lower_bounds()
        self.t[i] = 0
        self.collisions_agents[i] = self.collisions_obstacles[i] = 0
        self.num_on_goal[i] = sim.num_on_goal
        self.collided[a] = self.arrived[a] = self.renewed[a] = False
        for name in ("region", "part", "sub_part", "sub_dir", "sub_target", "came_from", "needs_subgoal"):
            getattr(self, name)[a] = getattr(core, name)
        self.goal_part[a] = core.routes.goal_part
        self.goal_origin[a] = core.goal_origin
        self.goal_slot[a] = core.cache.key_slot[core.cache.goal_key(sim.goal)] + i * s
        self.slot[a] = core.slots + i * s
        self.heuristic_offset[a] = core.heuristic_offset
        self.rewards[i] = 0.0
        self.reward.reset(self.num_agents * self.num_envs, core.regions.num_regions, a)
        self.grid[i] = padded_grid(core.instance.obstacles, self.radius)
        self.grid.reshape(-1)[self._grid_index[self.pos[a]]] = AGENT
        self._regions = core.regions  # the region grid is the same for every instance of one map side
        self._cell_region[i * hw : (i + 1) * hw] = core.regions.cell_region_flat

    # ------------------------------------------------------------------- step
    def step(
        self, actions: np.ndarray, frozen: np.ndarray | None = None, active: np.ndarray | None = None
    ) -> np.ndarray:
        """Advance every instance one primitive step with (B, M) int64 actions; returns (B, M) rewards.
        `frozen` instances (about to be reset) draw nothing from their generators. Instances outside
        `active` ((B,) bool, default all) do not take this step: their agents stay, their clock, counts
        and last-step flags (``collided``, ``arrived``) are left as they were (their rewards are 0)."""
        cfg = self.config
        a = actions.reshape(-1)
        resting = None
        if active is not None and not active.all():
            resting = ~active[self.inst]
            a = np.where(resting, 0, a)  # staying agents never conflict, and instances never meet
        pos = self.pos
        channels = None
        if cfg.progress_reward:
            channels = centre_channels(
                self.store, self.slot, self.row, self.col, self.heuristic_offset, self.radius
            )
        ev = move_agents(self, a, 1 if resting is None else active)  # the simulator's rules, per instance
        move_marks(self.grid.reshape(-1), self._grid_index, pos, self.pos)
        if resting is None:
            self.collided, self.arrived = ev.collided, ev.arrived
        else:
            self.collided = np.where(resting, self.collided, ev.collided)
            self.arrived = np.where(resting, self.arrived, ev.arrived)
        region = self._cell_region[self.pos].astype(np.int64)
        rewards = after_moves(self, self, ev, region, self.cell_part, channels, a, frozen)
        if resting is not None:
            rewards = np.where(active[:, None], rewards, 0.0)
        self.rewards = rewards
        return rewards

    def _noise(self, inst: np.ndarray, frozen: np.ndarray | None) -> np.ndarray:
        """(k, 4) route tie-break doubles for agents of instances `inst` (ascending): each instance's
        from its own generator, one ``random((k_i, 4))`` per step as `routing.next_route_step` draws them;
        zeros for `frozen` instances (about to be reset, they draw nothing)."""
        out = np.zeros((inst.size, 4))
        starts = np.flatnonzero(np.r_[True, inst[1:] != inst[:-1]])
        for start, end in zip(starts, [*starts[1:], inst.size]):
            i = inst[start]
            if frozen is None or not frozen[i]:
                out[start:end] = self.cores[i].np_random.random((end - start, 4))
        return out

    def next_route_step(
        self, g: np.ndarray, frozen: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """`routing.next_route_step` for global agents `g` (ascending), 0 (no edge) in the goal part, as
        `MAPFCore._meta_directions` with the env's rule: (directions, part edges)."""
        inst = self.inst[g]
        part = self.part[g]
        away = part != self.goal_part[g]
        d = np.zeros(g.size, dtype=np.int64)
        edge = np.full(g.size, -1, dtype=np.int64)
        if np.count_nonzero(away):
            ga, pa = g[away], part[away]
            cost = self.choice_cost[ga, pa]  # (k, 4)
            pick = np.argmin(cost + self._noise(inst[away], frozen) * 0.5, axis=1)
            d[away] = pick + 1
            edge[away] = self.choice_edge[ga, pa, pick]
        return d, edge

    def new_subgoals(self, g: np.ndarray, frozen: np.ndarray | None = None) -> None:
        """`MAPFCore.new_subgoals` of global agents `g` (ascending); `frozen` instances draw nothing."""
        if self.meta_controller is None:
            self._route_subgoals(g, frozen)
        else:
            self._meta_subgoals(g)

    def next_goals(self, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`MAPFCore.next_goals` of global agents `g` (ascending), from each instance's own stream:
        which arrivals count, and the next goal cells (local flat, -1: none)."""
        counted = np.zeros(g.size, dtype=bool)
        cells = np.zeros(g.size, dtype=np.int64)
        m, hw = self.num_agents, self.hw
        inst = self.inst[g]
        for i in np.unique(inst):
            sel = inst == i
            core = self.cores[i]
            counted[sel], cells[sel] = core.goal_stream.arrive(g[sel] - i * m, self.pos[g[sel]] - i * hw)
        return counted, cells

    def change_goals(self, g: np.ndarray, cells: np.ndarray) -> None:
        """`MAPFCore.change_goals` of global agents `g` (ascending) on each instance's own core, then
        this batch's copies: goal cells, parts and origins, route choices, and the goals' heuristic maps
        (computed by the instance's cache, which keeps every part edge's map; the store grows as the
        padded slots fill)."""
        m, hw = self.num_agents, self.hw
        inst = self.inst[g]
        for i in np.unique(inst).tolist():
            sel = inst == i
            gi, local, ci = g[sel], g[sel] - i * m, cells[sel]
            core = self.cores[i]
            core.change_goals(local, ci)
            cache, e, s = core.cache, core.regions.num_edges, self.cap["slots"]
            before, evictions = cache.num_used, cache.stats["evictions"]
            old_keys = cache.slot_key[:before].copy()
            live = np.concatenate([np.arange(e), cache.goal_key(core.sim.goal)])  # never evicted
            cache.slots(cache.goal_key(ci), in_use=lambda live=live: live)
            a = slice(i * m, (i + 1) * m)
            evicted = cache.stats["evictions"] != evictions
            if evicted:  # the live slots moved to the front: this instance's slot numbers, anew
                moved = cache.key_slot[old_keys]
                self.slot[a] = np.maximum(moved[self.slot[a] - i * s], 0) + i * s  # (renewed: reset below)
                self.edge_slot[i, :e] = cache.key_slot[:e]
            if cache.num_used > s:
                self._fit_capacity(np.array([i]))
                self._load_tables(i)
            else:
                first = 0 if evicted else before
                self.store[i * s + first : i * s + cache.num_used] = cache.store[first : cache.num_used]
            s = self.cap["slots"]
            self.goal_slot[a] = cache.key_slot[cache.goal_key(core.sim.goal)] + i * s
            self.goal[gi] = ci + i * hw
            self.goal_part[gi] = core.routes.goal_part[local]
            self.goal_origin[gi] = core.goal_origin[local]
            p = core.regions.num_parts
            parts = np.broadcast_to(np.arange(p), (local.size, p))
            edge, _, cost = core.routes.next_edges(local[:, None], parts)
            self.choice_edge[gi, :p] = edge
            self.choice_cost[gi, :p] = cost

    def route_directions(self, g: np.ndarray) -> np.ndarray:
        """`MAPFCore.route_directions` of global agents `g` (ascending)."""
        return self.next_route_step(g)[0]

    def valid_directions(self, g: np.ndarray) -> np.ndarray:
        """(k, 5) bool, `MAPFCore.valid_directions` of global agents `g`."""
        part = self.part[g]
        return valid_directions(self.part_edges[self.inst[g], part], part, self.goal_part[g])

    def agent_name(self, g: int) -> str:
        env, agent = divmod(g, self.num_agents)
        return f"agent {agent} of env {env}"

    def set_subgoals(self, g: np.ndarray, directions: np.ndarray) -> None:
        """`MAPFCore.set_subgoals` of global agents `g` with valid directions (0 = goal vertex, 1..4)."""
        d = np.asarray(directions, dtype=np.int64)
        edge = np.where(d > 0, self.choice_edge[g, self.part[g], np.maximum(d - 1, 0)], -1)
        self._set_subgoals(g, d, edge)

    def _meta_subgoals(self, g: np.ndarray) -> None:
        """`MAPFCore._meta_directions` + `set_subgoals` for global agents `g`: 0 in the goal part, else
        the meta controller's directions, checked as `MAPFCore` checks a given controller's."""
        d = np.zeros(g.size, dtype=np.int64)
        away = np.flatnonzero(self.part[g] != self.goal_part[g])
        if away.size:
            chosen = np.asarray(self.meta_controller(self, g[away]))
            check_directions(self, g[away], chosen, "meta_controller directions")
            d[away] = chosen
        self.set_subgoals(g, d)

    def instance_core(self, i: int) -> MAPFCore:
        """Instance i's own core with this batch's region state copied in (``region``, ``part``,
        ``sub_target``, ``came_from``: what `options.options_observation` and ``valid_directions``
        read); its positions and clock stay those of its reset."""
        core, a = self.cores[i], slice(i * self.num_agents, (i + 1) * self.num_agents)
        core.region, core.part = self.region[a].copy(), self.part[a].copy()
        core.sub_target, core.came_from = self.sub_target[a].copy(), self.came_from[a].copy()
        return core

    def _route_subgoals(self, g: np.ndarray, frozen: np.ndarray | None) -> None:
        """`routing.next_route_step` + `MAPFCore.set_subgoals` for global agents `g` (ascending)."""
        self._set_subgoals(g, *self.next_route_step(g, frozen))

    def _set_subgoals(self, g: np.ndarray, d: np.ndarray, edge: np.ndarray) -> None:
        inst, part = self.inst[g], self.part[g]
        next_part = np.where(d == 0, part, self.edge_dst[inst, edge])
        reach = self.cores[0].cache.reach
        gm = assign_subgoals(self, self._regions, g, d, next_part, self.goal_part[g], reach)
        self.slot[g] = np.where(gm, self.goal_slot[g], self.edge_slot[inst, edge] + inst * self.cap["slots"])

    # ---------------------------------------------------------------- reading
    def observe(self) -> dict[str, np.ndarray]:
        """(B, M, ...) observations, as `FovObserver.observe` per instance."""
        b, m, fov = self.num_envs, self.num_agents, self.fov
        obs = fov_observation(
            self._grid_view,
            self._store_view,
            self.inst,
            self.row,
            self.col,
            self.slot,
            self.heuristic_offset,
            self.radius,
        )
        obs["action_mask"] = self.mask_table[self.pos]
        shapes = {"heuristic": (b, m, 4, fov, fov), "action_mask": (b, m, 5)}
        return {key: value.reshape(shapes.get(key, (b, m, fov, fov))) for key, value in obs.items()}

    @property
    def terminated(self) -> np.ndarray:
        return (self.num_on_goal == self.num_agents) & (not self.lifelong)

    @property
    def truncated(self) -> np.ndarray:
        over = self.t >= self.config.max_episode_steps
        return over if self.lifelong else over & (self.num_on_goal < self.num_agents)

    def check_actions(self, actions: object) -> np.ndarray:
        """(B, M) int64 actions, or a ValueError naming the bad value (`core.check_actions`)."""
        return check_actions(actions, (self.num_envs, self.num_agents))

    def metrics(self) -> dict[str, np.ndarray]:
        """`Simulator.metrics` of every instance, each a (B,) float64 array."""
        return episode_metrics(
            self.on_goal,
            self.arrival,
            self.t,
            self.lower_bound,
            self.moves,
            self.collisions_agents,
            self.collisions_obstacles,
            self.goals_reached if self.lifelong else None,
        )

    def agent_info(self) -> dict[str, np.ndarray]:
        """`MAPFCore.agent_info` of every instance, each (B, M)."""
        shape = (self.num_envs, self.num_agents)
        return {
            "row": self.row.reshape(shape).astype(np.int64),
            "col": self.col.reshape(shape).astype(np.int64),
            "region": self.region.reshape(shape).copy(),
            "subgoal_region": self.sub_target.reshape(shape).copy(),
            "subgoal_direction": self.sub_dir.reshape(shape).copy(),
            "collided": self.collided.reshape(shape).copy(),
        }

    def positions(self) -> np.ndarray:
        """(B, M, 2) int64 (row, col)."""
        rc = np.stack([self.row, self.col], axis=1).astype(np.int64)
        return rc.reshape(self.num_envs, self.num_agents, 2)

    def state(self) -> np.ndarray:
        """(B, 3, H, W) uint8: obstacles, agents, goals of every instance."""
        out = np.zeros((3, self.num_envs * self.hw), dtype=np.uint8)
        r = self.radius
        out[0] = (self.grid[:, r : r + self.height, r : r + self.width] & 1).reshape(-1)
        out[1, self.pos] = 1
        out[2, self.goal] = 1
        return out.reshape(3, self.num_envs, self.height, self.width).transpose(1, 0, 2, 3).copy()


class BatchedVectorEnv(VectorEnv):
    """What both levels' vector envs share: seeding, NEXT_STEP autoreset and the infos, over a batched
    core with ``reset(seed, envs)``, ``step``-time ``terminated`` / ``truncated``, ``observe``,
    ``agent_info`` and ``metrics``. Subclasses set `core` and the spaces, and define `step`."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}
    core: Any

    def _set_spaces(self, single_observation_space: spaces.Dict) -> None:
        """The batched spaces from one sub-env's (its actions: one move or subgoal per agent)."""
        self.num_envs = self.core.num_envs
        self.single_observation_space = single_observation_space
        self.single_action_space = spaces.MultiDiscrete([5] * self.core.num_agents)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self._autoreset = np.zeros(self.num_envs, dtype=bool)

    def _check_loaded(self) -> None:
        if not self.core.loaded.all():
            raise RuntimeError("call reset() before step()")

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        if isinstance(seed, (list, tuple)):
            if len(seed) != self.num_envs:
                raise ValueError(f"seed: a list of {self.num_envs} seeds, got {len(seed)}")
            for i, s in enumerate(seed):
                self.core.reset(None if s is None else int(s) - i, envs=np.arange(self.num_envs) == i)
            base = seed[0]
        else:
            self.core.reset(seed)
            base = seed
        if base is not None:
            self._np_random, self._np_random_seed = gymnasium.utils.seeding.np_random(base)
            self.action_space.seed(base)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        return self.core.observe(), self._info(np.zeros((self.num_envs, self.core.num_agents)), None)

    def _ended(self, rewards: np.ndarray, again: np.ndarray) -> tuple:
        """After a step: the episode-end flags and metrics, then the NEXT_STEP resets of `again`."""
        core = self.core
        term, trunc = core.terminated.copy(), core.truncated.copy()
        done = term | trunc
        metrics = core.metrics() if done.any() else None
        if again.any():
            core.reset(envs=again)
            rewards[again] = 0.0
            term[again] = trunc[again] = False
            done[again] = False
        self._autoreset = done
        return core.observe(), rewards.mean(axis=1), term, trunc, self._info(rewards, metrics, done)

    def _info(self, rewards: np.ndarray, metrics: dict | None, done: np.ndarray | None = None) -> dict:
        info: dict[str, Any] = self.core.agent_info()
        info["rewards"] = rewards
        every = np.ones(self.num_envs, dtype=bool)
        for key in list(info):
            info["_" + key] = every
        if metrics is not None:
            info["metrics"] = metrics
            info["_metrics"] = done
        return info


def check_vector_options(options: dict[str, Any], meta_controller: bool = False) -> Any:
    """Drop the options a vector env does not take (ValueError for a given instance or render mode: it
    draws its own instances) and return ``meta_controller`` (the primitive level's, `BatchedCore`'s;
    the options level takes none, its subgoals are its actions)."""
    if options.pop("render_mode", None) is not None:
        raise ValueError("render_mode: the vector env does not render; render a single env")
    if options.pop("instance", None) is not None:
        raise ValueError("instance: the vector env draws its own instances")
    meta = options.pop("meta_controller", None)
    if meta is not None and not meta_controller:
        raise ValueError("meta_controller: the options level's subgoals are its actions")
    return meta


class PrimitiveVectorEnv(BatchedVectorEnv):
    """The gymnasium joint view (`PrimitiveJointEnv`) of `num_envs` instances as one `VectorEnv`.

    Autoreset: `AutoresetMode.NEXT_STEP` (gymnasium's default): the step after sub-env i terminated or
    truncated resets it (its actions are ignored) and returns its first observation, reward 0 and
    neither flag. `reset(seed=s)` seeds sub-env i with s + i; a sub-env's later resets draw the next
    instances of its own generator, exactly as the single env's unseeded resets. ``meta_controller``
    sets every sub-env's subgoals (`BatchedCore`'s: on each instance's core at a reset, then on the
    batch with global agents). Rewards are
    `rewards.team_reward` per sub-env; infos hold the (num_envs, M) per-agent arrays of the single env
    (each with its `_key` mask) and, where an episode ended this step, `metrics` of that episode.
    """

    def __init__(self, num_envs: int = 1, max_cycles: int | None = None, **options: Any):
        meta = check_vector_options(options, meta_controller=True)
        config = make_core(None, None, max_cycles, options).config
        self.core = BatchedCore(config, num_envs, meta_controller=meta)
        self.config = self.core.config
        self._set_spaces(joint_observation_space(self.core.num_agents, self.config.fov))

    def step(self, actions):
        core = self.core
        self._check_loaded()
        again = self._autoreset
        rewards = core.step(core.check_actions(actions), frozen=again if again.any() else None)
        return self._ended(rewards, again)
