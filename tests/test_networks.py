"""The named feature extractors: the frontier distance field is the planner's breadth-first search."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from covrl.rules.bitgrid import bit_grid
from covrl.agents.planners import cell_preferences, nearest_target
from covrl.agents.robot_map import RobotMap
from covrl.agents.spaces import to_gym_space
from covrl.rules.observation import egocentric_memory
from covrl.sim_server.in_process import InProcessSession
from covrl.trainer.hyperparams import HyperparamError, model_kwargs, resolve_hyperparams
from covrl.trainer.networks import FrontierDistance


def test_frontier_distance_at_the_robot_and_its_neighbours_is_the_planners_search_distance():
    session = InProcessSession(num_envs=16, obstacles=[0, 10], observation="egocentric", seed=4, autoreset=True)
    extractor = FrontierDistance(to_gym_space(session.observation_space))
    grid = bit_grid(9, 9)
    preference = cell_preferences(grid)[0]
    obs = session.reset(seed=4)["obs"]
    rng = np.random.default_rng(1)
    compared = 0
    for _ in range(40):
        features = extractor(torch.as_tensor(obs)).reshape(-1, 5, 17, 17).numpy()
        position, covered, obstacles = egocentric_memory(obs, 9, 9)
        for i in range(len(obs)):
            robot = RobotMap.from_memory(grid, position[i], covered[i], obstacles[i])
            # Every cell of the robot's window: its distance in moves to the nearest useful cell.
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    x, y = int(position[i][0]) + dx, int(position[i][1]) + dy
                    if not (0 <= x < 9 and 0 <= y < 9) or obstacles[i][y, x]:
                        continue
                    found = nearest_target(grid, grid.cell(x, y), robot.uncovered, robot.passable, preference)
                    expected = 1.0 if found is None else found[1] / 48
                    assert features[i, 3, 8 + dy, 8 + dx] == pytest.approx(expected), (i, dx, dy)
                    compared += 1
        last = obs
        obs = session.step(rng.integers(0, 4, size=16))["obs"]
    assert compared > 1000
    # The first three planes are the observation itself; the last, the useful cells.
    assert np.array_equal(features[:, :3].reshape(len(last), -1), last)
    assert set(np.unique(features[:, 4])) <= {0.0, 1.0} and features[:, 4].any()


def test_a_features_extractor_is_named_in_the_hyperparameters_and_an_unknown_name_is_refused():
    params = resolve_hyperparams("maskable_ppo", overrides=["policy_kwargs={features_extractor_class: frontier_distance}"])
    assert params["policy_kwargs"]["features_extractor_class"] == "frontier_distance"  # settings stay JSON
    assert model_kwargs(params)["policy_kwargs"]["features_extractor_class"] is FrontierDistance
    with pytest.raises(HyperparamError, match="unknown features_extractor_class 'nope': choose one of frontier_distance"):
        model_kwargs(resolve_hyperparams("maskable_ppo", overrides=["policy_kwargs={features_extractor_class: nope}"]))


def test_frontier_distance_refuses_an_observation_that_is_not_an_egocentric_window():
    import gymnasium as gym

    with pytest.raises(ValueError, match="not the egocentric observation of a square grid"):
        FrontierDistance(gym.spaces.Box(0, 1, (11,), np.float32))
