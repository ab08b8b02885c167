"""Lookahead replies (PROTOCOL.md 4.7): the world's predictions, the client that answers from
them, and training through it, against plain steps on the same seeds."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from covrl.protocol.client import SimClient
from covrl.protocol.errors import ProtocolError
from covrl.protocol.lookahead import LookaheadSession, create_lookahead_session
from covrl.sim_server.in_process import InProcessClient
from covrl.sim_server.settings import WorldSettings
from covrl.sim_server.world import CoverageWorld
from covrl.trainer.vec_env import RemoteVecEnv
from test_overlap import BufferRecorder

ENV = {"num_envs": 5, "obstacles": 6, "seed": 3, "max_steps": 30}


def world(**settings) -> CoverageWorld:
    w = CoverageWorld(WorldSettings.from_dict({**ENV, **settings}))
    w.reset(seed=ENV["seed"])
    return w


def assert_same_replies(a: dict, b: dict, where: str) -> None:
    for key in ("obs", "reward", "terminated", "truncated"):
        assert np.array_equal(a[key], b[key]), f"{where}: {key}"
    assert a["info"].keys() == b["info"].keys()
    for key in a["info"]:
        assert np.array_equal(a["info"][key], b["info"][key]), f"{where}: info {key}"


@pytest.mark.parametrize("observation", ["paper", "egocentric"])
def test_the_world_predicts_every_step_and_is_left_as_it_was(observation):
    predicting, plain = world(observation=observation, lookahead=True), world(observation=observation)
    ahead = predicting.lookahead()
    rng = np.random.default_rng(0)
    ends = 0
    for t in range(400):
        actions = rng.integers(0, 4, ENV["num_envs"])
        reply, expected = predicting.step(actions), plain.step(actions)
        assert_same_replies(reply, expected, f"step {t}")  # asking for lookaheads changed nothing
        for name in CoverageWorld._STEP_STATE + ("coverable", "_free_padded"):  # the step committed from its branches
            assert np.array_equal(getattr(predicting, name), getattr(plain, name)), f"step {t}: {name}"
        assert (reply["final"] is None) == (expected["final"] is None), f"step {t}: final"
        if reply["final"] is not None:
            for key in ("index", "obs"):
                assert np.array_equal(reply["final"][key], expected["final"][key]), f"step {t}: final {key}"
            for key, value in expected["final"]["info"].items():
                assert np.array_equal(reply["final"]["info"][key], value), f"step {t}: final info {key}"
        assert np.array_equal(predicting.frame("step")["grid"], plain.frame("step")["grid"])
        chosen = (actions, np.arange(ENV["num_envs"]))
        last_obs = reply["obs"].copy()
        if reply["final"] is not None:
            last_obs[reply["final"]["index"]] = reply["final"]["obs"]
            ends += len(reply["final"]["index"])
        assert np.array_equal(ahead["obs"][chosen], last_obs), f"step {t}: obs"
        for key in ("reward", "terminated", "truncated"):
            assert np.array_equal(ahead[key][chosen], reply[key]), f"step {t}: {key}"
        going_on = ~(reply["terminated"] | reply["truncated"])
        for key, value in reply["info"].items():
            assert np.array_equal(ahead["info"][key][chosen][going_on], value[going_on]), f"step {t}: info {key}"
        ahead = reply["lookahead"]
    assert ends > 20 and predicting.total_steps == plain.total_steps


def test_lookahead_settings_are_checked():
    with pytest.raises(ProtocolError, match="lookahead needs autoreset true") as caught:
        WorldSettings.from_dict({"lookahead": True, "autoreset": False})
    assert caught.value.code == "invalid_settings"
    with pytest.raises(ProtocolError, match="lookahead must be true or false"):
        WorldSettings.from_dict({"lookahead": 1})
    assert "lookahead" not in world().step(np.zeros(ENV["num_envs"], np.int64))


def test_a_lookahead_session_answers_like_the_simulator(sim_server):
    endpoint, sim_id = sim_server
    with SimClient(endpoint, sim_id=sim_id) as client:
        assert "lookahead" in client.hello["capabilities"]
        ahead = create_lookahead_session(client, **ENV)
        plain = client.create(**ENV)
        assert_same_replies({**ahead.reset(seed=3), "reward": 0, "terminated": 0, "truncated": 0},
                            {**plain.reset(seed=3), "reward": 0, "terminated": 0, "truncated": 0}, "reset")
        rng = np.random.default_rng(1)
        for t in range(600):
            actions = rng.integers(0, 4, ENV["num_envs"])
            a, b = ahead.step(actions), plain.step(actions)
            assert_same_replies(a, b, f"step {t}")
            assert (a["final"] is None) == (b["final"] is None)
            if b["final"] is not None:
                assert np.array_equal(a["final"]["obs"], b["final"]["obs"])
        # Both ways of stepping happened: answered ahead, and waited for at episode ends.
        assert ahead.answered_ahead > 100 and ahead.waited > 20
        # A bad action is the simulator's to name, not an IndexError; the session goes on.
        with pytest.raises(ProtocolError, match="outside the space") as caught:
            ahead.step(np.array([0, 9, 0, 0, 0]))
        assert caught.value.code == "invalid_action"
        assert_same_replies(ahead.step(np.zeros(5, np.int64)), plain.step(np.zeros(5, np.int64)), "after the error")
        ahead.close()
        with pytest.raises(ValueError, match="created without the lookahead setting"):
            LookaheadSession(plain)


def test_lookahead_needs_the_capability():
    with pytest.raises(ValueError, match="does not list the 'lookahead' capability"):
        create_lookahead_session(InProcessClient(), **ENV)


def test_ppo_through_lookahead_fills_the_same_buffers(sim_server):
    endpoint, sim_id = sim_server
    runs = []
    with SimClient(endpoint, sim_id=sim_id) as client:
        for lookahead in (False, True):
            env = RemoteVecEnv(2, client=client, obstacles=5, seed=7, max_steps=20, lookahead=lookahead)
            try:
                model = PPO("MlpPolicy", env, seed=0, device="cpu", n_steps=64, batch_size=64, n_epochs=1)
                recorder = BufferRecorder()
                model.learn(total_timesteps=2 * 64 * 2, callback=recorder)
                runs.append((recorder.rollouts, [p.detach().clone() for p in model.policy.parameters()], env))
            finally:
                env.close()
    (plain, plain_params, _), (ahead, ahead_params, env) = runs
    assert sum(r["episode_starts"].sum() for r in plain) > 2  # episodes ended inside the rollouts
    for a, b in zip(plain, ahead):
        for name in a:
            assert np.array_equal(a[name], b[name]), name
    assert all(torch.equal(p, q) for p, q in zip(plain_params, ahead_params))
    assert env.sessions == [] and isinstance(env.settings, dict)


def test_covrl_train_lookahead_steps_through_lookahead_sessions(tmp_path, sim_server, monkeypatch):
    from covrl.cli import build_parser
    from covrl.trainer import train as train_module

    parser = build_parser()
    assert parser.parse_args(["train", "--algo", "a2c"]).lookahead is None  # decided by the run (default_lookahead)
    assert parser.parse_args(["train", "--algo", "a2c", "--lookahead"]).lookahead is True
    assert parser.parse_args(["train", "--algo", "a2c", "--no-lookahead"]).lookahead is False
    endpoint, sim_id = sim_server
    sessions, ways = [], []
    real_open = train_module.open_simulators

    def open_and_keep_sessions(*args, **kwargs):
        sims = real_open(*args, **kwargs)
        ways.append(sims.lookahead)
        if hasattr(sims.env, "venv"):  # one RobotMemoryVecEnv (not the overlapped groups)
            sessions.extend(sims.env.venv.sessions)  # its RemoteVecEnv's
        return sims

    monkeypatch.setattr(train_module, "open_simulators", open_and_keep_sessions)
    result = train_module.run_training(algo="a2c", steps=64, n_envs=2, connect=endpoint, sim_id=sim_id, seed=0,
                                       out=tmp_path / "run", overrides=["n_steps=8"], verbose=0, lookahead=True)
    assert result.num_timesteps == 64 and result.model_path.is_file()
    assert len(sessions) == 1 and isinstance(sessions[0], LookaheadSession)
    assert sessions[0].answered_ahead > 0

    # Unless told, one environment steps through lookaheads and more than one does not.
    for n_envs in (1, 2):
        train_module.run_training(algo="a2c", steps=32, n_envs=n_envs, connect=endpoint, sim_id=sim_id, seed=0,
                                  out=tmp_path / f"auto-{n_envs}", overrides=["n_steps=8"], verbose=0)  # fmt: skip
    assert ways == [True, True, False]
    assert len(sessions) == 2 and isinstance(sessions[1], LookaheadSession)  # the 1-env run's; 2 envs: overlapped groups
