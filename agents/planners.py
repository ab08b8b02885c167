"""Classical online coverage planners: nearest frontier, and a rollout planner built on it.

Both plan on the robot's own map (:class:`~covrl.agents.robot_map.RobotMap`), optimistically:
cells it has not sensed are assumed free. Only the first move of a plan is executed, and it
always goes to a cell the rays have read as free (or off the grid, which stays put), so a
planner never collides; the map is updated after every step and the plan is made again.

*Nearest frontier* (the base policy): go to the nearest cell (shortest path over cells not
known to be obstacles) whose 3x3 window still holds uncovered cells; among the nearest, take
the one whose window uncovers most, then the first in a fixed cell order (the *preference*).

*Rollout* (one-step lookahead over the base policy): for every safe move, simulate the move
and then the base policy to the end of the coverage, on the optimistic map, with each of
several cell preferences; take the move with the shortest simulated coverage (ties: the move
that uncovers most now, then the first in action order). The simulation is exact on the
optimistic map because the base policy's path only crosses cells whose windows are already
covered, so it can jump straight to each target. On a fully known map a rollout is never
worse than the best of its base policies (each is a fixed feedback rule, so following it from
the state it leads to gives the rest of its own run), and usually much better.
With a ``lookahead`` of ``k`` moves, every sequence of ``k`` moves onto cells not known to be
obstacles is simulated before the base policy takes over, and a first move is rated by its best
sequence. Each move more costs up to four times the planning time; on the larger grids two moves
plan a little shorter coverage than one (the teacher of ``covrl imitate --teacher-lookahead``).
"""

from __future__ import annotations

from typing import Iterator, Sequence

from covrl.rules.bitgrid import BitGrid
from covrl.agents.robot_map import RobotMap


def cell_preferences(grid: BitGrid) -> list[tuple[int, ...]]:
    """Cell orders that break ties between equally near, equally useful targets (higher first).

    :return: five orders: nearest the border first, then row-major from the south-west, row-major
        from the north-east, column-major from the south-west and column-major from the north-east.
    """
    w, h = grid.width, grid.height
    cells = range(grid.size)
    border = tuple(-min(c % w, w - 1 - c % w, c // w, h - 1 - c // w) for c in cells)
    row_major = tuple(-c for c in cells)
    column_major = tuple(-((c % w) * h + c // w) for c in cells)
    return [border, row_major, tuple(-p for p in row_major), column_major, tuple(-p for p in column_major)]


def nearest_target(
    grid: BitGrid, position: int, uncovered: int, passable: int, preference: Sequence[int]
) -> tuple[int, int] | None:
    """The base policy's next target: the nearest passable cell whose window holds uncovered cells.

    :param grid: the grid geometry.
    :param position: the robot's cell (bit index).
    :param uncovered: cells still to cover.
    :param passable: cells the robot may cross.
    :param preference: per-cell tie-break score, higher first (see :func:`cell_preferences`).
    :return: ``(target cell, distance in moves)``, or None when no such cell is reachable.
    """
    useful = grid.dilate8(uncovered) & passable
    if not useful:
        return None
    frontier = reached = 1 << position
    distance = 0
    hit = frontier & useful
    if not hit:
        # Breadth-first search, one move per round, with grid.dilate4 inlined (the hot loop).
        width, full, not_west, not_east = grid.width, grid.full, grid.not_west_column, grid.not_east_column
        while not hit:
            grown = (
                ((frontier << 1) & not_west) | ((frontier >> 1) & not_east) | ((frontier << width) & full) | (frontier >> width)
            )
            frontier = grown & passable & ~reached
            if not frontier:
                return None
            reached |= frontier
            distance += 1
            hit = frontier & useful
    if not hit & (hit - 1):  # a single candidate
        return hit.bit_length() - 1, distance
    window = grid.window
    target, best = -1, (-1, 0)
    for cell in grid.cells(hit):
        key = ((window[cell] & uncovered).bit_count(), preference[cell])
        if key > best:
            target, best = cell, key
    return target, distance


class BasePolicy:
    """The nearest-frontier policy with one cell preference, simulated on an optimistic map.

    Simulations are deterministic, so the remaining cost of every state a simulation passes
    through is remembered (up to ``memo_size`` states): the next decisions, one step further
    along the same path, mostly find their answers there.

    :param grid: the grid geometry.
    :param preference: per-cell tie-break score, higher first.
    :param memo_size: states remembered before the memo is cleared.
    """

    def __init__(self, grid: BitGrid, preference: Sequence[int], memo_size: int = 200_000) -> None:
        self.grid = grid
        self.preference = preference
        self.memo_size = memo_size
        self._memo: dict[tuple[int, int, int], int] = {}

    def cost(self, position: int, uncovered: int, passable: int, limit: int | None = None) -> int | None:
        """Moves to cover ``uncovered`` from ``position`` (whose window is covered), or None above ``limit``."""
        memo, window = self._memo, self.grid.window
        path: list[tuple[tuple[int, int, int], int]] = []
        cost = 0
        while True:
            state = (position, uncovered, passable)
            known = memo.get(state)
            if known is not None:
                total = cost + known
                break
            path.append((state, cost))
            found = nearest_target(self.grid, position, uncovered, passable, self.preference)
            if found is None:
                total = cost
                break
            position, distance = found
            cost += distance
            if limit is not None and cost > limit:
                return None
            uncovered &= ~window[position]
        if len(memo) + len(path) > self.memo_size:
            memo.clear()
        for state, before in path:
            memo[state] = total - before
        return None if limit is not None and total > limit else total


def first_move_towards(grid: BitGrid, robot: RobotMap, target: int) -> int:
    """The first action of a shortest path from the robot to ``target`` over passable cells.

    :raises ValueError: when ``target`` cannot be reached.
    """
    passable = robot.passable
    # Grow a distance front from the target until it touches one of the robot's safe neighbours.
    front = reached = 1 << target
    while True:
        for action, cell in enumerate(grid.neighbour[robot.position]):
            if cell is not None and (front >> cell) & 1 and not (robot.obstacles >> cell) & 1:
                return action
        front = grid.dilate4(front) & passable & ~reached
        if not front:
            raise ValueError("the target cannot be reached from the robot's cell")
        reached |= front


class FrontierPlanner:
    """Nearest-frontier coverage: walk to the nearest cell whose window still uncovers something.

    :param grid: the grid geometry.
    """

    name = "frontier"

    def __init__(self, grid: BitGrid) -> None:
        self.grid = grid
        self.preference = cell_preferences(grid)[0]

    def act(self, robot: RobotMap) -> int:
        """The next action for ``robot`` (0 east, 1 west, 2 north, 3 south); never a collision."""
        grid, uncovered = self.grid, robot.uncovered
        if grid.window[robot.position] & uncovered:
            # Only at the start: covering its own window takes a step too, so take the best one.
            return max(robot.safe_moves(), key=lambda a: (_gain(grid, robot, a, uncovered), -a))
        found = nearest_target(grid, robot.position, uncovered, robot.passable, self.preference)
        if found is None:
            return robot.safe_moves()[0]  # nothing left that the robot can reach; the episode is ending
        return first_move_towards(grid, robot, found[0])


class RolloutPlanner:
    """One-step rollout of the nearest-frontier policy under several tie-break orders.

    :param grid: the grid geometry.
    :param preferences: cell orders for the base policy (default :func:`cell_preferences`).
    :param lookahead: moves simulated in every order before the base policy takes over (1: the
        ``rollout`` planner; each more multiplies the planning time by up to four).
    """

    name = "rollout"

    def __init__(self, grid: BitGrid, preferences: list[Sequence[int]] | None = None, lookahead: int = 1) -> None:
        if isinstance(lookahead, bool) or not isinstance(lookahead, int) or lookahead < 1:
            raise ValueError(f"lookahead must be a whole number of moves, at least 1, got {lookahead!r}")
        self.grid = grid
        self.lookahead = lookahead
        preferences = preferences if preferences is not None else cell_preferences(grid)
        self.base_policies = [BasePolicy(grid, preference) for preference in preferences]

    def act(self, robot: RobotMap) -> int:
        """The next action for ``robot`` (0 east, 1 west, 2 north, 3 south); never a collision."""
        best_action, best_key = None, None
        for action, cost, gain in self._candidates(robot):
            if best_key is None or (cost, -gain) < best_key:
                best_action, best_key = action, (cost, -gain)
        return best_action if best_action is not None else robot.safe_moves()[0]

    def best_moves(self, robot: RobotMap) -> list[int]:
        """Every safe move whose simulated coverage is the shortest, in action order.

        :meth:`act` picks one of them (the one that uncovers most now); any of them is as good
        by the rollout's own measure, which makes them the labels of an imitation learner.
        """
        candidates = list(self._candidates(robot))
        if not candidates:
            return robot.safe_moves()[:1]
        shortest = min(cost for _, cost, _ in candidates)
        return sorted(action for action, cost, _ in candidates if cost == shortest)

    def _candidates(self, robot: RobotMap) -> Iterator[tuple[int, int, int]]:
        """``(action, simulated moves to full coverage, cells it uncovers now)`` of the useful safe moves.

        Simulations longer than the best found so far are cut short, so a move is left out
        only when it is worse than one yielded before it (ties are always yielded).
        """
        grid, uncovered, passable = self.grid, robot.uncovered, robot.passable
        best = None
        for action in robot.safe_moves():
            cell = _landing(grid, robot, action)
            if cell == robot.position and not grid.window[cell] & uncovered:
                continue  # a move off the grid that uncovers nothing is a wasted step
            rest = uncovered & ~grid.window[cell]
            shortest = self._shortest(cell, rest, passable, self.lookahead - 1, None if best is None else best - 1)
            if shortest is None:
                continue
            best = 1 + shortest if best is None else min(best, 1 + shortest)
            yield action, 1 + shortest, (uncovered & grid.window[cell]).bit_count()

    def _shortest(self, cell: int, uncovered: int, passable: int, moves: int, limit: int | None) -> int | None:
        """Fewest simulated moves to cover ``uncovered`` from ``cell``: ``moves`` free moves, then
        the best base policy; None when every way takes more than ``limit``."""
        if moves == 0 or not uncovered:
            shortest = None
            for policy in self.base_policies:
                cost = policy.cost(cell, uncovered, passable, limit)
                if cost is not None:
                    shortest = limit = cost
            return shortest
        shortest = None
        for neighbour in self.grid.neighbour[cell]:
            if neighbour is None or not (passable >> neighbour) & 1 or (limit is not None and limit < 1):
                continue  # off the grid (a wasted move), a known obstacle, or no move left under the limit
            cost = self._shortest(neighbour, uncovered & ~self.grid.window[neighbour], passable, moves - 1,
                                  None if limit is None else limit - 1)
            if cost is not None:
                shortest = 1 + cost
                limit = shortest
        return shortest


def _landing(grid: BitGrid, robot: RobotMap, action: int) -> int:
    cell = grid.neighbour[robot.position][action]
    return robot.position if cell is None else cell


def _gain(grid: BitGrid, robot: RobotMap, action: int, uncovered: int) -> int:
    return (grid.window[_landing(grid, robot, action)] & uncovered).bit_count()


PLANNERS = {planner.name: planner for planner in (FrontierPlanner, RolloutPlanner)}
