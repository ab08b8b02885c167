"""The independent replay against hand-built answers and against the simulator core."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from covrl.evaluation.episodes import Episode, read_trajectories, write_trajectories
from covrl.evaluation.replay import replay
from covrl.rules.scenarios import Scenario, random_layout
from covrl.sim_server.settings import WorldSettings
from covrl.sim_server.world import CoverageWorld

EAST, WEST, NORTH, SOUTH = 0, 1, 2, 3


def test_moves_off_the_grid_stay_put_and_cover_the_window():
    played = replay(Scenario(9, 9, (0, 0), ()), [WEST, SOUTH])
    assert played.positions == [(0, 0), (0, 0), (0, 0)]
    assert played.covered[0].sum() == 1  # only the start cell at reset
    assert played.covered[1].sum() == 4  # then the corner's window
    assert not played.collided and not played.success


def test_a_collision_keeps_the_robot_in_place_and_ends_the_episode():
    scenario = Scenario(9, 9, (4, 4), ((5, 4),))
    played = replay(scenario, [EAST])
    assert played.positions == [(4, 4), (4, 4)]
    assert played.collided and not played.success
    assert played.rewards[0] == pytest.approx(-0.1 - 10.0)
    assert played.covered[1].sum() == 1  # a collision covers nothing
    with pytest.raises(ValueError, match="ended after 1 steps"):
        replay(scenario, [EAST, WEST])


def test_one_step_to_the_centre_of_a_3x3_grid_succeeds_with_the_completion_bonus():
    played = replay(Scenario(3, 3, (1, 0), ()), [NORTH])
    assert played.success and played.steps == 1
    # -0.1 step + 0.1 * 8 new cells + 0.01 safe move + 10 completion
    assert played.rewards[0] == pytest.approx(-0.1 + 0.8 + 0.01 + 10.0, abs=1e-5)


def test_a_layout_covered_at_reset_ends_on_the_first_step():
    played = replay(Scenario(2, 2, (0, 0), ((1, 1),)), [EAST], initial_coverage="window")
    assert played.success and played.steps == 1 and played.positions == [(0, 0), (1, 0)]


def test_truncation_at_the_cap():
    played = replay(Scenario(9, 9, (0, 0), ()), [WEST] * 3, max_steps=3)
    assert played.truncated and not played.success and played.steps == 3


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), obstacles=st.integers(0, 12), window=st.booleans())
def test_replay_agrees_with_the_simulator_core(seed, obstacles, window):
    rng = np.random.default_rng(seed)
    scenario = random_layout(rng, 9, 9, obstacles)
    coverage = "window" if window else "start"
    world = CoverageWorld(
        WorldSettings.from_dict(
            {"scenarios": [scenario.to_dict()], "autoreset": False, "max_steps": 60, "initial_coverage": coverage}
        )
    )
    world.reset()
    actions, positions, covered, rewards = [], [tuple(world.position[0])], [int(world.covered[0])], []
    for _ in range(60):
        action = int(rng.integers(4))
        out = world.step(np.array([action]))
        actions.append(action)
        positions.append(tuple(int(v) for v in out["info"]["position"][0]))
        covered.append(int(out["info"]["covered"][0]))
        rewards.append(float(out["reward"][0]))
        if out["terminated"][0] or out["truncated"][0]:
            final = out["final"]["info"]
            break
    played = replay(scenario, actions, coverage, max_steps=60)
    assert played.positions == positions
    assert [int(c.sum()) for c in played.covered] == covered
    assert played.rewards == pytest.approx(rewards, abs=1e-5)
    assert played.collided == bool(final["collided"][0])
    assert played.success == bool(final["success"][0])
    assert played.coverable == int(final["coverable"][0])
    assert np.array_equal(played.covered[-1], world.covered_grid[0])


def test_trajectory_file_round_trip(tmp_path):
    episode = Episode(
        scenario=3, positions=[(0, 0), (1, 0)], actions=[EAST], collided=False, success=True, steps=1, ret=0.5,
        covered_start=1, covered=6, coverable=6, agent="rollout", initial_coverage="window", max_steps=100,
    )  # fmt: skip
    path = tmp_path / "t.jsonl"
    write_trajectories(path, [episode, episode])
    assert read_trajectories(path) == [episode, episode]
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary file was renamed over the target


def test_a_trajectory_whose_positions_do_not_match_its_steps_is_refused(tmp_path):
    path = tmp_path / "bad.jsonl"
    path.write_text('{"scenario": 0, "positions": [[0, 0]], "actions": [0], "collided": false, "success": false, "steps": 1, "return": 0}\n')
    with pytest.raises(ValueError, match="bad.jsonl:1: trajectory has 1 steps"):
        read_trajectories(path)
