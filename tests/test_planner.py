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
