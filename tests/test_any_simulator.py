"""Any simulator runs every model: ``examples/minimal_sim`` (PROTOCOL.md alone: the paper's preset,
no ``action_mask``, no covrl code) runs every shipped model, ``covrl train --observation
egocentric``, ``covrl imitate`` and ``covrl eval`` with every agent, with the episodes of
covrl's own simulator on the same scenario files.

The trainer builds the egocentric observation and the action masks from the paper's
observation (:mod:`covrl.agents.memory`); the shipped models, trained on covrl's simulator-side
egocentric preset, play exactly as they did there.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import zipfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest

from conftest import REPO_ROOT, SimProcess, covrl_in_process, free_port, unique_id
from covrl.agents.batch import PolicyAgent
from covrl.agents.checkpoints import read_settings
from covrl.cli import main as covrl
from covrl.evaluation.episodes import Episode, read_trajectories
from covrl.evaluation.evaluate_cmd import load_model_agent, run_agents
from covrl.protocol.client import SimClient
from covrl.protocol.errors import ProtocolError
from covrl.rules.scenarios import random_layout, read_scenarios
from covrl.trainer.imitation import run_imitation
from covrl.trainer.train import run_training
from covrl.trainer.vec_env import RemoteVecEnv

MINIMAL_SIM = REPO_ROOT / "examples" / "minimal_sim" / "minimal_sim.py"
MODELS = sorted((REPO_ROOT / "models").glob("*.zip"))
EGOCENTRIC_MODELS = [path for path in MODELS if read_settings(path)["env"]["observation"] == "egocentric"]
TIMEOUT = 30.0


class MinimalSim:
    """``examples/minimal_sim/minimal_sim.py`` as a process on a free loopback port."""

    def __init__(self) -> None:
        self.endpoint, self.sim_id = f"tcp/127.0.0.1:{free_port()}", unique_id("minimal")
        command = [sys.executable, str(MINIMAL_SIM), "--listen", self.endpoint, "--id", self.sim_id]
        self.process = subprocess.Popen(command, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                        text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
        self.output: list[str] = []
        lines: queue.Queue[str | None] = queue.Queue()

        def drain() -> None:
            for line in self.process.stdout:
                self.output.append(line)
                lines.put(line.rstrip("\n"))
            lines.put(None)

        threading.Thread(target=drain, daemon=True).start()
        while True:
            line = lines.get(timeout=TIMEOUT)
            assert line is not None, f"minimal_sim exited before its ready line:\n{''.join(self.output)}"
            if line == f"covrl-sim {self.sim_id} ready on {self.endpoint}":
                return

    def stop(self) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        return self.process.wait(timeout=15)


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread() -> Iterator[None]:
    """Policies on one thread, as covrl train runs them: the simulators need the other core."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def sims() -> Iterator[dict[str, tuple[str, str]]]:
    """Both simulators for the whole module: ``{"covrl": (endpoint, id), "minimal": (endpoint, id)}``."""
    covrl_sim = SimProcess()
    minimal = None
    try:
        covrl_sim.wait_ready()
        minimal = MinimalSim()
        yield {"covrl": (covrl_sim.endpoint, covrl_sim.sim_id), "minimal": (minimal.endpoint, minimal.sim_id)}
    finally:
        codes = [covrl_sim.stop(), minimal.stop() if minimal is not None else 0]
    assert codes == [0, 0], f"simulators exited with {codes}; minimal_sim:\n{''.join(minimal.output)}\n{covrl_sim.log()}"


def _same_episodes(ours: list[Episode], theirs: list[Episode]) -> None:
    """The same episodes, move for move (returns to float32 precision: minimal_sim adds rewards in float32)."""
    assert len(ours) == len(theirs)
    for a, b in zip(ours, theirs):
        assert (a.scenario, a.positions, a.actions) == (b.scenario, b.positions, b.actions), a.scenario
        assert (a.success, a.collided, a.truncated, a.steps) == (b.success, b.collided, b.truncated, b.steps)
        assert (a.covered_start, a.covered, a.coverable) == (b.covered_start, b.covered, b.coverable)
        assert a.ret == pytest.approx(b.ret, abs=1e-3)


def _evaluate(agent_of: Any, scenarios: list, sim: tuple[str, str], num_envs: int = 4) -> list[Episode]:
    (evaluation,) = run_agents([agent_of()], scenarios, connect=[sim[0]], sim_id=sim[1], num_envs=num_envs)
    return evaluation.episodes


@pytest.mark.parametrize("path", MODELS, ids=[p.stem for p in MODELS])
def test_each_shipped_model_plays_the_same_episodes_on_the_minimal_simulator_as_on_covrls(sims, path):
    # 7 scenarios over 3 environments: autoresets, and environments retired once all are dealt.
    scenarios = read_scenarios(REPO_ROOT / "scenarios" / "obstacles10-500.jsonl")[:7]
    minimal = _evaluate(lambda: load_model_agent(path, seed=0), scenarios, sims["minimal"], 3)
    covrl_sim = _evaluate(lambda: load_model_agent(path, seed=0), scenarios, sims["covrl"], 3)
    _same_episodes(minimal, covrl_sim)
    if path in EGOCENTRIC_MODELS:
        assert not any(e.collided for e in minimal) and sum(e.success for e in minimal) >= 6


class SimulatorSidePolicy(PolicyAgent):
    """A policy fed the simulator's own egocentric preset and action_mask infos (how they were evaluated before)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.observation, self._agent_side = self.policy_observation, False


@pytest.mark.parametrize("path", EGOCENTRIC_MODELS, ids=[p.stem for p in EGOCENTRIC_MODELS])
def test_shipped_egocentric_models_play_agent_side_as_they_played_on_the_simulators_preset(sims, path):
    from covrl.agents.checkpoints import load_policy

    model, settings = load_policy(path, device="cpu")
    scenarios = read_scenarios(REPO_ROOT / "scenarios" / "obstacles5-100.jsonl")[:8]
    agent_side = _evaluate(lambda: PolicyAgent(model, settings["env"], "agent-side", seed=0), scenarios, sims["covrl"], 3)
    simulator_side = _evaluate(lambda: SimulatorSidePolicy(model, settings["env"], "sim-side", seed=0), scenarios, sims["covrl"], 3)
    _same_episodes(agent_side, simulator_side)


def test_covrl_eval_with_every_agent_prints_the_same_rows_on_both_simulators(sims, tmp_path, capsys):
    scenarios = tmp_path / "four.jsonl"
    scenarios.write_text("".join((REPO_ROOT / "scenarios" / "obstacles5-100.jsonl").read_text().splitlines(True)[:4]))
    agents = ["--agent", "random", "--agent", "frontier", "--agent", "rollout"]
    for path in MODELS:
        agents += ["--model", str(path)]
    tables = {}
    for name, (endpoint, sim_id) in sims.items():
        out = tmp_path / f"{name}.jsonl"
        code = covrl(["eval", *agents, "--scenarios", str(scenarios), "--connect", endpoint, "--sim", sim_id,
                      "--num-envs", "3", "--trajectories", str(out)])  # fmt: skip
        captured = capsys.readouterr()
        assert code == 0, captured.err
        tables[name] = captured.out
    assert tables["minimal"] == tables["covrl"]
    assert all(path.name in tables["minimal"] for path in MODELS) and "rollout" in tables["minimal"]
    _same_episodes(read_trajectories(tmp_path / "minimal.jsonl"), read_trajectories(tmp_path / "covrl.jsonl"))


@pytest.fixture(scope="module")
def trained_on_minimal(sims, tmp_path_factory) -> dict[str, Path]:
    """``covrl train --observation egocentric`` and ``covrl imitate`` runs on the minimal simulator, 7 x 6 grid."""
    out = tmp_path_factory.mktemp("runs")
    endpoint, sim_id = sims["minimal"]
    trained = run_training(
        algo="maskable_ppo", observation="egocentric", obstacles=[0, 4], width=7, height=6, steps=256, n_envs=4,
        connect=endpoint, sim_id=sim_id, seed=0, out=out / "train", overrides=["n_steps=64", "batch_size=64", "n_epochs=1"],
        verbose=0,
    )  # fmt: skip
    imitated = run_imitation(steps=256, rounds=2, n_envs=4, obstacles=[0, 4], epochs=1, width=7, height=6,
                             connect=[endpoint], sim_id=sim_id, seed=0, out=out / "imitate", verbose=0)  # fmt: skip
    return {"train": trained.model_path, "imitate": imitated.model_path}


def test_train_egocentric_and_imitate_run_on_the_minimal_simulator_and_their_models_play_alike_on_both(
    sims, trained_on_minimal, tmp_path
):
    rng = np.random.default_rng(4)
    scenarios = [random_layout(rng, 7, 6, 4) for _ in range(6)]
    for name, path in trained_on_minimal.items():
        settings = read_settings(path)
        assert settings["env"]["observation"] == "egocentric" and (settings["env"]["width"], settings["env"]["height"]) == (7, 6)
        assert settings["simulators"][0]["name"] == "minimal_sim", name
        minimal = _evaluate(lambda: load_model_agent(path, seed=1), scenarios, sims["minimal"], 3)
        covrl_sim = _evaluate(lambda: load_model_agent(path, seed=1), scenarios, sims["covrl"], 3)
        _same_episodes(minimal, covrl_sim)
        assert not any(e.collided for e in minimal), name  # the masks came from the trainer's side


def test_covrl_eval_reports_a_row_it_cannot_evaluate_in_one_line_and_evaluates_the_others(
    sims, trained_on_minimal, tmp_path, capsys
):
    # A checkpoint whose observation preset no simulator here offers.
    fancy = tmp_path / "fancy.zip"
    with zipfile.ZipFile(MODELS[0]) as source, zipfile.ZipFile(fancy, "w") as target:
        for item in source.infolist():
            data = source.read(item.filename)
            if item.filename == "covrl_settings.json":
                settings = json.loads(data)
                settings["env"]["observation"] = "lidar"
                data = json.dumps(settings).encode()
            target.writestr(item, data)
    endpoint, sim_id = sims["minimal"]
    scenarios = tmp_path / "three.jsonl"
    scenarios.write_text("".join((REPO_ROOT / "scenarios" / "open-100.jsonl").read_text().splitlines(True)[:3]))
    code = covrl(["eval", "--model", str(trained_on_minimal["train"]), "--agent", "rollout", "--model", str(fancy),
                  "--scenarios", str(scenarios), "--connect", endpoint, "--sim", sim_id])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 1
    assert "rollout  " in captured.out and "100.0" in captured.out  # the row that could be evaluated
    errors = captured.err.strip().splitlines()
    assert len(errors) == 2, captured.err
    assert errors[0] == (
        f"covrl eval: {trained_on_minimal['train']}: not evaluated: the policy takes egocentric observations of shape "
        "(429,) (a 7x6 grid), this 9x9 session gives (867,); evaluate it on 7x6 scenarios"
    )
    assert errors[1] == (
        f"covrl eval: {fancy}: not evaluated: simulator {sim_id} has no observation preset 'lidar': it offers paper "
        "(invalid_settings)"
    )
    assert "Traceback" not in captured.err


def test_a_preset_the_simulator_lacks_is_named_before_any_session_is_created(sims):
    endpoint, sim_id = sims["minimal"]
    with SimClient(endpoint, sim_id=sim_id) as client:
        with pytest.raises(ProtocolError, match=rf"simulator {sim_id} has no observation preset 'egocentric': it offers paper"):
            RemoteVecEnv(2, client=client, observation="egocentric")
        assert client.status()["load"]["sessions"] == 0


def test_lookahead_on_a_simulator_without_the_capability_is_refused_before_any_session(sims, tmp_path, capfd):
    endpoint, sim_id = sims["minimal"]
    with SimClient(endpoint, sim_id=sim_id) as client:
        with pytest.raises(ValueError, match=rf"simulator {sim_id} does not list the 'lookahead' capability"):
            RemoteVecEnv(2, client=client, lookahead=True)
        assert client.status()["load"]["sessions"] == 0
    code, _, err = covrl_in_process(capfd, "train", "--algo", "ppo", "--steps", "64", "--connect", endpoint, "--sim", sim_id,
                                    "--lookahead", "--out", str(tmp_path / "run"))
    assert code == 2 and "does not list the 'lookahead' capability" in err
    # Without --lookahead, one environment trains on it the plain way (lookahead is only a default where offered).
    done = subprocess.run([sys.executable, "-m", "covrl", "train", "--algo", "ppo", "--steps", "64", "--connect", endpoint,
                           "--sim", sim_id, "--set", "n_steps=32", "batch_size=32", "n_epochs=1", "--out", str(tmp_path / "plain")],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "training ppo on 1 env(s), 0 obstacles" in done.stdout and "answered from lookaheads" not in done.stdout


def test_covrl_train_connects_to_several_endpoints_in_one_session_and_trains_over_both_simulators(sims, tmp_path):
    (covrl_endpoint, covrl_id), (minimal_endpoint, minimal_id) = sims["covrl"], sims["minimal"]
    result = run_training(
        algo="maskable_ppo", observation="egocentric", steps=128, n_envs=4, connect=[covrl_endpoint, minimal_endpoint],
        sim_id=[covrl_id, minimal_id], seed=0, out=tmp_path / "both", overrides=["n_steps=32", "batch_size=64", "n_epochs=1"],
        verbose=0,
    )  # fmt: skip
    settings = read_settings(result.model_path)
    assert [s["id"] for s in settings["simulators"]] == [covrl_id, minimal_id]
    assert result.num_timesteps >= 128


def test_grid_size_options_and_environment_settings_given_as_hyperparameters(tmp_path, capsys):
    from covrl.cli import build_parser
    from covrl.trainer.errors import UsageError

    parser = build_parser()
    args = parser.parse_args(["train", "--algo", "ppo", "--width", "12", "--height", "5", "--connect", "tcp/a:1", "--connect", "tcp/b:2"])
    assert (args.width, args.height, args.connect) == (12, 5, ["tcp/a:1", "tcp/b:2"])
    assert (parser.parse_args(["imitate"]).width, parser.parse_args(["imitate", "--height", "7"]).height) == (9, 7)
    with pytest.raises(SystemExit):
        parser.parse_args(["imitate", "--width", "65"])
    assert "expected a grid size in cells, 2..64" in capsys.readouterr().err
    with pytest.raises(UsageError, match=r"^--set width=12: width is not a hyperparameter; use --width 12$"):
        run_training(algo="ppo", overrides=["width=12"], out=tmp_path / "x", verbose=0)
    with pytest.raises(UsageError, match="--width 12 does not match the checkpoint being resumed"):
        run_training(resume=MODELS[0], width=12, verbose=0)


def test_the_gymnasium_faces_compute_the_egocentric_observation_agent_side_on_a_paper_only_simulator(sims):
    import gymnasium as gym

    from covrl.trainer.remote_env import RemoteCoverageEnv

    layouts = [s.to_dict() for s in read_scenarios(REPO_ROOT / "scenarios" / "obstacles5-100.jsonl")[:6]]
    actions = np.random.default_rng(4).integers(0, 4, size=(40, 3))
    endpoint, sim_id = sims["minimal"]
    ours = gym.make_vec("covrl/Coverage-v0", num_envs=3, connect=endpoint, sim_id=sim_id, scenarios=layouts, observation="egocentric")
    # the reference: covrl's own simulator computing the preset itself
    reference = RemoteVecEnv(3, connect=sims["covrl"][0], sim_id=sims["covrl"][1], scenarios=layouts, observation="egocentric")
    try:
        assert ours.single_observation_space == reference.observation_space
        obs, info = ours.reset()
        assert np.array_equal(obs, reference.reset())
        ended = 0
        for row in actions:
            obs, _, terminated, truncated, info = ours.step(row)
            expected, _, dones, infos = reference.step(row)
            assert np.array_equal(obs, expected)
            for g in np.flatnonzero(dones):
                assert np.array_equal(info["final_obs"][g], infos[g]["terminal_observation"])
            assert np.array_equal(info["action_mask"], reference.action_masks()) and np.array_equal(ours.action_masks(), reference.action_masks())
            ended += int(dones.sum())
        assert ended > 0  # the random moves collide: episodes ended and the memories restarted
    finally:
        ours.close()
        reference.close()

    single = gym.make("covrl/Coverage-v0", connect=endpoint, sim_id=sim_id, scenarios=layouts[:1], observation="egocentric")
    direct = RemoteCoverageEnv(connect=sims["covrl"][0], sim_id=sims["covrl"][1], scenarios=layouts[:1], observation="egocentric")
    try:
        assert np.array_equal(single.reset()[0], direct.reset()[0])
        for action in actions[:10, 0]:
            step, expected = single.step(int(action)), direct.step(int(action))
            assert np.array_equal(step[0], expected[0]) and step[2:4] == expected[2:4]
            if step[2] or step[3]:
                break
    finally:
        single.close()
        direct.close()
