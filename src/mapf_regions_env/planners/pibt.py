"""PIBT (priority inheritance with backtracking, Okumura et al. 2022) over the environment's own
observations: a decentralised low-level controller and a one-step collision shield (CS-PIBT style).

`pibt_moves` is the one-step core: agents plan in decreasing priority; an agent that wants a cell
another (undecided) agent stands on pushes it, and the pushed agent plans next with the pusher's cell
forbidden (no swaps); a pushed agent that finds no cell stays and its pusher tries its next choice.
The result has no vertex and no swap conflict, so the simulator executes every move unreverted
(following and rotations of three or more are allowed there).

With the agents' views (`swap_views`), PIBT also runs the swap operation of LaCAM* (Okumura 2023):
two agents that must pass each other in a corridor (one parked deep in a dead end, the other wanting
its cell) would push each other back and forth forever under plain PIBT; instead the blocked agent
walks away, pulling the other after it, until they reach a cell where they can pass. The distances
it compares are those of adjacent cells, read from each agent's own heuristic bits, and its corridor
walks stay inside the viewing agent's field of view (a walk that leaves it does not swap).
"""

from __future__ import annotations

import numpy as np

from ..regions import DELTAS, OPPOSITE

_BLOCKED = -1  # the cell id of a masked candidate: permanently reserved, so never taken
STALL_LIMIT = 10  # steps standing still off the goal after which an agent may yield its priority


def _check_shape(name: str, value: np.ndarray, shape: tuple[int, ...]) -> None:
    if value.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {value.shape}")


def pibt_moves(
    preferences: np.ndarray,
    positions: np.ndarray,
    action_mask: np.ndarray,
    priority: np.ndarray,
    rng: np.random.Generator,
    order: np.ndarray | None = None,
    swap_views: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """(M,) int64 conflict-free actions: each agent tries its actions by decreasing `preferences`
    (M, 5) (masked ones never, stay always allowed), higher `priority` (M,) first, ties by `rng`.
    `order` (M, 5): the candidates as `rank_moves` ranked them (drawn here when not given).
    `swap_views` = (heuristic (M, 4, l, l), obstacles (M, l, l)), the agents' own views with l >= 5,
    turns on the swap operation (module docstring)."""
    prefs = np.asarray(preferences, dtype=np.float64)
    pos = np.asarray(positions)
    if pos.ndim != 2 or pos.shape[1] != 2 or pos.dtype.kind not in "iu":
        raise ValueError(f"positions must be an (M, 2) integer array, got {pos.dtype} {pos.shape}")
    m = pos.shape[0]
    _check_shape("preferences", prefs, (m, 5))
    mask = np.asarray(action_mask)
    _check_shape("action_mask", mask, (m, 5))
    prio = np.asarray(priority, dtype=np.float64)
    _check_shape("priority", prio, (m,))
    if np.isnan(prefs).any():
        raise ValueError("preferences must not hold NaN")
    if np.isnan(prio).any():
        raise ValueError("priority must not hold NaN")
    if m == 0:
        return np.zeros(0, dtype=np.int64)
    allowed = mask.astype(bool)
    allowed[:, 0] = True
    swap = None
    pad = 1
    if swap_views is not None:
        heuristic, obstacles = (np.asarray(v) for v in swap_views)
        _check_shape("swap_views heuristic", heuristic, (m, 4, *heuristic.shape[2:]))
        side = heuristic.shape[-1]
        if side < 5 or side % 2 == 0 or heuristic.shape[2] != side:
            raise ValueError(f"swap_views need an odd field of view of at least 5, got {heuristic.shape}")
        _check_shape("swap_views obstacles", obstacles, (m, side, side))
        pad = side // 2 + 1  # the swap's walks reach the edge of an agent's view
    # Cells as ints on a grid padded by `pad` (a neighbour may lie just outside the positions' box).
    pos = pos.astype(np.int64)
    width = int(pos[:, 1].max()) + 2 * pad + 1
    cell = (pos[:, 0] + pad) * width + pos[:, 1] + pad
    step = DELTAS[:, 0] * width + DELTAS[:, 1]
    if len(np.unique(cell)) != m:
        raise ValueError("positions must be distinct cells")
    if order is None:
        order = rank_moves(prefs, allowed, rng)
    _check_shape("order", np.asarray(order), (m, 5))
    ranked_allowed = np.take_along_axis(allowed, order, axis=1)
    targets = cell[:, None] + step[order]
    targets[~ranked_allowed] = _BLOCKED
    agents_order = np.lexsort((rng.random(m), -prio))

    # Fast path, exactly PIBT: an agent whose first choice is a cell no other agent stands on or may
    # enter ends up there whatever the order (nobody can reserve it, and taking it pushes nobody).
    cand = targets[ranked_allowed]
    owner = np.repeat(np.arange(m), ranked_allowed.sum(axis=1))
    lo = int(cand.min())
    claim = np.empty(int(cand.max()) - lo + 1, dtype=np.int64)
    claim[cand - lo] = owner
    contested = np.zeros(claim.size, dtype=bool)
    contested[cand[claim[cand - lo] != owner] - lo] = True
    first = targets[:, 0]
    free_first = ~contested[first - lo]
    if swap_views is not None:
        # the swap operation may turn back an agent whose first choice is free: plan it in full
        swap = _Swap(pos, heuristic, obstacles, width, pad, first)
        free_first &= ~swap.may_clear(cell, order[:, 0])
    nxt = np.where(free_first, first, -1)

    if not free_first.all():
        _plan(agents_order[~free_first[agents_order]], targets, cell, nxt, swap)
    return _actions(cell, nxt, width)


def rank_moves(preferences: np.ndarray, action_mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(M, 5) each agent's actions in the order PIBT tries them: preference descending, ties at
    random, masked ones last (stay counts as allowed); column 0 is the move the agent intends."""
    allowed = np.asarray(action_mask).astype(bool)
    allowed[:, 0] = True
    prefs = np.asarray(preferences, dtype=np.float64)
    return np.lexsort((rng.random(prefs.shape), -prefs, ~allowed), axis=1)


def _plan(
    agents: np.ndarray, targets: np.ndarray, cell: np.ndarray, nxt: np.ndarray, swap: _Swap | None = None
) -> None:
    """The sequential PIBT recursion (as an explicit stack) for the agents not settled yet, in
    priority order; fills `nxt` (next cell per agent, -1 = undecided) in place. With `swap`, an agent
    that must let another pass tries its candidates in reverse and pulls that agent into its cell."""
    cand = targets.tolist()
    here = cell.tolist()
    nx = nxt.tolist()
    occ_now = dict(zip(here, range(len(here))))
    occ_next: dict[int, int] = {_BLOCKED: -1}
    if swap is not None:
        swap.occ = occ_now

    def frame(a: int, pusher: int) -> list:
        """agent, its pusher, index of its next candidate, candidates, the agent it pulls, taken"""
        options, pulled = cand[a], -1
        if swap is not None:
            pulled = swap.partner(a, options[0], here[a], nx)
            if pulled >= 0:
                real = [u for u in options if u != _BLOCKED]
                options = real[::-1] + [_BLOCKED] * (5 - len(real))
        return [a, pusher, 0, options, pulled, -1]

    for root in agents.tolist():
        if nx[root] >= 0:
            continue
        stack = [frame(root, -1)]
        while stack:
            top = stack[-1]
            a, pusher, k, options = top[0], top[1], top[2], top[3]
            forbidden = here[pusher] if pusher >= 0 else _BLOCKED
            status = 0  # 0: no cell left, 1: pushed someone, 2: settled
            while k < 5:
                u = options[k]
                k += 1
                if u in occ_next or u == forbidden:
                    continue
                occ_next[u] = a
                nx[a] = u
                top[5] = k - 1
                b = occ_now.get(u, -1)
                if b >= 0 and nx[b] < 0:  # push the undecided agent standing there
                    top[2] = k
                    stack.append(frame(b, a))
                    status = 1
                else:
                    status = 2
                break
            if status == 2:  # so is every agent below it (their reservations stand)
                for f in reversed(stack):  # pulls, deepest first: who turned back at its first cell
                    pulled = f[4]
                    if pulled >= 0 and f[5] == 0 and nx[pulled] < 0 and here[f[0]] not in occ_next:
                        occ_next[here[f[0]]] = pulled
                        nx[pulled] = here[f[0]]
                break
            if status == 0:  # stay; the pusher (if any) tries its next candidate
                occ_next[here[a]] = a
                nx[a] = here[a]
                stack.pop()
    nxt[:] = nx


class _Swap:
    """LaCAM*'s swap test over the agents' own views (cells as `pibt_moves`' padded ints): D(a, x) <
    D(a, y) for adjacent x, y is agent a's heuristic bit at y towards x; a cell's free neighbours come
    from the viewing agent's obstacle map. Anything outside the view reads as unknown (no swap)."""

    def __init__(
        self,
        pos: np.ndarray,
        heuristic: np.ndarray,
        obstacles: np.ndarray,
        width: int,
        pad: int,
        first: np.ndarray,
    ):
        self.row, self.col = pos[:, 0].tolist(), pos[:, 1].tolist()
        self.pad = pad
        self.first_cell = first
        self.first = first.tolist()  # each agent's first-choice cell
        self.h, self.o = heuristic, obstacles
        self.side = heuristic.shape[-1]
        self.r = self.side // 2
        self.width = width
        self.channel = {-width: 0, width: 1, -1: 2, 1: 3}  # the heuristic channel of each step
        self.deltas = DELTAS[1:].tolist()
        self.steps = [dr * width + dc for dr, dc in self.deltas]
        self.at_goal = on_subgoal(heuristic).tolist()
        self.occ: dict[int, int] = {}

    def may_clear(self, cell: np.ndarray, first: np.ndarray) -> np.ndarray:
        """(M,) agents the clear operation could turn back although their first choice (`first`
        actions) is free: they move, a neighbour wants their cell, and the cell they enter has at most
        2 free sides (a corridor)."""
        r, first_cell = self.r, self.first_cell
        moving = first != 0
        wanted = np.zeros(int(max(cell.max(), first_cell.max())) + 1, dtype=bool)
        wanted[first_cell[moving]] = True
        m = cell.size
        rows = r + DELTAS[first, 0][:, None] + DELTAS[1:, 0]
        cols = r + DELTAS[first, 1][:, None] + DELTAS[1:, 1]
        sides = (self.o[np.arange(m)[:, None], rows, cols] == 0).sum(axis=1)
        return moving & wanted[cell] & (sides <= 2)

    def _view(self, a: int, v: int) -> tuple[int, int]:
        vr, vc = divmod(v, self.width)
        return vr - self.pad - self.row[a] + self.r, vc - self.pad - self.col[a] + self.r

    def _inside(self, lr: int, lc: int, margin: int = 0) -> bool:
        return margin <= lr < self.side - margin and margin <= lc < self.side - margin

    def neighbours(self, a: int, v: int) -> list[int] | None:
        lr, lc = self._view(a, v)
        if not self._inside(lr, lc, 1):
            return None
        o = self.o[a]
        return [v + step for (dr, dc), step in zip(self.deltas, self.steps) if not o[lr + dr, lc + dc]]

    def closer(self, a: int, x: int, y: int) -> bool | None:
        """D(a, x) < D(a, y) for adjacent cells (None outside a's view)."""
        lr, lc = self._view(a, y)
        if not self._inside(lr, lc):
            return None
        return bool(self.h[a, self.channel[x - y], lr, lc])

    def on_target(self, a: int, v: int) -> bool:
        """D(a, v) = 0 at a lone target cell (a goal vertex: every free neighbour one farther), not a
        cell of a region subgoal's border, which the agent only crosses."""
        lr, lc = self._view(a, v)
        if not self._inside(lr, lc) or self.o[a, lr, lc] or self.h[a, :, lr, lc].any():
            return False
        around = self.neighbours(a, v)
        return around is not None and all(self.closer(a, v, u) is True for u in around)

    def _exits(self, a: int, v: int, came: int) -> tuple[int, int] | None:
        """(how many cells an agent on `v` arriving from `came` could be pulled on to, one of them);
        a dead end held by an agent on its goal does not count (None: outside a's view)."""
        nbs = self.neighbours(a, v)
        if nbs is None:
            return None
        n, last = 0, -1
        for u in nbs:
            if u == came:
                continue
            b = self.occ.get(u, -1)
            if b >= 0 and self.at_goal[b]:
                around = self.neighbours(a, u)
                if around is not None and len(around) == 1:
                    continue
            n, last = n + 1, u
        return n, last

    def required(self, pusher: int, puller: int, v_pusher: int, v_puller: int) -> bool:
        """The pusher, going on through the puller, would push it down a corridor it cannot leave,
        and the puller wants to go the other way."""
        for _ in range(self.side * self.side):
            closer = self.closer(pusher, v_puller, v_pusher)
            if closer is None:
                return False
            if not closer:
                break
            exits = self._exits(pusher, v_puller, v_pusher)
            if exits is None or exits[0] >= 2:
                return False
            if exits[0] == 0:
                break
            v_pusher, v_puller = v_puller, exits[1]
        return self.closer(puller, v_pusher, v_puller) is True and (
            self.on_target(pusher, v_pusher) or self.closer(pusher, v_puller, v_pusher) is True
        )

    def possible(self, a: int, v_pusher: int, v_puller: int) -> bool:
        """Agent a on `v_puller`, walking away from `v_pusher` down its corridor, reaches a cell with
        two ways on (where the two can pass)."""
        origin = v_pusher
        for _ in range(self.side * self.side):
            if v_puller == origin:
                return False
            exits = self._exits(a, v_puller, v_pusher)
            if exits is None or exits[0] == 0:
                return False
            if exits[0] >= 2:
                return True
            v_pusher, v_puller = v_puller, exits[1]
        return False

    def partner(self, a: int, first: int, here: int, nx: list[int]) -> int:
        """The agent `a` must let pass (it then turns back and pulls it), or -1: the one on its first
        choice, or (the clear operation) a neighbour whose first choice is `a`'s cell and that wants
        to go on through `first`."""
        if first == here or first == _BLOCKED:
            return -1
        j = self.occ.get(first, -1)
        if j >= 0 and nx[j] < 0 and self.required(a, j, here, first) and self.possible(a, first, here):
            return j
        for step in self.steps:
            u = here + step
            k = self.occ.get(u, -1)
            if (
                k >= 0
                and u != first
                and self.first[k] == here
                and self.required(k, a, here, first)
                and self.possible(a, first, here)
            ):
                return k
        return -1


def _actions(cell: np.ndarray, nxt: np.ndarray, width: int) -> np.ndarray:
    diff = nxt - cell
    actions = np.zeros(cell.size, dtype=np.int64)
    for a, d in enumerate((-width, width, -1, 1), start=1):
        actions[diff == d] = a
    return actions


def on_subgoal(heuristic: np.ndarray) -> np.ndarray:
    """(M,) bool: the agent stands on its subgoal (no heuristic bit set at its own cell)."""
    c = heuristic.shape[-1] // 2
    return ~heuristic[:, :, c, c].astype(bool).any(axis=1)


def _check_obs(obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(positions, heuristic, action_mask) of the stacked observations, or a ValueError."""
    for key in ("position", "heuristic", "action_mask"):
        if key not in obs:
            raise ValueError(
                f"observations must hold {key!r} (stacked arrays plus 'position'), got {sorted(obs)}"
            )
    pos = np.asarray(obs["position"])
    if pos.ndim != 2 or pos.shape[1] != 2 or pos.dtype.kind not in "iu":
        raise ValueError(f"obs['position'] must be an (M, 2) integer array, got {pos.dtype} {pos.shape}")
    m = pos.shape[0]
    heuristic = np.asarray(obs["heuristic"])
    if heuristic.ndim != 4 or heuristic.shape[:2] != (m, 4) or heuristic.shape[2] != heuristic.shape[3]:
        raise ValueError(f"obs['heuristic'] must have shape ({m}, 4, l, l), got {heuristic.shape}")
    if heuristic.shape[-1] < 3 or heuristic.shape[-1] % 2 == 0:
        raise ValueError(f"PIBT needs an odd field of view of at least 3, got {heuristic.shape[-1]}")
    mask = np.asarray(obs["action_mask"])
    _check_shape("obs['action_mask']", mask, (m, 5))
    return pos, heuristic, mask


class PriorityTracker:
    """PIBT priorities kept across calls: 1 + steps since the agent last stood on its goal vertex (or
    since the episode began) + a random fraction fixed per episode; just the fraction on the goal
    vertex (distance 0: it yields to all).

    The count goes on through subgoal changes: an agent that crosses region borders keeps the
    priority it gained, so it wins contested cells in time (restarting it at every new subgoal let
    agents on their goals push such an agent back across a border forever). An agent that stood
    still off its goal for `stall_limit` steps plus a random 0..`stall_limit`-1 more restarts its count
    (the random part keeps two agents blocking each other, e.g. in a dead end, from restarting
    together): the one that restarts lets the other lead out. A new episode shows as a change of M
    or of the view, or as a jump of any agent."""

    def __init__(self, rng: np.random.Generator, stall_limit: int = STALL_LIMIT):
        self.rng = rng
        self.stall_limit = stall_limit
        self.reset()

    def reset(self) -> None:
        self._pos: np.ndarray | None = None

    def __call__(
        self, pos: np.ndarray, heuristic: np.ndarray, reached: np.ndarray | None = None
    ) -> np.ndarray:
        """(M,) priorities now; `reached` (M,) bool: agents that reached a goal in the last step and
        already see their next one (lifelong), whose count restarts as on arriving."""
        m = pos.shape[0]
        pos = pos.astype(np.int64)
        at_goal = on_subgoal(heuristic)
        prev = self._pos
        if (
            prev is None
            or prev.shape != pos.shape
            or self._view != heuristic.shape
            or (np.abs(pos - prev).sum(axis=1) > 1).any()
        ):  # a new episode
            self.elapsed = np.zeros(m, dtype=np.int64)
            self.stalled = np.zeros(m, dtype=np.int64)
            self.patience = np.zeros(m, dtype=np.int64)
            self.fraction = self.rng.random(m)
        else:
            self.elapsed += 1
            self.stalled = np.where((pos == prev).all(axis=1), self.stalled + 1, 0)
            k = self.stall_limit
            if np.count_nonzero(self.stalled >= k):
                due = np.flatnonzero(self.stalled == k)
                self.patience[due] = k + self.rng.integers(0, k, due.size)
                stuck = (self.stalled >= k) & (self.stalled >= self.patience)
                self.elapsed[stuck] = 0
                self.stalled[stuck] = 0
        self.elapsed[at_goal] = 0
        self.stalled[at_goal] = 0
        if reached is not None:
            self.elapsed[reached] = 0
            self.stalled[reached] = 0
        self._pos = pos
        self._view = heuristic.shape
        return np.where(at_goal, 0.0, 1.0 + self.elapsed) + self.fraction


def priority_marks(
    agents: np.ndarray, positions: np.ndarray, priority: np.ndarray, intent: np.ndarray | None = None
) -> np.ndarray:
    """The FoV agents maps (M, l, l) with every other agent marked 1 where its `priority` is at most
    the observer's and 2 where it is higher: what an agent sees of PIBT's order when its neighbours
    tell it their priorities (one number each), so a policy can learn who yields to whom.

    With `intent` (M,) (each agent's intended move, `rank_moves`' first column), a neighbour of higher
    priority is drawn at the cell it intends to enter instead (2, the observer's own cell included:
    it wants that cell), the others where they stand (1): the map of next step as PIBT would plan it."""
    agents = np.asarray(agents)
    pos = np.asarray(positions).astype(np.int64)
    prio = np.asarray(priority, dtype=np.float64)
    m = pos.shape[0]
    if agents.ndim != 3 or agents.shape[0] != m or agents.shape[1] != agents.shape[2]:
        raise ValueError(f"agents must have shape ({m}, l, l), got {agents.shape}")
    _check_shape("priority", prio, (m,))
    present = agents > 0
    if m == 0:
        return present.astype(np.uint8)
    r = agents.shape[-1] // 2
    targets = pos
    if intent is not None:
        intent = np.asarray(intent)
        _check_shape("intent", intent, (m,))
        if intent.dtype.kind not in "iu" or intent.min() < 0 or intent.max() > 4:
            raise ValueError(f"intent must hold actions 0..4, got {intent}")
        targets = pos + DELTAS[intent]
    low = np.minimum(pos.min(axis=0), targets.min(axis=0)) - r
    shape = tuple(np.maximum(pos.max(axis=0), targets.max(axis=0)) - low + r + 1)
    span = np.arange(-r, r + 1)
    rows = (pos[:, 0] - low[0])[:, None, None] + span[None, :, None]
    cols = (pos[:, 1] - low[1])[:, None, None] + span[None, None, :]
    here = np.full(shape, -np.inf)
    here[pos[:, 0] - low[0], pos[:, 1] - low[1]] = prio
    higher_here = present & (here[rows, cols] > prio[:, None, None])
    if intent is None:
        return (present * (1 + higher_here)).astype(np.uint8)
    claim = np.full(shape, -np.inf)  # the highest priority among the agents that intend each cell
    np.maximum.at(claim, (targets[:, 0] - low[0], targets[:, 1] - low[1]), prio)
    claimed = claim[rows, cols] > prio[:, None, None]
    return np.where(claimed, 2, present & ~higher_here).astype(np.uint8)


def distance_preferences(heuristic: np.ndarray, agents: np.ndarray | None = None) -> np.ndarray:
    """(M, 5) preferences = minus the exact change of the distance to the subgoal for each move
    (stay 0), read from the heuristic bits at the agent's cell (the neighbour is one closer) and at
    each neighbour pointing back (one farther). With `agents` (M, l, l), a cell another agent stands
    on ranks just below an equally good free one (PIBT's usual tie-break); other ties stay exact for
    the random tie-break of `pibt_moves` (a fixed rule can lock agents into a cycle that random
    ties leave)."""
    c = heuristic.shape[-1] // 2
    prefs = np.zeros((heuristic.shape[0], 5))
    for k in range(1, 5):
        dr, dc = DELTAS[k]
        closer = heuristic[:, k - 1, c, c]
        farther = heuristic[:, OPPOSITE[k] - 1, c + dr, c + dc]
        prefs[:, k] = closer.astype(np.float64) - farther
        if agents is not None:
            prefs[:, k] -= 0.25 * agents[:, c + dr, c + dc]
    return prefs


class _Prioritised:
    """What `PIBTController` and `PIBTShield` share: the seeded tie-break rng, the swap switch and the
    priorities kept across calls (`PriorityTracker`; `reset()` starts a new episode's)."""

    def __init__(self, seed: int | None = 0, swap: bool = True):
        self.rng = np.random.default_rng(seed)
        self.swap = swap
        self._priorities = PriorityTracker(self.rng)

    def reset(self) -> None:
        self._priorities.reset()


class PIBTController(_Prioritised):
    """Decentralised low-level controller: PIBT over each agent's own heuristic channels.

    Reads the stacked primitive observations plus `obs["position"]` (M, 2), as the options level
    passes them; works as `low_level` there and in the primitive env with any meta controller.
    Priorities are kept across calls (see `PriorityTracker`): call it once per env step (it counts the
    steps by its calls); a new episode is detected from the positions, and `reset()` forces one.
    `priority` and `intent` hold the (M,) priorities and first choices of the last call
    (`priority_marks` shows them to the agents). `swap` (on by default) runs the swap operation
    when the observations hold `obstacles` and the view is at least 5 wide (`pibt_moves`)."""

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        pos, heuristic, mask = _check_obs(obs)
        agents = obs.get("agents")
        if agents is not None:
            agents = np.asarray(agents)
            _check_shape("obs['agents']", agents, (pos.shape[0], *heuristic.shape[2:]))
        prefs = distance_preferences(heuristic, agents)
        self.priority = self._priorities(pos, heuristic, obs.get("goal_reached"))
        order = rank_moves(prefs, mask, self.rng)
        self.intent = order[:, 0]
        views = _swap_views(obs, heuristic) if self.swap else None
        return pibt_moves(prefs, pos, mask, self.priority, self.rng, order, views)


def _swap_views(obs: dict[str, np.ndarray], heuristic: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """`pibt_moves`' swap_views from the observations, where they allow the swap operation."""
    if "obstacles" not in obs or heuristic.shape[-1] < 5:
        return None
    return heuristic, np.asarray(obs["obstacles"])


class PIBTShield(_Prioritised):
    """One-step collision shield: any policy's per-agent action preferences (probabilities, logits)
    become conflict-free moves with `pibt_moves`, priorities as in `PIBTController` (so `obs` needs
    `position`, `heuristic` and `action_mask`; one call per env step), with the swap operation where
    `obs` holds `obstacles` (`swap`). An agent's top preference is kept whenever no other agent can
    contest its cell and the swap operation does not turn it back."""

    def __call__(self, preferences: np.ndarray, obs: dict[str, np.ndarray]) -> np.ndarray:
        pos, heuristic, mask = _check_obs(obs)
        prefs = np.asarray(preferences, dtype=np.float64)
        _check_shape("preferences", prefs, (pos.shape[0], 5))
        views = _swap_views(obs, heuristic) if self.swap else None
        return pibt_moves(prefs, pos, mask, self._priorities(pos, heuristic), self.rng, swap_views=views)
