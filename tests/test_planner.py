"""The classical planners: complete every layout of the repo's sets, never collide, use no prior map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from covrl.agents.batch import PlannerAgent, make_agent
from covrl.evaluation.runner import evaluate
from covrl.protocol.client import SimClient
from covrl.rules.scenarios import Scenario, is_completable, random_layout, read_scenarios
from covrl.sim_server.in_process import InProcessSession

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
# Mean steps the rollout planner must stay under on each set (it measures 26.02, 28.96, 32.60).
MEAN_STEPS_CEILING = {"open-100.jsonl": 26.5, "obstacles5-100.jsonl": 29.5, "obstacles10-500.jsonl": 33.0}


def in_process(agent, scenarios, **kwargs):
    return evaluate(lambda s: InProcessSession(**s), agent, scenarios, **kwargs).episodes


def test_rollout_planner_completes_every_layout_of_the_three_sets_through_the_simulator(sim_server):
    endpoint, sim_id = sim_server
    with SimClient(endpoint, sim_id=sim_id) as client:
        for name, ceiling in MEAN_STEPS_CEILING.items():
            scenarios = read_scenarios(SCENARIOS / name)
            episodes = evaluate(lambda s: client.create(**s), make_agent("rollout"), scenarios).episodes
            assert [e.scenario for e in episodes] == list(range(len(scenarios)))
            failed = [e.scenario for e in episodes if not e.success or e.collided]
            assert not failed, f"{name}: the planner failed scenarios {failed}"
            assert all(e.covered == e.coverable for e in episodes)
            mean = float(np.mean([e.steps for e in episodes]))
            assert mean <= ceiling, f"{name}: mean steps {mean:.2f} above {ceiling}"


def test_frontier_planner_completes_the_five_obstacle_set():
    episodes = in_process(make_agent("frontier"), read_scenarios(SCENARIOS / "obstacles5-100.jsonl"))
    assert all(e.success and not e.collided for e in episodes)


@pytest.mark.parametrize("planner", ["rollout", "frontier"])
def test_planners_cover_odd_sized_grids_with_uncoverable_pockets(planner):
    # Not completable: some free cells can never be covered; success still means covering all
    # the coverable ones, and the planner must find out by itself what is reachable.
    rng = np.random.default_rng(7)
    scenarios = [random_layout(rng, 12, 7, 14) for _ in range(40)]
    assert not all(is_completable(s.obstacle_grid(), s.start) for s in scenarios)
    episodes = in_process(PlannerAgent(planner), scenarios, max_steps=400)
    assert all(e.success and not e.collided for e in episodes), [e.scenario for e in episodes if not e.success]


def test_rollout_planner_threads_a_serpentine_corridor():
    # Walls at y=2 (open at x=8) and y=5 (open at x=0): the robot must snake through both gaps.
    walls = tuple((x, 2) for x in range(8)) + tuple((x, 5) for x in range(1, 9))
    scenario = Scenario(9, 9, (0, 0), walls)
    assert is_completable(scenario.obstacle_grid(), scenario.start)
    (episode,) = in_process(make_agent("rollout"), [scenario])
    assert episode.success and not episode.collided
    assert episode.steps < 40


def test_the_planner_knows_nothing_it_has_not_sensed():
    # Two layouts that differ only by an obstacle in the far corner: the robot must act the same
    # until its rays first reach that corner.
    plain = Scenario(9, 9, (1, 1), ((3, 3),))
    corner = Scenario(9, 9, (1, 1), ((3, 3), (8, 8)))
    a, b = in_process(make_agent("rollout"), [plain, corner], num_envs=1)
    seen = next(t for t, (x, y) in enumerate(b.positions) if max(abs(x - 8), abs(y - 8)) <= 1)
    assert seen > 0
    assert a.actions[:seen] == b.actions[:seen]
    assert a.success and b.success


def _brute_force_best_moves(grid, robot, base_policies, lookahead):
    """Every safe move's shortest simulated coverage with every ``lookahead``-move sequence
    (moves onto cells not known to be obstacles) tried before each base policy, unpruned."""

    def shortest(cell, uncovered, moves):
        if moves == 0 or not uncovered:
            return min(policy.cost(cell, uncovered, robot.passable) for policy in base_policies)
        costs = [1 + shortest(n, uncovered & ~grid.window[n], moves - 1)
                 for n in grid.neighbour[cell] if n is not None and (robot.passable >> n) & 1]
        return min(costs) if costs else None

    rated = {}
    for action in robot.safe_moves():
        cell = grid.neighbour[robot.position][action]
        cell = robot.position if cell is None else cell
        if cell == robot.position and not grid.window[cell] & robot.uncovered:
            continue
        cost = shortest(cell, robot.uncovered & ~grid.window[cell], lookahead - 1)
        if cost is not None:
            rated[action] = 1 + cost
    best = min(rated.values())
    return sorted(action for action, cost in rated.items() if cost == best)


@pytest.mark.parametrize("lookahead", [1, 2, 3])
def test_the_rollout_lookahead_rates_moves_as_an_unpruned_search_does(lookahead):
    # Random robot maps on a 7 x 6 grid: some cells covered, some obstacles seen. The planner cuts
    # its simulations short once they cannot beat the best so far; that must not change its answer.
    from covrl.agents.planners import RolloutPlanner
    from covrl.agents.robot_map import RobotMap
    from covrl.rules.bitgrid import bit_grid

    grid, rng = bit_grid(7, 6), np.random.default_rng(lookahead)
    planner = RolloutPlanner(grid, lookahead=lookahead)
    differs = 0
    for _ in range(60):
        obstacles = rng.random((6, 7)) < 0.15
        covered = (rng.random((6, 7)) < 0.4) & ~obstacles
        x, y = int(rng.integers(7)), int(rng.integers(6))
        obstacles[y, x] = False
        robot = RobotMap.from_memory(grid, (x, y), covered, obstacles)
        expected = _brute_force_best_moves(grid, robot, planner.base_policies, lookahead)
        assert planner.best_moves(robot) == expected
        differs += expected != RolloutPlanner(grid).best_moves(robot)
    if lookahead > 1:
        assert differs > 0  # the deeper search does change some answers


def test_a_rollout_lookahead_below_one_move_is_refused():
    from covrl.agents.planners import RolloutPlanner
    from covrl.rules.bitgrid import bit_grid

    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="lookahead must be a whole number of moves, at least 1"):
            RolloutPlanner(bit_grid(5, 5), lookahead=bad)



def _random_robot_maps(rng, width, height, count):
    from covrl.agents.robot_map import RobotMap
    from covrl.rules.bitgrid import bit_grid

    grid, robots = bit_grid(width, height), []
    for _ in range(count):
        obstacles = rng.random((height, width)) < 0.12
        covered = (rng.random((height, width)) < 0.5) & ~obstacles
        x, y = int(rng.integers(width)), int(rng.integers(height))
        obstacles[y, x] = False
        robot = RobotMap.from_memory(grid, (x, y), covered, obstacles)
        robots.append((robot.position, robot.covered, robot.obstacles))
    return grid, robots


def test_a_planner_pool_gives_the_moves_the_planner_gives_in_this_process():
    from covrl.agents.planner_pool import PlannerPool, PlannerPoolError
    from covrl.agents.planners import RolloutPlanner
    from covrl.agents.robot_map import RobotMap

    rng = np.random.default_rng(3)
    with PlannerPool(2) as pool:
        assert pool.processes == 2
        for width, height, lookahead in ((9, 9, 1), (12, 7, 2), (9, 9, 2)):
            grid, robots = _random_robot_maps(rng, width, height, 25)
            planner = RolloutPlanner(grid, lookahead=lookahead)
            collect = pool.submit(width, height, lookahead, robots)
            with pytest.raises(RuntimeError, match="collect the previous submission"):
                pool.submit(width, height, lookahead, robots)
            assert collect() == [planner.best_moves(RobotMap.from_masks(grid, *robot)) for robot in robots]
        # A request the planner cannot answer comes back as an error naming the worker's failure,
        # and the worker goes on serving.
        collect = pool.submit(9, 9, 0, robots[:3])
        with pytest.raises(RuntimeError, match="(?s)planner worker 0 failed:.*lookahead must be a whole number"):
            collect()
        grid, robots = _random_robot_maps(rng, 9, 9, 4)
        assert pool.submit(9, 9, 1, robots)() == [RolloutPlanner(grid).best_moves(RobotMap.from_masks(grid, *r)) for r in robots]
    with pytest.raises(RuntimeError, match="the planner pool is closed"):
        pool.submit(9, 9, 1, robots)
    # A worker that dies is reported, by the next submission or by its collection.
    with PlannerPool(2) as pool:
        pool._workers[1].kill()
        pool._workers[1].join(5)
        with pytest.raises(PlannerPoolError, match="planner worker 1 ended unexpectedly"):
            pool.submit(9, 9, 1, robots)()
        with pytest.raises(RuntimeError, match="the planner pool is closed"):  # no half-answered batches after that
            pool.submit(9, 9, 1, robots)
    with pytest.raises(ValueError, match="processes must be a positive whole number"):
        PlannerPool(0)
