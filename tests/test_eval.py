"""``covrl eval`` end to end (a real local simulator process), the batched runner, and replays of its output."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from covrl.agents.batch import make_agent
from conftest import RawClient
from covrl.cli import main
from covrl.evaluation.episodes import read_trajectories
from covrl.evaluation.metrics import episode_metrics
from covrl.evaluation.replay import replay_episode
from covrl.evaluation.runner import evaluate, run_episodes
from covrl.rules.scenarios import random_layout, read_scenarios, write_scenarios
from covrl.sim_server.in_process import InProcessSession

REPO_ROOT = Path(__file__).resolve().parent.parent
AGENT_ROWS = ("random", "rollout")


class _PaperSpaces(gym.Env):
    """Only the spaces of the paper's environment: enough to build an (untrained) SB3 policy."""

    observation_space = gym.spaces.Box(0.0, 1.0, (11,), np.float32)
    action_space = gym.spaces.Discrete(4)

    def reset(self, *, seed=None, options=None):
        return np.zeros(11, np.float32), {}

    def step(self, action):
        return np.zeros(11, np.float32), 0.0, True, False, {}


def make_checkpoint(path: Path) -> Path:
    from stable_baselines3 import PPO

    from covrl.agents.checkpoints import save_checkpoint
    from covrl.trainer.remote_env import env_settings

    model = PPO("MlpPolicy", _PaperSpaces(), n_steps=8, batch_size=8, seed=0, device="cpu")
    return save_checkpoint(model, path, {"algo": "ppo", "env": env_settings(obstacles=0)})


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    """One ``covrl eval`` subprocess: the random baseline and the rollout planner on 10 layouts, 4 at a time."""
    directory = tmp_path_factory.mktemp("eval")
    rng = np.random.default_rng(3)
    scenarios = [random_layout(rng, 9, 9, k % 6, completable=True) for k in range(10)]
    scenario_file = directory / "small.jsonl"
    write_scenarios(scenario_file, scenarios)
    command = [
        sys.executable, "-m", "covrl", "eval", "--agent", "random", "--agent", "rollout",
        "--scenarios", str(scenario_file), "--num-envs", "4", "--max-steps", "120",
        "--csv", str(directory / "episodes.csv"), "--trajectories", str(directory / "traj.jsonl"),
    ]  # fmt: skip
    done = subprocess.run(command, cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return {"dir": directory, "file": scenario_file, "scenarios": scenarios, "stdout": done.stdout}


def table_rows(stdout: str) -> tuple[str, list[list[str]]]:
    """The header line and the split rows of the printed table."""
    lines = stdout.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("agent"))
    rows = []
    for line in lines[start + 2 :]:
        if not line.strip() or line.startswith("success:"):
            break
        rows.append(line.split())
    return lines[start], rows


def test_eval_prints_one_row_per_agent_in_the_paper_columns(evaluated):
    header, rows = table_rows(evaluated["stdout"])
    for column in ("success %", "mean steps", "coverage %", "redundancy %", "best", "steps/LB", "paper redundancy %"):
        assert column in header
    assert [row[0] for row in rows] == list(AGENT_ROWS)
    rollout = rows[1]
    assert rollout[1] == "10" and rollout[2] == "100.0" and rollout[4] == "100.00"


def test_eval_writes_one_csv_row_and_one_trajectory_per_episode(evaluated):
    with open(evaluated["dir"] / "episodes.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 20
    for agent in AGENT_ROWS:
        assert sorted(int(r["scenario"]) for r in rows if r["agent"] == agent) == list(range(10))
    episodes = read_trajectories(evaluated["dir"] / "traj.jsonl")
    assert len(episodes) == 20
    for episode in episodes:
        assert episode.positions[0] == evaluated["scenarios"][episode.scenario].start
        assert len(episode.positions) == episode.steps + 1 == len(episode.actions) + 1
    line = json.loads((evaluated["dir"] / "traj.jsonl").read_text().splitlines()[0])
    assert {"scenario", "positions", "actions", "collided", "success", "steps", "return"} <= set(line)


def test_replaying_the_trajectories_gives_the_same_metrics(evaluated):
    scenarios = evaluated["scenarios"]
    with open(evaluated["dir"] / "episodes.csv", newline="") as handle:
        table = {(r["agent"], int(r["scenario"])): r for r in csv.DictReader(handle)}
    endings = set()
    for recorded in read_trajectories(evaluated["dir"] / "traj.jsonl"):
        scenario = scenarios[recorded.scenario]
        played = replay_episode(recorded, scenario)
        again = played.episode(recorded.scenario, recorded.actions, recorded.agent)
        assert again.positions == recorded.positions
        assert (again.collided, again.success, again.truncated, again.steps) == (
            recorded.collided, recorded.success, recorded.truncated, recorded.steps,
        )  # fmt: skip
        assert (again.covered, again.coverable, again.covered_start) == (recorded.covered, recorded.coverable, recorded.covered_start)
        assert again.ret == pytest.approx(recorded.ret, abs=1e-3)
        mine, theirs = episode_metrics(again, scenario), table[(recorded.agent, recorded.scenario)]
        assert mine.success == bool(int(theirs["success"]))
        assert mine.coverage == pytest.approx(float(theirs["coverage_pct"]), abs=1e-3)
        assert mine.redundancy == pytest.approx(float(theirs["redundancy_pct"]), abs=1e-3)
        assert mine.paper_redundancy == pytest.approx(float(theirs["paper_redundancy_pct"]), abs=1e-3)
        assert mine.lower_bound == int(theirs["lower_bound"])
        endings.add("collided" if again.collided else "success" if again.success else "truncated")
    assert endings == {"collided", "success", "truncated"}  # every way an episode can end was replayed


def test_eval_with_a_checkpoint_queries_the_policy_on_the_batch(evaluated, tmp_path, capsys, monkeypatch):
    import torch

    checkpoint = make_checkpoint(tmp_path / "untrained.zip")
    out = tmp_path / "policy.csv"
    threads = torch.get_num_threads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    torch.set_num_threads(2)
    try:
        code = main(["eval", "--model", str(checkpoint), "--agent", "frontier", "--scenarios", str(evaluated["file"]),
                     "--num-envs", "4", "--max-steps", "60", "--deterministic", "--csv", str(out)])  # fmt: skip
        assert torch.get_num_threads() == 1  # policies run on one thread, as in training
    finally:
        torch.set_num_threads(threads)
    assert code == 0
    _, rows = table_rows(capsys.readouterr().out)
    assert [row[0] for row in rows] == [str(checkpoint), "frontier"]
    with open(out, newline="") as handle:
        policy_rows = [r for r in csv.DictReader(handle) if r["agent"] == str(checkpoint)]
    assert sorted(int(r["scenario"]) for r in policy_rows) == list(range(10))


def test_eval_repeat_gives_one_row_per_seed_and_their_mean(evaluated, capsys):
    code = main(["eval", "--agent", "random", "--agent", "rollout", "--scenarios", str(evaluated["file"]),
                 "--num-envs", "4", "--max-steps", "120", "--seed", "3", "--repeat", "2"])  # fmt: skip
    assert code == 0
    out = capsys.readouterr().out
    _, rows = table_rows(out)
    labels = [" ".join(row[:-10]) for row in rows]  # the ten columns after the label are numbers
    assert labels == ["random [seed 3]", "random [seed 4]", "rollout [seed 3]", "rollout [seed 4]"]
    random_steps = [float(row[-8]) for row in rows[:2]]
    assert random_steps[0] != random_steps[1]  # another seed, other moves
    assert rows[2][-10:] == rows[3][-10:]  # the planner draws nothing
    line = next(line for line in out.splitlines() if line.startswith("random: over 2 seeds"))
    assert f"mean steps {sum(random_steps) / 2:.2f} ({min(random_steps):.2f}-{max(random_steps):.2f})" in line
    assert main(["eval", "--agent", "random", "--scenarios", str(evaluated["file"]), "--repeat", "0"]) == 2
    assert "--repeat" in capsys.readouterr().err


def test_the_runner_plays_every_scenario_exactly_once_with_fewer_envs_than_scenarios():
    rng = np.random.default_rng(11)
    scenarios = [random_layout(rng, 7, 5, 3, completable=True) for _ in range(7)]
    evaluation = evaluate(lambda s: InProcessSession(**s), make_agent("rollout"), scenarios, num_envs=3)
    assert [e.scenario for e in evaluation.episodes] == list(range(7))
    assert [e.positions[0] for e in evaluation.episodes] == [s.start for s in scenarios]
    assert all(e.success for e in evaluation.episodes)
    assert evaluation.settings["num_envs"] == 3


def test_the_runner_refuses_a_simulator_that_deals_scenarios_out_of_order():
    rng = np.random.default_rng(5)
    scenarios = [random_layout(rng, 9, 9, 2, completable=True) for _ in range(3)]
    session = InProcessSession(scenarios=[s.to_dict() for s in reversed(scenarios)], num_envs=2)
    with pytest.raises(RuntimeError, match="list order"):
        run_episodes(session, make_agent("rollout"), scenarios)


def test_list_agents_prints_the_built_in_names(capsys):
    assert main(["eval", "--list-agents"]) == 0
    names = capsys.readouterr().out.split()
    assert "random" in names and "rollout" in names and "frontier" in names


def test_eval_errors_say_what_to_do(tmp_path, capsys):
    assert main(["eval", "--agent", "rollout", "--scenarios", str(tmp_path / "missing.jsonl")]) == 2
    assert "missing.jsonl" in capsys.readouterr().err
    good = tmp_path / "one.jsonl"
    write_scenarios(good, [random_layout(np.random.default_rng(0), 9, 9, 0)])
    assert main(["eval", "--agent", "nonsense", "--scenarios", str(good)]) == 2
    assert "built-in agents: random" in capsys.readouterr().err
    assert main(["eval", "--model", str(tmp_path / "none.zip"), "--scenarios", str(good)]) == 2
    assert "covrl train" in capsys.readouterr().err
    assert main(["eval", "--scenarios", str(good)]) == 2
    assert "--agent" in capsys.readouterr().err
    # An output that cannot be written is said before any episode is played.
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert main(["eval", "--agent", "rollout", "--scenarios", str(good), "--csv", str(blocker / "episodes.csv")]) == 2
    assert f"--csv {blocker / 'episodes.csv'}: {blocker} is a file, not a folder" in capsys.readouterr().err
    assert main(["eval", "--agent", "rollout", "--scenarios", str(good), "--trajectories", str(tmp_path)]) == 2
    assert f"--trajectories {tmp_path}: is a directory" in capsys.readouterr().err


def test_the_repo_scenario_sets_are_what_the_readme_commands_write(tmp_path):
    # The README's exact commands, through `python -m covrl.sim_server scenarios` for the largest set.
    out = tmp_path / "obstacles10-500.jsonl"
    command = [sys.executable, "-m", "covrl.sim_server", "scenarios", "--obstacles", "10", "--count", "500", "--seed", "10", "--out", str(out)]
    subprocess.run(command, cwd=REPO_ROOT, check=True, timeout=120)
    assert out.read_bytes() == (REPO_ROOT / "scenarios" / "obstacles10-500.jsonl").read_bytes()
    readme = (REPO_ROOT / "scenarios" / "README.md").read_text()
    for name, obstacles, count, seed in (("open-100", 0, 100, 0), ("obstacles5-100", 5, 100, 5)):
        rng = np.random.default_rng(seed)
        expected = [random_layout(rng, 9, 9, obstacles, completable=True) for _ in range(count)]
        assert read_scenarios(REPO_ROOT / "scenarios" / f"{name}.jsonl") == expected
        assert f"--count {count} --seed {seed}" in " ".join(readme.split())


def test_eval_on_a_large_grid_fits_its_session_to_the_simulators_budget_and_caps_episodes_by_the_grid(tmp_path, start_sim_server):
    # 16 x 16 layouts with 16 obstacles cost 1,256 work units each to reset: a budget of 3,000
    # refuses the 8 environments asked for (and 4), and takes 2.
    sim = start_sim_server("--max-request-work", "3000")
    rng = np.random.default_rng(16)
    scenario_file = tmp_path / "grid16.jsonl"
    write_scenarios(scenario_file, [random_layout(rng, 16, 16, 16, completable=True) for _ in range(5)])
    command = [
        sys.executable, "-m", "covrl", "eval", "--agent", "rollout", "--scenarios", str(scenario_file),
        "--num-envs", "8", "--connect", sim.endpoint, "--sim", sim.sim_id, "--csv", str(tmp_path / "episodes.csv"),
    ]  # fmt: skip
    done = subprocess.run(command, cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "max 1581 steps" in done.stdout  # the grid's cap: 500 steps per 81 cells, not the 9 x 9 grid's 500
    episodes = list(csv.DictReader((tmp_path / "episodes.csv").open()))
    assert sorted(int(e["scenario"]) for e in episodes) == list(range(5))
    assert all(e["success"] == "1" for e in episodes)
    with RawClient(sim.endpoint, sim.sim_id) as client:  # the 8 environments asked for do not fit
        settings = {"scenarios": [s.to_dict() for s in read_scenarios(scenario_file)], "num_envs": 8}
        refused = client.request("create", {"client": client.client_id, "settings": settings})
    assert refused.code == "invalid_settings" and "work units" in refused.value["message"]
