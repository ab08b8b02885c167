"""Action masking: the simulator's ``action_mask`` reaches MaskablePPO, in training and evaluation."""

from __future__ import annotations

import numpy as np
from sb3_contrib import MaskablePPO

from covrl.agents.batch import PolicyAgent
from covrl.agents.checkpoints import algorithm_class
from covrl.evaluation.runner import run_episodes
from covrl.protocol.client import SimClient
from covrl.rules.scenarios import random_layout
from covrl.trainer import RemoteCoverageEnv, RemoteVecEnv
from covrl.trainer.hyperparams import default_hyperparams

# The robot starts at (4, 4) with obstacles east and south of it.
BOXED = {"width": 9, "height": 9, "start": [4, 4], "obstacles": [[5, 4], [4, 3]]}


def test_vec_env_and_gym_env_expose_the_simulators_masks(sim_server):
    endpoint, sim_id = sim_server
    env = RemoteVecEnv(2, connect=endpoint, sim_id=sim_id, scenarios=[BOXED])
    try:
        env.reset()
        expected = [[False, True, True, False]] * 2
        assert env.action_masks().tolist() == expected
        assert np.stack(env.env_method("action_masks")).tolist() == expected
        assert env.has_attr("action_masks")
        env.step(np.array([1, 1]))  # both move west to (3, 4): only the obstacle at (4, 3) is diagonal now
        assert env.action_masks().tolist() == [[True] * 4] * 2
    finally:
        env.close()
    with RemoteCoverageEnv(connect=endpoint, sim_id=sim_id, scenarios=[BOXED]) as single:
        single.reset()
        assert single.action_masks().tolist() == [False, True, True, False]


def test_maskable_ppo_trains_through_the_simulator_and_never_collides_in_evaluation(sim_server):
    endpoint, sim_id = sim_server
    assert algorithm_class("maskable_ppo") is MaskablePPO
    hyperparams = default_hyperparams("maskable_ppo") | {"n_steps": 64, "batch_size": 64, "n_epochs": 1}
    env = RemoteVecEnv(4, connect=endpoint, sim_id=sim_id, obstacles=10, seed=0)
    try:
        model = MaskablePPO("MlpPolicy", env, seed=0, **hyperparams)
        model.learn(512)
        assert model.num_timesteps >= 512
    finally:
        env.close()

    # A barely trained policy among dense obstacles: without masks it collides in most episodes.
    rng = np.random.default_rng(0)
    scenarios = [random_layout(rng, 9, 9, 10, completable=True) for _ in range(8)]
    with SimClient(endpoint, sim_id=sim_id) as client:
        session = client.create(scenarios=[s.to_dict() for s in scenarios], num_envs=8, max_steps=60)
        episodes = run_episodes(session, PolicyAgent(model, {"observation": "paper"}, "masked"), scenarios)
        session.close()
    assert len(episodes) == 8
    assert not any(e.collided for e in episodes)
