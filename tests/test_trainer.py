"""The trainer's environments, hyperparameters, callbacks and checkpoints, in process.

Environments talk to real simulator processes over real Zenoh on loopback (conftest fixtures).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gymnasium_check_env
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.callbacks import BaseCallback

from covrl.agents.checkpoints import load_policy, read_settings, save_checkpoint
from covrl.evaluation.paper import steps_label
from covrl.protocol.client import SimClient
from covrl.trainer import RemoteCoverageEnv, RemoteVecEnv
from covrl.trainer.callbacks import CoverageStatsCallback, MilestoneCheckpointCallback, paper_milestones
from covrl.trainer.remote_env import info_at, infos_at
from covrl.trainer.hyperparams import HyperparamError, default_hyperparams, parse_value, resolve_hyperparams
from covrl.sim_server.in_process import InProcessClient
from covrl.trainer.train import layout_seed, resume_command, resumed_seed, run_flags
from covrl.trainer.vec_env import split_envs


# --- RemoteCoverageEnv -------------------------------------------------------------------


def test_remote_env_passes_gymnasium_and_sb3_env_checkers(sim_server):
    endpoint, sim_id = sim_server
    env = RemoteCoverageEnv(connect=endpoint, sim_id=sim_id, obstacles=5, seed=0)
    try:
        assert env.observation_space.shape == (11,) and env.observation_space.dtype == np.float32
        assert env.action_space.n == 4
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "no spec" and similar advice, not failures
            gymnasium_check_env(env, skip_render_check=True)
            sb3_check_env(env, warn=False)
    finally:
        env.close()


def test_remote_env_reset_seed_reproduces_the_layout_and_info(sim_server):
    endpoint, sim_id = sim_server
    with RemoteCoverageEnv(connect=endpoint, sim_id=sim_id, obstacles=5) as env:
        obs_a, info_a = env.reset(seed=7)
        obs_b, info_b = env.reset(seed=7)
        _, info_c = env.reset(seed=8)
        assert np.array_equal(obs_a, obs_b)
        assert info_a["scenario"] == info_b["scenario"]
        assert info_a["scenario"] != info_c["scenario"]
        assert len(info_a["scenario"]["obstacles"]) == 5
        assert info_a["covered"] >= 1 and info_a["collided"] == np.False_  # NumPy info values
        assert tuple(info_a["position"]) == tuple(info_a["scenario"]["start"])
        _, _, _, _, step_info = env.step(0)
        assert {"position", "covered", "collided", "coverable", "scenario"} <= set(step_info)


def test_scenarios_give_the_layouts_and_the_grid_size(sim_server):
    endpoint, sim_id = sim_server
    scenarios = [
        {"width": 5, "height": 4, "start": [0, 0], "obstacles": [[2, 2]]},
        {"width": 5, "height": 4, "start": [4, 3], "obstacles": [[0, 0], [1, 1]]},
    ]
    with RemoteCoverageEnv(connect=endpoint, sim_id=sim_id, scenarios=scenarios) as env:
        layouts = [env.reset()[1]["scenario"] for _ in range(3)]
    assert layouts == [scenarios[0], scenarios[1], scenarios[0]]
    vec = RemoteVecEnv(n_envs=2, connect=endpoint, sim_id=sim_id, scenarios=scenarios)
    try:
        vec.reset()
        assert [info["scenario"] for info in vec.reset_infos] == scenarios
    finally:
        vec.close()


# --- RemoteVecEnv ------------------------------------------------------------------------


def test_vec_env_autoreset_matches_a_single_env_stepped_alike(sim_server):
    """Same seed, same actions: the autoresetting vector env must reproduce the gymnasium env,
    with the ended episode's last observation in ``terminal_observation``."""
    endpoint, sim_id = sim_server
    settings = dict(obstacles=5, seed=1234, max_steps=12)
    single = RemoteCoverageEnv(connect=endpoint, sim_id=sim_id, **settings)
    vec = RemoteVecEnv(n_envs=1, connect=endpoint, sim_id=sim_id, **settings)
    rng = np.random.default_rng(0)
    ends = {"terminated": 0, "truncated": 0}
    try:
        obs, info = single.reset()
        vec_obs = vec.reset()
        assert np.array_equal(vec_obs[0], obs)
        assert vec.reset_infos[0]["scenario"] == info["scenario"]
        length, ret = 0, 0.0
        for _ in range(150):
            action = int(rng.integers(4))
            obs, reward, terminated, truncated, info = single.step(action)
            vec_obs, vec_rewards, vec_dones, vec_infos = vec.step(np.array([action]))
            length, ret = length + 1, ret + reward
            assert vec_rewards[0] == pytest.approx(reward)
            assert vec_dones[0] == (terminated or truncated)
            vec_info = vec_infos[0]
            if not (terminated or truncated):
                assert np.array_equal(vec_obs[0], obs)
                assert vec_info["TimeLimit.truncated"] is False and "terminal_observation" not in vec_info
                continue
            ends["terminated" if terminated else "truncated"] += 1
            assert np.array_equal(vec_info["terminal_observation"], obs)
            assert vec_info["TimeLimit.truncated"] == (truncated and not terminated)
            assert vec_info["episode"]["l"] == length
            assert vec_info["episode"]["r"] == pytest.approx(ret, abs=1e-4)
            assert vec_info["is_success"] == info["is_success"]
            assert vec_info["covered"] == info["covered"] and vec_info["collided"] == info["collided"]
            assert vec_info["scenario"] == info["scenario"]
            obs, info = single.reset()  # the vector env reset itself: same next layout
            assert np.array_equal(vec_obs[0], obs)
            assert vec.reset_infos[0]["scenario"] == info["scenario"]
            length, ret = 0, 0.0
    finally:
        single.close()
        vec.close()
    assert ends["terminated"] > 0 and ends["truncated"] > 0, ends


def test_vec_env_spreads_environments_over_two_simulators(start_sim_server):
    sims = [start_sim_server(), start_sim_server()]
    clients = [SimClient(sim.endpoint, sim_id=sim.sim_id) for sim in sims]
    try:
        vec = RemoteVecEnv(clients=clients, n_envs=5, obstacles=0, max_steps=10, seed=3)
        try:
            shares = [[s["num_envs"] for s in client.status()["sessions"]] for client in clients]
            assert shares == [[3], [2]]
            assert vec.reset().shape == (5, 11)
            for step in range(1, 11):
                obs, rewards, dones, infos = vec.step(np.full(5, step % 4))
                assert obs.shape == (5, 11) and rewards.shape == (5,)
            # 10 steps cannot cover a 9x9 grid: every episode is truncated by max_steps at once.
            assert dones.all()
            for info in infos:
                assert info["TimeLimit.truncated"] is True
                assert info["episode"]["l"] == 10 and info["is_success"] is False
                assert info["terminal_observation"].shape == (11,)
        finally:
            vec.close()
        assert all(client.status()["sessions"] == [] for client in clients)
    finally:
        for client in clients:
            client.close()


def test_split_envs():
    assert split_envs(5, 2) == [3, 2]
    assert split_envs(8, 3) == [3, 3, 2]
    with pytest.raises(ValueError, match="at least the number of simulators"):
        split_envs(1, 2)


# --- hyperparameters ---------------------------------------------------------------------


def test_defaults_are_the_papers_tables():
    ppo, a2c = default_hyperparams("ppo"), default_hyperparams("a2c")
    assert ppo["vf_coef"] == 0.05 and ppo["n_steps"] == 2048 and ppo["batch_size"] == 64
    assert ppo["normalize_advantage"] is False and ppo["gae_lambda"] == 0.95 and ppo["learning_rate"] == 3e-4
    assert a2c["n_steps"] == 5 and a2c["learning_rate"] == 7e-4 and a2c["gae_lambda"] == 1.0
    for params in (ppo, a2c):
        assert params["policy_kwargs"]["net_arch"] == {"pi": [64, 64], "vf": [64, 64]}
        assert params["ent_coef"] == 0.001 and params["max_grad_norm"] == 0.5


def test_config_file_then_set_flags_override_the_defaults(tmp_path):
    config = tmp_path / "ppo.yaml"
    config.write_text("n_steps: 256\nent_coef: 0.01\n")
    params = resolve_hyperparams("ppo", config, ["ent_coef=0.02", "learning_rate=1e-3", "n_epochs=4.0"])
    assert params["n_steps"] == 256 and params["ent_coef"] == 0.02
    assert params["learning_rate"] == 1e-3 and isinstance(params["learning_rate"], float)
    assert params["n_epochs"] == 4 and isinstance(params["n_epochs"], int)
    assert params["vf_coef"] == 0.05  # untouched default
    assert parse_value("[32, 32]") == [32, 32] and parse_value("false") is False


@pytest.mark.parametrize(
    "algo, overrides, message",
    [
        ("ppo", ["n_step=64"], "'n_step'.*did you mean 'n_steps'"),
        ("a2c", ["batch_size=64"], "'batch_size' for a2c"),
        ("ppo", ["n_steps=lots"], "'n_steps' for ppo must be an integer"),
        ("ppo", ["normalize_advantage=1"], "'normalize_advantage'"),
        ("ppo", ["n_steps"], "key=value"),
    ],
)
def test_bad_overrides_name_the_key(algo, overrides, message):
    with pytest.raises(HyperparamError, match=message):
        resolve_hyperparams(algo, None, overrides)


def test_lin_schedule_decays_the_learning_rate_and_clip_range_over_the_run():
    from covrl.trainer.hyperparams import LinearSchedule, model_kwargs

    params = resolve_hyperparams("ppo", None, ["learning_rate=lin_1e-3", "clip_range=lin_0.3"])
    assert params["learning_rate"] == "lin_1e-3"  # the settings stay JSON
    env = RemoteVecEnv(2, client=InProcessClient(), obstacles=0, seed=1)
    try:
        kwargs = model_kwargs({**params, "n_steps": 32, "batch_size": 32, "n_epochs": 1})
        assert isinstance(kwargs["learning_rate"], LinearSchedule)
        model = PPO("MlpPolicy", env, seed=1, device="cpu", verbose=0, **kwargs)
        rates = []  # the rate each update ran with, read before the next rollout

        class Rates(BaseCallback):
            def _on_rollout_start(self) -> None:
                rates.append(self.model.policy.optimizer.param_groups[0]["lr"])

            def _on_step(self) -> bool:
                return True

        model.learn(256, callback=Rates())  # four rollouts of 64 steps, an update after each
    finally:
        env.close()
    assert rates[1:] == pytest.approx([7.5e-4, 5e-4, 2.5e-4])  # after 64, 128, 192 of the 256 steps
    assert model.policy.optimizer.param_groups[0]["lr"] == 0.0  # the last update: at the run's end
    assert model.clip_range(0.5) == pytest.approx(0.15) and model.lr_schedule(1.0) == pytest.approx(1e-3)


@pytest.mark.parametrize("value", ["lin_", "lin_fast", "lin_-1e-3", "lin_0", "lin_inf"])
def test_a_bad_lin_schedule_names_the_key_and_the_notation(value):
    with pytest.raises(HyperparamError, match=f"'learning_rate'.*{value}.*lin_<positive number>"):
        resolve_hyperparams("ppo", None, [f"learning_rate={value}"])
    with pytest.raises(HyperparamError, match="'ent_coef' for ppo must be a number"):
        resolve_hyperparams("ppo", None, ["ent_coef=lin_0.01"])  # only learning_rate and clip_range are schedules


def test_bad_config_file_key_is_named(tmp_path):
    config = tmp_path / "bad.yaml"
    config.write_text("gama: 0.9\n")
    with pytest.raises(HyperparamError, match="'gama'.*did you mean 'gamma'"):
        resolve_hyperparams("a2c", config)


# --- callbacks ---------------------------------------------------------------------------


def _drive(callback, counts):
    """Feed a callback the step counts an SB3 model would reach, without a model."""
    model = SimpleNamespace(num_timesteps=counts[0])
    callback.model = model
    callback.on_training_start({}, {})
    for count in counts[1:]:
        model.num_timesteps = count
        callback.on_step()


def test_checkpoints_at_milestones_and_periodically():
    saved = []
    callback = MilestoneCheckpointCallback(lambda name: saved.append(name) or name, paper_milestones(0), save_every=40_000)
    _drive(callback, list(range(0, 320_001, 16_384)))  # steps arrive in chunks that miss the exact marks
    assert [n for n in saved if n.startswith("milestone")] == ["milestone_100k", "milestone_300k"]
    periodic = [n for n in saved if n.startswith("step")]
    assert periodic[0] == "step_000049152" and len(periodic) == 7  # first count past 40k, 80k, ... 280k
    assert paper_milestones(5) == [10_000_000, 20_000_000, 40_000_000] and steps_label(40_000_000) == "40M"


def test_a_milestone_and_a_periodic_checkpoint_on_the_same_step_are_saved_once():
    saved = []
    callback = MilestoneCheckpointCallback(lambda name: saved.append(name) or name, [100_000], save_every=50_000)
    _drive(callback, [0, 50_000, 100_000, 150_000])
    assert saved == ["step_000050000", "milestone_100k", "step_000150000"]


def test_resumed_training_does_not_repeat_milestones():
    saved = []
    callback = MilestoneCheckpointCallback(lambda name: saved.append(name) or name, [100_000, 300_000], save_every=None)
    _drive(callback, [150_000, 160_000, 310_000])
    assert saved == ["milestone_300k"]


def test_coverage_stats_average_finished_episodes():
    stats = CoverageStatsCallback(window=2)
    stats.model = SimpleNamespace(num_timesteps=0)
    infos = [
        [{"episode": {}, "is_success": True, "covered": 76, "coverable": 76}, {"covered": 3}],
        [{"episode": {}, "is_success": False, "covered": 38, "coverable": 76}, {"covered": 4}],
    ]
    for step_infos in infos:
        stats.update_locals({"infos": step_infos, "dones": np.array([True, False])})
        stats.on_step()
    assert stats.success_rate == 0.5 and stats.coverage_rate == 0.75 and stats.episodes == 2


# --- checkpoints -------------------------------------------------------------------------


def test_checkpoint_carries_settings_and_rebuilds_its_env(sim_server, tmp_path):
    endpoint, sim_id = sim_server
    settings = {"algo": "ppo", "env": {"obstacles": 3, "max_steps": 40, "observation": "paper"}}
    vec = RemoteVecEnv(n_envs=2, connect=endpoint, sim_id=sim_id, **settings["env"])
    try:
        model = PPO("MlpPolicy", vec, n_steps=32, batch_size=32, n_epochs=1, device="cpu")
        model.learn(64)
        path = save_checkpoint(model, tmp_path / "checkpoints" / "ckpt.zip", settings)
    finally:
        vec.close()
    assert sorted(p.name for p in path.parent.iterdir()) == ["ckpt.zip"]  # no temporary file left
    assert read_settings(path)["num_timesteps"] == 64
    loaded, stored = load_policy(path, device="cpu")
    assert stored["env"] == settings["env"] and loaded.num_timesteps == 64
    with RemoteCoverageEnv(connect=endpoint, sim_id=sim_id, **stored["env"]) as env:
        obs, info = env.reset(seed=0)
        assert len(info["scenario"]["obstacles"]) == 3
        action, _ = loaded.predict(obs, deterministic=True)
        assert env.action_space.contains(int(action))


def test_a_resumed_run_keeps_its_seed_also_from_an_older_checkpoint():
    assert resumed_seed({"seed": 1, "env": {"seed": 1}}, None) == 1
    assert resumed_seed({"seed": None, "env": {"seed": 0}}, None) == 0  # written before the top-level seed was kept
    assert resumed_seed({"seed": None, "env": {"seed": None}}, None) is None  # a run with random seeds stays so
    assert resumed_seed({"seed": 1, "env": {"seed": 1}}, 7) == 7  # --seed on the resume wins


def test_a_resumed_run_draws_new_layouts_and_the_same_ones_from_the_same_checkpoint():
    assert layout_seed(3, 0) == 3  # a run that starts uses its own seed
    later = layout_seed(3, 1536)
    assert later != 3 and later == layout_seed(3, 1536)  # not the start's sequence again; reproducible
    assert len({layout_seed(3, steps) for steps in (1536, 3072, 40_000_000)} | {layout_seed(4, 1536)}) == 4
    assert 0 <= later < 2**31
    assert layout_seed(None, 1536) is None  # random layouts stay random
    layouts = []
    for seed in (3, later, later):
        env = RemoteVecEnv(2, client=InProcessClient(), obstacles=5, seed=seed)
        try:
            env.reset()
            layouts.append([scenario["obstacles"] for scenario in env.scenarios])
        finally:
            env.close()
    assert layouts[1] != layouts[0] and layouts[1] == layouts[2]


def test_infos_at_gives_every_rows_info_at():
    session = InProcessClient().create(num_envs=6, obstacles=5, seed=1)
    session.reset(seed=1)
    for t in range(40):
        info = session.step(np.random.default_rng(t).integers(0, 4, 6))["info"]
        rows = infos_at(info, 6)
        for i, row in enumerate(rows):
            expected = info_at(info, i)
            assert row.keys() == expected.keys()
            for key, value in expected.items():
                assert type(row[key]) is type(value), (t, key)
                assert np.array_equal(row[key], value) and np.asarray(row[key]).dtype == np.asarray(value).dtype, (t, key)
        rows[0]["position"][0] = -7  # a row is the caller's own: the reply and the other rows keep theirs
        assert info["position"][0, 0] != -7 and rows[1]["position"][0] != -7


def test_training_without_distribution_checks_learns_the_same_parameters():
    import torch

    from covrl.agents.torch_settings import configure_torch

    def trained(validate: bool) -> tuple[list[np.ndarray], list[np.ndarray]]:
        torch.distributions.Distribution.set_default_validate_args(validate)
        env = RemoteVecEnv(2, client=InProcessClient(), obstacles=5, seed=4)
        try:
            model = PPO("MlpPolicy", env, seed=4, device="cpu", n_steps=64, batch_size=32, n_epochs=2, verbose=0)
            initial = [p.detach().numpy().copy() for p in model.policy.parameters()]
            model.learn(256)
        finally:
            env.close()
        return initial, [p.detach().numpy().copy() for p in model.policy.parameters()]

    threads, validate = torch.get_num_threads(), torch.distributions.Distribution._validate_args
    try:
        configure_torch()
        assert torch.distributions.Distribution._validate_args is False and torch.get_num_threads() == 1
        initial, checked = trained(True)
        unchecked = trained(False)[1]
    finally:
        torch.set_num_threads(threads)
        torch.distributions.Distribution.set_default_validate_args(validate)
    assert not all(np.array_equal(a, b) for a, b in zip(initial, checked))  # training moved them
    assert all(np.array_equal(a, b) for a, b in zip(checked, unchecked))


def test_the_resume_command_keeps_how_the_run_went_on():
    assert run_flags() == []  # the defaults say nothing
    flags = run_flags(reconnect=True, lookahead=True, overlap=False, compile_update=False, eval_scenarios="s.jsonl", eval_every=1000)
    assert flags == ["--reconnect", "--lookahead", "--no-compile", "--eval-scenarios", "s.jsonl", "--eval-every", "1000"]
    assert run_flags(overlap=False, compile_update=True) == ["--no-overlap", "--compile"]
    assert run_flags(lookahead=False, overlap=False) == ["--no-lookahead", "--no-overlap"]
    command = resume_command(Path("run/step_1.zip"), 4096, 1, None, [], False, None, "auto", 500, flags)
    assert command == ("covrl train --resume run/step_1.zip --steps 4096 --n-envs 1 --save-every 500 --reconnect --lookahead "
                       "--no-compile --eval-scenarios s.jsonl --eval-every 1000")  # fmt: skip
