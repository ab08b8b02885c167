"""The ``local`` observation: one size on every grid, its crops and distances, and a policy trained on it."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from covrl.agents.local_window import BLOCK, COARSE, FINE, LOCAL_SIZE, QUANTUM, frontier_distance, local_window
from conftest import REPO_ROOT
from covrl.agents.checkpoints import read_settings
from covrl.agents.memory import RobotMemory
from covrl.rules.grid import MOVES
from covrl.sim_server.in_process import InProcessSession
from covrl.agents.symmetries import local_symmetries as symmetries

FINE_CELLS, COARSE_CELLS = FINE * FINE, COARSE * COARSE


def covrl(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "covrl", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout)


def planes(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One observation's fine ``(5, FINE, FINE)`` and coarse ``(3, COARSE, COARSE)`` planes."""
    fine = obs[: 5 * FINE_CELLS].reshape(5, FINE, FINE)
    coarse = obs[5 * FINE_CELLS :].reshape(3, COARSE, COARSE)
    return fine, coarse


@pytest.mark.parametrize("width, height", [(9, 9), (16, 16), (32, 20)])
def test_the_local_observation_has_the_same_shape_and_space_on_every_grid(width, height):
    session = InProcessSession(num_envs=3, width=width, height=height, obstacles=[0, width * height // 10],
                               observation="paper", seed=1)  # fmt: skip
    memory = RobotMemory(3, width, height)
    memory.reset(session.reset(seed=1)["obs"])
    obs = memory.observe("local")
    assert obs.shape == (3, LOCAL_SIZE) and obs.dtype == np.float32
    space = memory.observation_space("local")
    assert space.shape == (LOCAL_SIZE,) and space.contains(obs[0])
    assert np.array_equal(np.rint(obs / QUANTUM) * QUANTUM, obs)  # multiples of the quantum: stored exactly
    assert memory.observe("local", [2]).shape == (1, LOCAL_SIZE) and memory.observe("local", []).shape == (0, LOCAL_SIZE)


def test_the_crops_and_the_relative_distance_on_a_hand_built_map():
    # A 5 x 3 grid ([y, x]): columns 0 and 1 covered, a wall at x = 2 with a gap at y = 2, the robot at (0, 0).
    covered = np.zeros((1, 3, 5), dtype=bool)
    covered[0, :, :2] = True
    obstacles = np.zeros((1, 3, 5), dtype=bool)
    obstacles[0, 0, 2] = obstacles[0, 1, 2] = True
    fine, coarse = planes(local_window(np.array([[0, 0]]), covered, obstacles)[0])
    centre = FINE // 2

    def at(plane: int, x: int, y: int) -> float:  # a grid cell's value in the fine crop
        return float(fine[plane, y + centre, x + centre])

    assert at(0, 0, 0) == 1 and at(0, 3, 0) == 0  # covered
    assert at(1, 2, 0) == 1 and at(1, 2, 2) == 0  # seen obstacle
    assert at(2, -1, 0) == 1 and at(2, 0, -1) == 1 and at(2, 4, 2) == 0 and at(2, 5, 0) == 1  # outside
    # Useful cells: passable, with an uncovered passable cell in their 3x3 window; (1, 1) and (1, 2) see the gap.
    assert at(3, 1, 1) == 1 and at(3, 1, 2) == 1 and at(3, 1, 0) == 0 and at(3, 0, 0) == 0 and at(3, 2, 0) == 0
    # The robot is 2 moves from the nearest useful cell (1, 1); distances are relative to that, in 16ths.
    assert at(4, 0, 0) == 0 and at(4, 1, 0) == -1 * QUANTUM and at(4, 1, 1) == -2 * QUANTUM and at(4, 0, 2) == -1 * QUANTUM
    assert at(4, 4, 0) == -2 * QUANTUM  # across the gap: (4, 0) is useful too
    assert at(4, 2, 0) == 1 and at(4, -1, 0) == 1  # an obstacle, off the grid
    # Coarse blocks of 3 x 3 cells: the robot's own block, and the one to the east of it.
    mid = COARSE // 2
    assert (coarse[0, mid, mid], coarse[1, mid, mid], coarse[2, mid, mid]) == (0, 0, 5 * QUANTUM)
    assert (coarse[0, mid, mid + 1], coarse[1, mid, mid + 1], coarse[2, mid, mid + 1]) == (4 * QUANTUM, 2 * QUANTUM, 3 * QUANTUM)
    assert coarse[2, 0, 0] == BLOCK * BLOCK * QUANTUM  # far off the grid: every cell outside


def test_the_relative_distance_is_the_same_on_a_larger_grid_around_the_same_neighbourhood():
    # The same 5 x 3 map in the corner of a 40 x 30 grid whose other cells are all covered: the fine
    # crop's distance plane around it does not depend on how large the grid is.
    small_cov, small_obs = np.zeros((1, 3, 5), bool), np.zeros((1, 3, 5), bool)
    small_cov[0, :, :2] = True
    small_obs[0, :2, 2] = True
    big_cov, big_obs = np.ones((1, 30, 40), bool), np.zeros((1, 30, 40), bool)
    big_cov[0, :3, :5], big_obs[0, :3, :5] = small_cov[0], small_obs[0]
    small = planes(local_window(np.array([[0, 0]]), small_cov, small_obs)[0])[0][4]
    big = planes(local_window(np.array([[0, 0]]), big_cov, big_obs)[0])[0][4]
    centre = FINE // 2
    assert np.array_equal(small[centre : centre + 3, centre : centre + 5], big[centre : centre + 3, centre : centre + 5])


def test_frontier_distance_marks_cells_that_reach_no_useful_cell():
    passable = np.ones((1, 1, 5), bool)
    passable[0, 0, 2] = False  # a wall cuts the row in two
    useful = np.zeros((1, 1, 5), bool)
    useful[0, 0, 4] = True
    assert frontier_distance(useful, passable)[0, 0].tolist() == [-1, -1, -1, 1, 0]


def turn_map(position, covered, obstacles, mirror_x, mirror_y, transpose):
    """Robot cells ``(k, 2)`` and ``(k, height, width)`` maps turned as :func:`symmetries` turns observations."""
    position, height, width = position.copy(), covered.shape[1], covered.shape[2]
    if mirror_x:
        position[:, 0], covered, obstacles = width - 1 - position[:, 0], covered[..., ::-1], obstacles[..., ::-1]
    if mirror_y:
        position[:, 1], covered, obstacles = height - 1 - position[:, 1], covered[..., ::-1, :], obstacles[..., ::-1, :]
    if transpose:
        position, covered, obstacles = position[:, ::-1].copy(), covered.swapaxes(1, 2), obstacles.swapaxes(1, 2)
    return position, np.ascontiguousarray(covered), np.ascontiguousarray(obstacles)


@pytest.mark.parametrize("width, height", [(12, 12), (20, 9)])
def test_the_symmetries_turn_the_observation_and_the_moves_as_they_turn_the_map(width, height):
    rng = np.random.default_rng(4)
    k = 16
    covered = rng.random((k, height, width)) < 0.4
    obstacles = (rng.random((k, height, width)) < 0.12) & ~covered
    position = np.stack([rng.integers(width, size=k), rng.integers(height, size=k)], axis=1)
    obstacles[np.arange(k), position[:, 1], position[:, 0]] = False
    obs = local_window(position, covered, obstacles)
    index, moves = symmetries()
    assert index.shape == (8, LOCAL_SIZE) and moves.shape == (8, 4)
    assert (np.sort(index, axis=1) == np.arange(LOCAL_SIZE)).all() and (np.sort(moves, axis=1) == np.arange(4)).all()
    assert len({row.tobytes() for row in index}) == 8  # eight different turns, the first the identity
    assert (index[0] == np.arange(LOCAL_SIZE)).all() and (moves[0] == np.arange(4)).all()
    turns = [(x, y, t) for x in (False, True) for y in (False, True) for t in (False, True)]
    for g, turn in enumerate(turns):
        turned_position, turned_covered, turned_obstacles = turn_map(position, covered, obstacles, *turn)
        np.testing.assert_array_equal(local_window(turned_position, turned_covered, turned_obstacles), obs[:, index[g]])
        for move in range(4):
            # Move `move` on the turned map lands where move `moves[g, move]` lands on the map, turned.
            original = position + np.array(MOVES[moves[g, move]])
            landed, _, _ = turn_map(original, covered, obstacles, *turn)  # cells off the grid turn alike
            assert (landed == turned_position + np.array(MOVES[move])).all(), (turn, move)


@pytest.mark.parametrize("turned", [False, True])
def test_a_fit_with_symmetries_learns_the_mirrored_state_too(turned):
    import gymnasium as gym
    import torch
    from sb3_contrib.common.maskable.policies import MaskableActorCriticPolicy
    from covrl.trainer.imitation import _Fit

    torch.manual_seed(0)
    space = gym.spaces.Box(-1.0, 1.0, (LOCAL_SIZE,), dtype=np.float32)
    policy = MaskableActorCriticPolicy(space, gym.spaces.Discrete(4), lambda _: 1e-3)
    fit = _Fit(policy, 1e-3, 64, 0.99, 0, QUANTUM, symmetries() if turned else None)
    # One state, the robot in a corridor's west end: its only label is east.
    covered = np.zeros((1, 9, 9), dtype=bool)
    covered[0, 4, :3] = True
    obs = local_window(np.array([[1, 4]]), covered, np.zeros((1, 9, 9), dtype=bool))
    every_move = np.ones((1, 1, 4), dtype=bool)
    east = np.array([[[True, False, False, False]]])
    fit.add([(fit.encode(obs), every_move[0], east[0], np.zeros(1, np.float32), np.array([True]))])
    for _ in range(300):
        fit.epoch()
    mirrored = obs[:, symmetries()[0][4]]  # x mirrored: the same state at the corridor's east end, label west
    assert fit.act(obs, every_move[0])[0] == 0
    if turned:
        assert fit.act(mirrored, every_move[0])[0] == 1
    else:  # never shown the mirrored state, the policy plays east there too
        assert fit.act(mirrored, every_move[0])[0] == 0


@pytest.mark.timeout(900)  # a real training run and an evaluation: minutes on two shared cores
def test_covrl_imitate_on_two_grid_sizes_gives_a_policy_covrl_eval_runs_on_a_16_by_16_set(tmp_path):
    run = tmp_path / "local"
    done = covrl("imitate", "--observation", "local", "--sizes", "9,16", "--density", "0-0.12", "--steps", "3200",
                 "--rounds", "2", "--n-envs", "16", "--epochs", "2", "--seed", "0", "--symmetries", "--out", str(run))  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "round 2/2: 3200 steps" in done.stdout
    settings = read_settings(run / "model.zip")
    assert settings["env"]["observation"] == "local" and settings["imitation"]["sizes"] == [9, 16]
    assert settings["imitation"]["symmetries"] is True
    first = settings["imitation"]["history"][0]
    assert first["success_9"] > 0.9 and first["episodes"] > 0  # the teacher, playing on both sizes, covers its 9 x 9 layouts
    assert {"agreement_16", "success_16", "length_16"} <= set(first)
    # The first 10 layouts of the 16 x 16 set: a barely trained policy may play every episode to the
    # cap, so the cap is 200 steps (the grid's own is 1581).
    scenarios = tmp_path / "grid16-first10.jsonl"
    lines = (REPO_ROOT / "scenarios" / "grid16-obstacles16-100.jsonl").read_text().splitlines(keepends=True)
    scenarios.write_text("".join(lines[:10]))
    evaluated = covrl("eval", "--model", str(run / "model.zip"), "--scenarios", str(scenarios), "--num-envs", "10", "--max-steps", "200")
    assert evaluated.returncode == 0, evaluated.stderr
    row = next(line for line in evaluated.stdout.splitlines() if line.startswith(str(run)))
    assert row.split()[1] == "10" and int(row.split()[-1]) == 0  # every scenario played; the mask: no collisions


def test_covrl_imitate_with_floors_plays_rooms_and_aisles_beside_random_layouts(tmp_path):
    run = tmp_path / "floors"
    done = covrl("imitate", "--observation", "local", "--sizes", "9", "--floors", "rooms,aisles", "--steps", "4800",
                 "--rounds", "2", "--n-envs", "16", "--epochs", "1", "--seed", "0", "--out", str(run),
                 "--teacher-lookahead", "2", "--floor-teacher-lookahead", "1")  # fmt: skip
    assert done.returncode == 0, done.stderr
    settings = read_settings(run / "model.zip")
    assert settings["imitation"]["floors"] == ["rooms", "aisles"]
    assert (settings["imitation"]["teacher_lookahead"], settings["imitation"]["floor_teacher_lookahead"]) == (2, 1)
    first = settings["imitation"]["history"][0]
    # The teacher's round: three worlds of 16 environments, each covering its own layouts (a world
    # where no episode ended has a NaN success, which fails too).
    for world in ("9", "rooms9", "aisles9"):
        assert first[f"success_{world}"] > 0.9, (world, first)


def test_the_floor_teacher_lookahead_reaches_the_floor_sessions_teachers_only(tmp_path, monkeypatch):
    import covrl.trainer.imitation as imitation

    built = []

    class Recorded(imitation.RolloutTeacher):  # the real teacher, its lookahead written down
        def __init__(self, width, height, privileged=False, from_memory=False, lookahead=1, pool=None):
            super().__init__(width, height, privileged, from_memory, lookahead, pool)
            built.append(self.planner.lookahead)

    monkeypatch.setattr(imitation, "RolloutTeacher", Recorded)
    imitation.run_imitation(steps=16, rounds=1, n_envs=4, epochs=1, seed=0, observation="local", sizes=[9, 12],
                            floors=["rooms"], teacher_lookahead=2, floor_teacher_lookahead=1, out=tmp_path / "run", verbose=0)  # fmt: skip
    assert built == [2, 2, 1, 1]  # the random 9 and 12, then the rooms of 9 and 12 (one step per environment)


@pytest.mark.parametrize("args, message", [
    (["--floors", "rooms"], "--floors needs --sizes"),
    (["--sizes", "9", "--floors", "rooms,hall"], "--floors 'hall'"),
    (["--sizes", "9", "--floor-teacher-lookahead", "2"], "--floor-teacher-lookahead needs --floors"),
])  # fmt: skip
def test_covrl_imitate_refuses_floors_it_cannot_draw(tmp_path, args, message):
    done = covrl("imitate", "--observation", "local", *args, "--out", str(tmp_path / "run"), timeout=60)
    assert done.returncode == 2 and message in done.stderr, done.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("args, message", [
    (["--sizes", "9,16"], "--sizes needs --observation local"),
    (["--symmetries"], "--symmetries needs --observation local"),
])  # fmt: skip
def test_covrl_imitate_refuses_size_free_options_with_the_egocentric_observation(tmp_path, args, message):
    done = covrl("imitate", *args, "--out", str(tmp_path / "run"), timeout=60)
    assert done.returncode == 2
    assert message in done.stderr
    assert not (tmp_path / "run").exists()
