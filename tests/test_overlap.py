"""Overlapped rollouts (trainer/overlap.py) against SB3's synchronous loop, on a real simulator.

Each test builds two identical grouped environments (one session per group on a simulator
process) and two models from the same seed: one collects its rollouts with SB3's own loop, the
other with the overlapped pipeline. Every rollout buffer (observations, actions, rewards,
episode starts, values, log-probabilities, returns, advantages, action masks) must be equal bit
for bit, and so must the parameters after the updates.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sb3_contrib import MaskablePPO
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.callbacks import BaseCallback

from covrl.protocol.client import SimClient
from covrl.sim_server.in_process import InProcessClient
from covrl.trainer.eager_vec_env import EagerRemoteVecEnv, sends_on_step_async
from covrl.trainer.grouped_vec_env import GroupedVecEnv, split_groups
from covrl.trainer.overlap import OverlappedRollouts, can_overlap, overlap_groups, overlapped_class
from covrl.trainer.vec_env import RemoteVecEnv

BUFFER_FIELDS = ("observations", "actions", "rewards", "episode_starts", "values", "log_probs", "returns", "advantages")


class BufferRecorder(BaseCallback):
    """Keeps a copy of the rollout buffer at the end of every rollout."""

    def __init__(self) -> None:
        super().__init__()
        self.rollouts: list[dict[str, np.ndarray]] = []

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        buffer = self.model.rollout_buffer
        fields = [*BUFFER_FIELDS, *(["action_masks"] if hasattr(buffer, "action_masks") else [])]
        self.rollouts.append({name: getattr(buffer, name).copy() for name in fields})


def grouped_env(client: SimClient, n_envs: int, n_groups: int, group_class: type = RemoteVecEnv, **settings) -> GroupedVecEnv:
    """``n_envs`` environments in ``n_groups`` VecEnvs of ``group_class`` (one session each) on ``client``'s simulator."""
    base = {"obstacles": 5, "max_steps": 12, **settings}  # short episodes: collisions and timeouts happen
    return split_groups(n_envs, n_groups, lambda share, offset: group_class(share, client=client, seed=100 + offset, **base))


def train(cls, client: SimClient, n_envs: int, n_groups: int, rollouts: int, group_class: type = RemoteVecEnv, **params):
    """Train ``cls`` from seed 0 for ``rollouts`` rollouts; return its buffers, parameters and env."""
    env = grouped_env(client, n_envs, n_groups, group_class)
    try:
        model = cls("MlpPolicy", env, seed=0, device="cpu", **params)
        recorder = BufferRecorder()
        model.learn(total_timesteps=rollouts * params["n_steps"] * n_envs, callback=recorder)
        parameters = [p.detach().clone() for p in model.policy.parameters()]
        return recorder.rollouts, parameters, model, env
    finally:
        env.close()


def assert_same_training(synchronous, overlapped) -> None:
    sync_rollouts, sync_params, _, _ = synchronous
    over_rollouts, over_params, _, _ = overlapped
    assert len(sync_rollouts) == len(over_rollouts) > 0
    for k, (a, b) in enumerate(zip(sync_rollouts, over_rollouts)):
        assert a.keys() == b.keys()
        for name in a:
            assert a[name].shape == b[name].shape, f"rollout {k}: {name} shapes differ"
            assert np.array_equal(a[name], b[name]), f"rollout {k}: {name} differs"
    for p, q in zip(sync_params, over_params):
        assert torch.equal(p, q)


@pytest.mark.parametrize(
    "algo, n_envs, n_groups, group_class, params",
    [
        (PPO, 4, 2, RemoteVecEnv, {"n_steps": 48, "batch_size": 64, "n_epochs": 2}),
        (PPO, 4, 2, EagerRemoteVecEnv, {"n_steps": 48, "batch_size": 64, "n_epochs": 2}),
        (PPO, 5, 3, EagerRemoteVecEnv, {"n_steps": 24, "batch_size": 40, "n_epochs": 1}),
        (A2C, 1, 1, EagerRemoteVecEnv, {"n_steps": 5}),
        (MaskablePPO, 3, 2, RemoteVecEnv, {"n_steps": 32, "batch_size": 32, "n_epochs": 1}),
    ],
    ids=["ppo-4envs-2groups-threads", "ppo-4envs-2groups-eager", "ppo-5envs-3groups-eager", "a2c-1env-eager",
         "maskable-3envs-2groups-threads"],
)
def test_overlapped_rollouts_fill_the_same_buffer_as_sb3(sim_server, algo, n_envs, n_groups, group_class, params):
    endpoint, sim_id = sim_server
    rollouts = 3 if algo is A2C else 2
    with SimClient(endpoint, sim_id=sim_id) as client:
        synchronous = train(algo, client, n_envs, n_groups, rollouts, RemoteVecEnv, **params)
        overlapped = train(overlapped_class(algo), client, n_envs, n_groups, rollouts, group_class, **params)
    _, _, model, env = overlapped
    assert can_overlap(model, env)
    assert env.max_in_flight == n_groups  # every group had a step in flight at once
    episodes = [r["episode_starts"].sum() for r in synchronous[0]]
    assert sum(episodes) > 0  # episodes ended inside the rollouts (resets are part of the check)
    assert_same_training(synchronous, overlapped)


def test_no_overlap_flag_uses_sb3s_loop(sim_server):
    endpoint, sim_id = sim_server
    with SimClient(endpoint, sim_id=sim_id) as client:
        env = grouped_env(client, 2, 2)
        try:
            model = overlapped_class(PPO)("MlpPolicy", env, seed=0, device="cpu", n_steps=8, batch_size=16, n_epochs=1)
            model.overlap = False
            model.learn(total_timesteps=16)
        finally:
            env.close()
    assert model.num_timesteps == 16
    assert env.max_in_flight == 2  # SB3's loop steps both groups at once through step_wait, never one alone


def test_grouped_env_concatenates_its_groups(sim_server):
    endpoint, sim_id = sim_server
    with SimClient(endpoint, sim_id=sim_id) as client:
        env = grouped_env(client, 3, 2)
        try:
            assert env.num_envs == 3 and env.slices == [slice(0, 2), slice(2, 3)]
            obs = env.reset()
            assert obs.shape == (3, *env.observation_space.shape)
            masks = env.env_method("action_masks", indices=[2, 0])
            assert len(masks) == 2 and all(m.shape == (4,) for m in masks)
            obs, rewards, dones, infos = env.step(np.zeros(3, dtype=np.int64))
            assert obs.shape[0] == rewards.shape[0] == dones.shape[0] == len(infos) == 3
            env.step_group_async(1, np.zeros(1, dtype=np.int64))
            with pytest.raises(RuntimeError, match="already stepping"):
                env.step_group_async(1, np.zeros(1, dtype=np.int64))
            assert len(env.step_group_wait(1)[3]) == 1
            with pytest.raises(RuntimeError, match="is not stepping"):
                env.step_group_wait(0)
        finally:
            env.close()


def test_bad_groupings_are_refused_with_what_to_do(sim_server):
    endpoint, sim_id = sim_server
    with pytest.raises(ValueError, match="at least one group"):
        GroupedVecEnv([])
    with pytest.raises(ValueError, match=r"cannot split 2 environment\(s\) into 3 group\(s\)"):
        split_groups(2, 3, lambda share, offset: None)
    with SimClient(endpoint, sim_id=sim_id) as client:
        small = RemoteVecEnv(1, client=client, obstacles=0, seed=0)
        wide = RemoteVecEnv(1, client=client, obstacles=0, seed=0, observation="egocentric")
        try:
            with pytest.raises(ValueError, match="group 1 has other spaces than group 0"):
                GroupedVecEnv([small, wide])
        finally:
            small.close()
            wide.close()
    with pytest.raises(ValueError, match="only PPO, A2C, MaskablePPO"):
        overlapped_class(dict)
    assert issubclass(overlapped_class(PPO), OverlappedRollouts)
    assert overlapped_class(overlapped_class(A2C)) is overlapped_class(A2C)


def test_overlap_groups_split_only_where_every_group_reaches_every_simulator():
    assert overlap_groups(1) == 1  # one environment: only the bookkeeping overlaps
    assert overlap_groups(16) == 2
    assert overlap_groups(3, n_simulators=2) == 1  # a group of 1 cannot span two simulators
    assert overlap_groups(4, n_simulators=2) == 2
    with pytest.raises(ValueError, match=r"1 environment\(s\) cannot be spread over 2 simulator\(s\)"):
        overlap_groups(1, n_simulators=2)


def test_an_eager_env_sends_in_step_async_and_steps_like_a_remote_vec_env(sim_server):
    endpoint, sim_id = sim_server
    actions = np.random.default_rng(1).integers(0, 4, size=(30, 3))
    with SimClient(endpoint, sim_id=sim_id) as client:
        lazy, eager = (cls(3, client=client, obstacles=5, seed=3, max_steps=12) for cls in (RemoteVecEnv, EagerRemoteVecEnv))
        try:
            assert sends_on_step_async(eager) and not sends_on_step_async(lazy)
            assert np.array_equal(lazy.reset(), eager.reset())
            for row in actions:
                expected, got = lazy.step(row), eager.step(row)
                for a, b in zip(expected[:3], got[:3]):
                    assert np.array_equal(a, b)
                ends = [[(i["episode"]["r"], i["episode"]["l"]) for i in infos if "episode" in i] for infos in (expected[3], got[3])]
                assert ends[0] == ends[1]
            eager.step_async(actions[0])  # sent and never waited for: reset reads and drops it
            assert eager.reset().shape == (3, 11)
        finally:
            lazy.close()
            eager.close()
    with pytest.raises(TypeError, match="needs the sessions of a SimClient"):
        EagerRemoteVecEnv(1, client=InProcessClient(), obstacles=0)


def test_sessions_of_one_client_take_their_first_steps_at_once(sim_server):
    """Threads stepping several sessions of a fresh client declare its step Querier together (a race once)."""
    endpoint, sim_id = sim_server
    for _ in range(4):
        with SimClient(endpoint, sim_id=sim_id) as client:
            env = grouped_env(client, 4, 4)
            try:
                env.reset()
                obs, rewards, dones, infos = env.step(np.zeros(4, dtype=np.int64))
                assert obs.shape == (4, 11) and len(infos) == 4
            finally:
                env.close()


def test_covrl_train_overlaps_by_default_and_not_with_no_overlap(tmp_path, sim_server):
    from covrl.cli import build_parser
    from covrl.trainer.train import run_training

    parser = build_parser()
    assert parser.parse_args(["train", "--algo", "ppo"]).overlap is True
    assert parser.parse_args(["train", "--algo", "ppo", "--no-overlap"]).overlap is False
    endpoint, sim_id = sim_server
    result = run_training(algo="ppo", steps=64, n_envs=2, connect=endpoint, sim_id=sim_id, seed=0, out=tmp_path / "run",
                          overrides=["n_steps=32", "batch_size=64", "n_epochs=1"], verbose=0)  # fmt: skip
    assert result.num_timesteps == 64 and result.model_path.is_file()
