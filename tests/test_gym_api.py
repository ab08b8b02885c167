"""The Gymnasium face of the environment: registered ids, the batched vector env and its
autoreset, rendering, NumPy infos and the finaliser, all against real simulator processes."""

from __future__ import annotations

import gc
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

from covrl import trainer
from covrl.protocol.client import SimClient
from covrl.trainer.gym_vector import CoverageVectorEnv
from covrl.trainer.registration import ENV_ID
from covrl.trainer.remote_env import RemoteCoverageEnv

REPO_ROOT = Path(__file__).resolve().parent.parent


def session_count(client: SimClient) -> int:
    """Sessions the simulator holds right now (its ``status``)."""
    return len(client.status()["sessions"])


def assert_numpy_info(info: dict) -> None:
    """Every info value but the layout is a NumPy scalar or array (what TorchRL's info reader needs)."""
    for key, value in info.items():
        if key != "scenario":
            assert isinstance(value, (np.ndarray, np.generic)), (key, type(value))


def test_the_id_is_registered_with_both_entry_points():
    assert trainer.ENV_ID == ENV_ID
    spec = gym.spec(ENV_ID)
    assert spec.entry_point == "covrl.trainer.memory:make_coverage_env"  # RemoteCoverageEnv, in a RobotMemoryEnv for egocentric and local
    assert spec.vector_entry_point == "covrl.trainer.gym_vector:CoverageVectorEnv"


def test_gym_make_passes_gymnasium_env_checker_with_both_render_modes(sim_server):
    endpoint, sim_id = sim_server
    env = gym.make(ENV_ID, connect=endpoint, sim_id=sim_id, obstacles=3, seed=0, render_mode="rgb_array")
    try:
        assert isinstance(env.unwrapped, RemoteCoverageEnv)
        assert env.unwrapped.settings["obstacles"] == 3
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the checker's warnings are failures here
            check_env(env.unwrapped)  # the spec lets it render in "ansi" too, through a second env
    finally:
        env.close()


def test_defaults_are_covrl_trains_and_no_endpoint_starts_a_local_simulator():
    env = gym.make(ENV_ID)
    local = env.unwrapped.local_simulator
    try:
        assert local is not None and local.process.poll() is None
        settings = env.unwrapped.settings
        assert settings["obstacles"] == 0 and settings["observation"] == "paper" and settings["max_steps"] == 500
        _, info = env.reset(seed=0)
        assert info["scenario"]["obstacles"] == [] and (info["scenario"]["width"], info["scenario"]["height"]) == (9, 9)
    finally:
        env.close()
    assert local.process.poll() is not None, "close() must stop the simulator the env started"


def test_infos_are_numpy_values(sim_server):
    endpoint, sim_id = sim_server
    with RemoteCoverageEnv(connect=endpoint, sim_id=sim_id, obstacles=5, seed=1, max_steps=5) as env:
        _, info = env.reset()
        assert_numpy_info(info)
        assert info["position"].dtype == np.int32 and info["coverable"].dtype == np.int32
        for _ in range(5):
            _, _, terminated, truncated, info = env.step(int(np.flatnonzero(env.action_masks())[0]))
            assert_numpy_info(info)
            if terminated or truncated:
                break
        assert isinstance(info["is_success"], np.bool_) and isinstance(info["collided"], np.bool_)


def test_render_draws_the_grid_as_an_image_and_as_text(sim_server):
    endpoint, sim_id = sim_server
    scenario = {"width": 5, "height": 4, "start": [0, 0], "obstacles": [[2, 2]]}
    with RemoteCoverageEnv(connect=endpoint, sim_id=sim_id, scenarios=[scenario], render_mode="rgb_array") as env:
        with pytest.raises(gym.error.ResetNeeded):
            env.render()
        env.reset()
        first = env.render()
        env.step(0)  # east
        second = env.render()
    assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3 and first.shape == second.shape
    assert not np.array_equal(first, second)  # the robot moved and covered cells
    with RemoteCoverageEnv(connect=endpoint, sim_id=sim_id, scenarios=[scenario], render_mode="ansi") as env:
        env.reset()
        env.step(2)  # north, to (0, 1): covers x 0..1, y 0..2
        text = env.render()
    assert text.splitlines() == [".....", "++#..", "R+...", "S+...", "step 1 | covered 6/19"]
    with pytest.raises(ValueError, match="render_mode 'human' is not supported"):
        RemoteCoverageEnv(connect=endpoint, sim_id=sim_id, render_mode="human")


def test_render_frames_feed_gymnasium_video_wrappers(sim_server, tmp_path):
    """RenderCollection keeps the frames in memory; RecordVideo encodes them (with moviepy, of the test extra)."""
    endpoint, sim_id = sim_server
    env = gym.wrappers.RenderCollection(gym.make(ENV_ID, connect=endpoint, sim_id=sim_id, max_steps=3, render_mode="rgb_array"))
    try:
        env.reset(seed=0)
        for action in (0, 2, 1):
            env.step(action)
        frames = env.render()
    finally:
        env.close()
    assert len(frames) == 4 and all(frame.dtype == np.uint8 for frame in frames)
    videos = tmp_path / "videos"
    video = gym.wrappers.RecordVideo(gym.make(ENV_ID, connect=endpoint, sim_id=sim_id, max_steps=3, render_mode="rgb_array"), str(videos))
    try:
        video.reset(seed=0)
        for action in (0, 2, 1):
            video.step(action)
    finally:
        video.close()
    (clip,) = videos.glob("*.mp4")
    assert clip.stat().st_size > 1000  # an encoded clip of the episode's four frames


def test_make_vec_is_one_batched_session_with_same_step_autoreset(sim_server):
    endpoint, sim_id = sim_server
    with SimClient(endpoint, sim_id=sim_id) as watcher:
        env = gym.make_vec(ENV_ID, num_envs=4, connect=endpoint, sim_id=sim_id, obstacles=5, seed=3, max_steps=8)
        try:
            assert isinstance(env, CoverageVectorEnv)
            assert env.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
            assert [s["num_envs"] for s in watcher.status()["sessions"]] == [4]
            obs, info = env.reset(seed=3)
            assert obs.shape == (4, 11) and obs in env.observation_space
            assert info["position"].shape == (4, 2) and info["_position"].all()
            assert len(info["scenario"]) == 4 and all(len(s["obstacles"]) == 5 for s in info["scenario"])
            rng = np.random.default_rng(0)
            ended = 0
            for _ in range(24):
                obs, rewards, terminated, truncated, info = env.step(rng.integers(4, size=4))
                assert rewards.dtype == np.float64 and terminated.dtype == bool and obs.shape == (4, 11)
                assert set(info) >= {"position", "_position", "covered", "collided", "action_mask"}
                done = terminated | truncated
                if not done.any():
                    assert "final_obs" not in info
                    continue
                ended += int(done.sum())
                assert np.array_equal(info["_final_obs"], done) and np.array_equal(info["_final_info"], done)
                final = info["final_info"]
                for g in np.flatnonzero(done):
                    assert info["final_obs"][g] in env.single_observation_space
                    assert final["length"][g] >= 1 and final["_is_success"][g]
                    assert final["scenario"][g] is not None and info["scenario"][g] is not None
                    assert final["collided"][g] == terminated[g] or final["is_success"][g]
                for g in np.flatnonzero(~done):
                    assert info["final_obs"][g] is None and not final["_length"][g]
            assert ended > 0
        finally:
            env.close()
        assert watcher.status()["sessions"] == []


def test_vector_env_matches_a_single_env_stepped_alike(sim_server):
    """Same seed, same actions: the batched env's SAME_STEP autoreset must reproduce a single env
    that is reset by hand, with the ended episode's last observation and info in final_obs/final_info."""
    endpoint, sim_id = sim_server
    settings = dict(connect=endpoint, sim_id=sim_id, obstacles=5, seed=1234, max_steps=12)
    single = RemoteCoverageEnv(**settings)
    vec = CoverageVectorEnv(1, **settings)
    rng = np.random.default_rng(0)
    ends = {"terminated": 0, "truncated": 0}
    try:
        obs, info = single.reset()
        vec_obs, vec_info = vec.reset()
        assert np.array_equal(vec_obs[0], obs) and vec_info["scenario"][0] == info["scenario"]
        length = 0
        for _ in range(150):
            action = int(rng.integers(4))
            obs, reward, terminated, truncated, info = single.step(action)
            vec_obs, rewards, vec_terminated, vec_truncated, vec_info = vec.step(np.array([action]))
            length += 1
            assert rewards[0] == pytest.approx(reward)
            assert (vec_terminated[0], vec_truncated[0]) == (terminated, truncated)
            if not (terminated or truncated):
                assert np.array_equal(vec_obs[0], obs)
                assert np.array_equal(vec_info["position"][0], info["position"])
                continue
            ends["terminated" if terminated else "truncated"] += 1
            final = vec_info["final_info"]
            assert np.array_equal(vec_info["final_obs"][0], obs)
            assert final["is_success"][0] == info["is_success"] and final["covered"][0] == info["covered"]
            assert final["length"][0] == length and final["scenario"][0] == info["scenario"]
            obs, info = single.reset()  # the vector env reset itself: the same next layout
            assert np.array_equal(vec_obs[0], obs) and vec_info["scenario"][0] == info["scenario"]
            length = 0
    finally:
        single.close()
        vec.close()
    assert ends["terminated"] > 0 and ends["truncated"] > 0, ends


def test_vector_env_splits_over_two_simulators(start_sim_server):
    sims = [start_sim_server(), start_sim_server()]
    clients = [SimClient(sim.endpoint, sim_id=sim.sim_id) for sim in sims]
    try:
        env = CoverageVectorEnv(5, clients=clients, max_steps=4, seed=0)
        try:
            assert [[s["num_envs"] for s in c.status()["sessions"]] for c in clients] == [[3], [2]]
            obs, _ = env.reset()
            assert obs.shape == (5, 11)
            for _ in range(4):
                _, _, terminated, truncated, info = env.step(np.zeros(5, dtype=np.int64))
            assert truncated.all() and not terminated.any()  # 4 steps east cannot cover the grid
            assert info["_final_obs"].all() and (info["final_info"]["length"] == 4).all()
        finally:
            env.close()
        assert all(session_count(c) == 0 for c in clients)
    finally:
        for client in clients:
            client.close()


def test_an_env_collected_without_close_frees_its_session(sim_server):
    endpoint, sim_id = sim_server
    with SimClient(endpoint, sim_id=sim_id) as watcher:
        env = RemoteCoverageEnv(connect=endpoint, sim_id=sim_id)  # its own client
        shared = RemoteCoverageEnv(client=watcher)  # a client it must leave open
        vec = gym.make_vec(ENV_ID, num_envs=3, connect=endpoint, sim_id=sim_id)
        env.reset()
        assert session_count(watcher) == 3
        del env, shared, vec
        gc.collect()
        assert session_count(watcher) == 0  # and the watcher (the shared client) still answers


def test_a_script_that_never_closes_its_envs_still_exits_and_stops_its_simulator(tmp_path):
    """An open Zenoh session keeps a non-daemon thread: unreleased envs used to hang the interpreter's exit."""
    script = tmp_path / "forget.py"
    script.write_text(
        "import gymnasium as gym\nfrom covrl import trainer\n"
        "single = gym.make(trainer.ENV_ID)\n"
        "vec = gym.make_vec(trainer.ENV_ID, num_envs=2)\n"
        "single.reset(); vec.reset()\n"
        "print(single.unwrapped.local_simulator.process.pid, vec.local_simulator.process.pid, flush=True)\n"
    )
    done = subprocess.run([sys.executable, str(script)], cwd=REPO_ROOT, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr
    for pid in map(int, done.stdout.split()):
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text()


def test_vector_env_answers_the_calls_libraries_make(sim_server):
    endpoint, sim_id = sim_server
    scenario = {"width": 5, "height": 4, "start": [0, 0], "obstacles": [[1, 0]]}
    with CoverageVectorEnv(2, connect=endpoint, sim_id=sim_id, scenarios=[scenario]) as env:
        env.reset()
        assert env.call("render") == (None, None)  # what skrl calls after every step
        assert [mask.tolist() for mask in env.call("action_masks")] == [[False, True, True, True]] * 2  # east is the obstacle
        assert env.action_masks().shape == (2, 4)
        assert env.get_attr("render_mode") == (None, None)
        assert env.get_attr("observation_space")[0] == env.single_observation_space
        with pytest.raises(AttributeError, match="no Python attribute 'seed'"):
            env.get_attr("seed")
        with pytest.raises(AttributeError, match="cannot set"):
            env.set_attr("render_mode", ["rgb_array"] * 2)
    with pytest.raises(ValueError, match="batched vector env does not render"):
        gym.make_vec(ENV_ID, num_envs=2, connect=endpoint, sim_id=sim_id, render_mode="rgb_array")
