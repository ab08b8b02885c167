"""Imitation of the rollout planner: the teacher reads its map from the student's observation, DAgger trains."""

from __future__ import annotations

import signal
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO_ROOT, covrl_in_process
from covrl.rules.bitgrid import bit_grid
from covrl.agents.checkpoints import load_policy, read_settings
from covrl.agents.planners import RolloutPlanner
from covrl.agents.robot_map import RobotMap
from covrl.rules.observation import egocentric_memory
from covrl.sim_server.in_process import InProcessSession
from covrl.trainer.teacher import RolloutTeacher

def covrl(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "covrl", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout)


def test_the_robots_map_read_from_egocentric_observations_is_the_map_it_builds_from_its_rays():
    # Width and height differ, so that a swapped axis cannot pass.
    width, height, n = 7, 5, 6
    session = InProcessSession(num_envs=n, width=width, height=height, obstacles=[0, 8],
                               observation="egocentric", seed=3, autoreset=True)  # fmt: skip
    world, grid = session.world, bit_grid(width, height)
    obs = session.reset(seed=3)["obs"]
    robots = [RobotMap(grid, world.position[i], world.sensors[i]) for i in range(n)]
    rng = np.random.default_rng(0)
    planner = RolloutPlanner(grid)
    checked = episodes = 0
    for _ in range(150):
        position, covered, obstacles = egocentric_memory(obs, width, height)
        actions = []
        for i in range(n):
            read = RobotMap.from_memory(grid, position[i], covered[i], obstacles[i])
            built = robots[i]
            assert (read.position, read.covered, read.obstacles) == (built.position, built.covered, built.obstacles)
            checked += 1
            # Mostly the planner's moves (long episodes that complete), sometimes a random safe one.
            actions.append(planner.act(read) if rng.random() < 0.8 else int(rng.choice(built.safe_moves())))
        reply = session.step(np.array(actions))
        obs = reply["obs"]
        done = np.asarray(reply["terminated"]) | np.asarray(reply["truncated"])
        episodes += int(done.sum())
        for i in range(n):
            if done[i]:
                robots[i] = RobotMap(grid, world.position[i], world.sensors[i])
            else:
                robots[i].moved(world.position[i], world.sensors[i])
    assert checked == 150 * n and episodes >= n  # new episodes (autoreset) were checked too


def test_egocentric_memory_refuses_an_observation_of_another_grid_size():
    with pytest.raises(ValueError, match="9x9 grid has 867 values, got 11"):
        egocentric_memory(np.zeros((2, 11), np.float32), 9, 9)


def test_best_moves_holds_the_move_the_planner_takes_and_only_moves_of_equal_simulated_cost():
    grid = bit_grid(9, 9)
    planner = RolloutPlanner(grid)
    session = InProcessSession(num_envs=8, obstacles=[0, 10], observation="egocentric", seed=11, autoreset=True)
    obs = session.reset(seed=11)["obs"]
    several = 0
    for _ in range(60):
        position, covered, obstacles = egocentric_memory(obs, 9, 9)
        actions = []
        for i in range(8):
            robot = RobotMap.from_memory(grid, position[i], covered[i], obstacles[i])
            best = planner.best_moves(robot)
            assert planner.act(robot) in best
            assert set(best) <= set(robot.safe_moves())
            costs = {action: cost for action, cost, _ in planner._candidates(robot)}
            assert {costs[a] for a in best} == {min(costs.values())}
            several += len(best) > 1
            actions.append(best[-1])  # the last of the ties: another path than act's
        obs = session.step(np.array(actions))["obs"]
    assert several > 0  # ties happen, so the labels are sets


def _agreement_on_teacher_paths(model) -> tuple[float, float]:
    """How often ``model``'s most likely move is one of the teacher's best, on 640 states of the
    teacher's own episodes, and how often a random safe move would be (its expectation)."""
    session = InProcessSession(num_envs=16, obstacles=[0, 10], observation="egocentric", seed=9, autoreset=True)
    teacher = RolloutTeacher(9, 9)
    obs = session.reset(seed=9)["obs"]
    states, masks, labels = [], [], []
    for _ in range(40):
        best = teacher.best_moves(obs)
        states.append(obs)
        masks.append(session.world.action_mask())
        labels.append(best)
        obs = session.step(np.array([np.flatnonzero(row)[0] for row in best]))["obs"]
    states, masks, labels = np.concatenate(states), np.concatenate(masks), np.concatenate(labels)
    actions, _ = model.predict(states, action_masks=masks, deterministic=True)
    fitted = float(labels[np.arange(len(actions)), actions].mean())
    chance = float(np.mean((labels & masks).sum(axis=1) / masks.sum(axis=1)))
    return fitted, chance


def test_covrl_imitate_fits_the_planner_and_writes_a_checkpoint_that_eval_and_train_resume_take(tmp_path):
    run = tmp_path / "imitation"
    # --set gives the PPO phase of a later --resume short rollouts (16 x 64 steps) and one epoch.
    done = covrl("imitate", "--steps", "6400", "--rounds", "2", "--n-envs", "16", "--epochs", "6",
                 "--seed", "0", "--set", "n_steps=64", "n_epochs=1", "--out", str(run))  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "round 2/2: 6400 steps" in done.stdout
    settings = read_settings(run / "model.zip")
    assert settings["algo"] == "maskable_ppo" and settings["env"]["observation"] == "egocentric"
    assert settings["num_timesteps"] == 6400
    first, second = settings["imitation"]["history"]
    assert first["agreement"] < 1.0  # the first round's random safe moves (noise 0.2) are not the teacher's
    assert first["success"] > 0.9  # the teacher covers its layouts
    assert second["agreement"] > 0  # the student's own round was played and labelled
    # On states along the teacher's own paths, the fitted student takes one of its best moves far
    # more often than a random safe move would.
    fitted, chance = _agreement_on_teacher_paths(load_policy(run / "model.zip", device="cpu")[0])
    assert chance < 0.5 and fitted > 0.75, (fitted, chance)
    # covrl eval takes the checkpoint with no other flag.
    scenarios = REPO_ROOT / "scenarios" / "obstacles5-100.jsonl"
    evaluated = covrl("eval", "--model", str(run / "model.zip"), "--scenarios", str(scenarios), "--num-envs", "100")
    assert evaluated.returncode == 0, evaluated.stderr
    row = next(line for line in evaluated.stdout.splitlines() if line.startswith(str(run)))
    assert int(row.split()[-1]) == 0  # no collisions: the mask
    # covrl imitate --init goes on from it: the student plays every round, the steps add up.
    more = covrl("imitate", "--init", str(run / "model.zip"), "--sample", "--steps", "1600", "--rounds", "1",
                 "--n-envs", "16", "--epochs", "1", "--seed", "1", "--out", str(tmp_path / "more"))  # fmt: skip
    assert more.returncode == 0, more.stderr
    assert "round 1/1: 8000 steps" in more.stdout and "student agreed" in more.stdout
    continued = read_settings(tmp_path / "more" / "model.zip")
    assert continued["imitation"]["before"] == settings["imitation"] and continued["num_timesteps"] == 8000
    assert continued["total_steps"] == 8000  # a plain covrl train --resume would not stop at once
    assert continued["imitation"]["sample"] is True and continued["imitation"]["init"] == str(run / "model.zip")
    # covrl train --resume continues it with MaskablePPO (one rollout of 16 x 64 steps, the
    # hyperparameters imitate stored), and keeps how it was started.
    resumed = covrl("train", "--resume", str(run / "model.zip"), "--steps", str(6400 + 1024), "--n-envs", "16")
    assert resumed.returncode == 0, resumed.stderr
    model, after = load_policy(run / "model.zip")
    assert model.num_timesteps >= 6400 + 1024 and model.n_steps == 64
    assert after["imitation"] == settings["imitation"] and after["algo"] == "maskable_ppo"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--noise", "1.5"], "--noise 1.5: expected a probability in [0, 1]"),
        (["--steps", "10", "--rounds", "2", "--n-envs", "8"], "less than one step per environment and round"),
        (["--obstacles", "5-2"], "expected a count K or a range LOW-HIGH"),
        (["--set", "no_such_key=1"], "no_such_key"),
        (["--init", "models/paper-ppo-500k.zip"], "not a MaskablePPO policy on the egocentric observation"),
        (["--init", "models/egocentric-maskable.zip", "--set", "ent_coef=0.1"], "cannot change the policy of --init"),
        (["--init", "no/such.zip"], "no/such.zip is not a readable checkpoint zip"),
        (["--teacher-lookahead", "4"], "argument --teacher-lookahead: invalid choice: 4 (choose from 1, 2, 3)"),
        (["--teacher-processes", "-1"], "argument --teacher-processes: expected 0 or a positive integer, got '-1'"),
    ],
)
def test_covrl_imitate_refuses_bad_arguments_with_a_message_naming_them(tmp_path, capfd, args, message):
    code, _, err = covrl_in_process(capfd, "imitate", "--out", str(tmp_path / "run"), *args)
    assert code == 2
    assert message in err
    assert not (tmp_path / "run").exists()  # nothing half-written


def test_covrl_imitate_will_not_overwrite_a_run(tmp_path, capfd):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "settings.json").write_text("{}")
    code, _, err = covrl_in_process(capfd, "imitate", "--out", str(tmp_path / "run"))
    assert code == 2 and "already holds a run" in err
    assert (tmp_path / "run" / "settings.json").read_text() == "{}"


def test_ctrl_c_saves_the_policy_fitted_so_far_and_says_how_to_fine_tune_it(tmp_path):
    # With the privileged teacher looking two moves ahead, which also runs that path end to end through a simulator.
    run = tmp_path / "run"
    process = subprocess.Popen(
        [sys.executable, "-m", "covrl", "imitate", "--steps", "100000", "--rounds", "50", "--n-envs", "8",
         "--epochs", "1", "--seed", "0", "--teacher", "privileged", "--teacher-lookahead", "2", "--teacher-processes", "2", "--out", str(run)],
        cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # as from a terminal
    )  # fmt: skip
    try:
        for line in process.stdout:
            if line.startswith("round 1/50"):
                break
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 130, err
    assert "interrupted after round" in err and "covrl train --resume" in err
    saved = sorted((run / "checkpoints").glob("imitation_*_steps.zip"))
    assert len(saved) == 1
    model, settings = load_policy(saved[0])
    assert len(settings["imitation"]["history"]) >= 1 and model.num_timesteps >= 2000  # rounds of 2000 steps
    # The privileged teacher read each episode's layout from the simulator's reset blocks.
    assert settings["imitation"]["teacher"] == "privileged" and settings["imitation"]["history"][0]["success"] > 0.9
    assert settings["imitation"]["teacher_lookahead"] == 2


def test_the_shipped_imitation_planners_rounds_plot_as_one_line_per_run(tmp_path):
    from covrl.evaluation.plot import imitation_series

    series = imitation_series(read_settings(REPO_ROOT / "models" / "imitation-planner.zip"))
    runs = series["success"]
    assert list(runs) == ["run 1", "run 2", "run 3"]
    assert [len(steps) for steps, _ in runs.values()] == [8, 6, 4]
    assert runs["run 1"][0][0] == 100_000 and runs["run 3"][0][-1] == 1_800_000  # steps add up over the runs
    assert all(0 <= value <= 1 for _, values in runs.values() for value in values)
    done = covrl("plot", "--model", str(REPO_ROOT / "models" / "imitation-planner.zip"), "--out", str(tmp_path / "c.png"), timeout=60)
    assert done.returncode == 0 and (tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG"
    refused = covrl("plot", "--model", str(REPO_ROOT / "models" / "paper-ppo-500k.zip"), "--out", str(tmp_path / "d.png"), timeout=60)
    assert refused.returncode == 2 and "not trained by covrl imitate" in refused.stderr and not (tmp_path / "d.png").exists()


def test_the_privileged_teacher_plans_on_the_true_layout_and_needs_it():
    session = InProcessSession(num_envs=16, obstacles=10, observation="egocentric", seed=5, autoreset=True)
    world, grid = session.world, bit_grid(9, 9)
    planner = RolloutPlanner(grid)
    own, privileged = RolloutTeacher(9, 9), RolloutTeacher(9, 9, privileged=True)
    obs = session.reset(seed=5)["obs"]
    differ = 0
    for _ in range(30):
        layouts = [{"obstacles": [[int(x), int(y)] for y, x in zip(*np.nonzero(world.obstacles[i]))]} for i in range(16)]
        labels, mine = privileged.best_moves(obs, layouts), own.best_moves(obs)
        position, covered, _ = egocentric_memory(obs, 9, 9)
        for i in range(16):
            truth = RobotMap.from_memory(grid, position[i], covered[i], world.obstacles[i])
            assert list(np.flatnonzero(labels[i])) == planner.best_moves(truth)
        differ += int((labels != mine).any(axis=1).sum())
        obs = session.step(np.array([np.flatnonzero(row)[0] for row in mine]))["obs"]
    assert differ > 0  # obstacles the robot has not seen yet change the best moves
    with pytest.raises(ValueError, match="needs the layout of every episode"):
        privileged.best_moves(obs)


def test_a_teacher_looking_two_moves_ahead_labels_what_that_planner_rates_best():
    session = InProcessSession(num_envs=16, obstacles=10, observation="egocentric", seed=6, autoreset=True)
    grid = bit_grid(9, 9)
    planner, teacher = RolloutPlanner(grid, lookahead=2), RolloutTeacher(9, 9, lookahead=2)
    obs = session.reset(seed=6)["obs"]
    differ = 0
    for _ in range(30):
        labels = teacher.best_moves(obs)
        position, covered, obstacles = egocentric_memory(obs, 9, 9)
        for i in range(16):
            robot = RobotMap.from_memory(grid, position[i], covered[i], obstacles[i])
            assert list(np.flatnonzero(labels[i])) == planner.best_moves(robot)
        differ += int((labels != RolloutTeacher(9, 9).best_moves(obs)).any(axis=1).sum())
        obs = session.step(np.array([np.flatnonzero(row)[0] for row in labels]))["obs"]
    assert differ > 0  # the deeper search rates some states differently
