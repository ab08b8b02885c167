"""Floor-like layouts (rules.floors): rooms with doorways and shelf aisles, their rules and their command."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO_ROOT
from covrl.rules.floors import aisles_layout, rooms_layout, training_floors
from covrl.rules.scenarios import is_completable, read_scenarios


def longest_wall(grid: np.ndarray) -> int:
    """The most obstacle cells on one row or one column of ``grid``."""
    return int(max(grid.sum(axis=0).max(), grid.sum(axis=1).max()))


@pytest.mark.parametrize("size", [9, 16, 32])
def test_rooms_are_cut_by_walls_with_doorways_and_every_free_cell_is_coverable(size: int):
    rng = np.random.default_rng(size)
    for _ in range(10):
        scenario = rooms_layout(rng, size, size, room=6)
        grid = scenario.obstacle_grid()
        assert scenario.width == scenario.height == size
        assert is_completable(grid, scenario.start) and not grid[scenario.start[1], scenario.start[0]]
        # a region wider than 6 cells is always cut: some row or column is a wall but for its doorway
        assert longest_wall(grid) >= min(size, 6) - 1
        assert longest_wall(grid) < size  # every wall has its doorway


def test_small_rooms_make_more_walls_than_large_ones():
    walls = {room: np.mean([rooms_layout(np.random.default_rng(s), 16, 16, room=room).obstacle_grid().sum() for s in range(10)]) for room in (4, 12)}
    assert walls[4] > walls[12] > 0


@pytest.mark.parametrize("size", [9, 16, 32])
def test_aisles_are_rows_of_shelves_with_gaps_and_every_free_cell_is_coverable(size: int):
    rng = np.random.default_rng(size)
    for _ in range(10):
        scenario = aisles_layout(rng, size, size, pitch=3, cross_aisles=1)
        grid = scenario.obstacle_grid()
        assert is_completable(grid, scenario.start)
        assert longest_wall(grid) == size - 3  # a free cell at both ends and one cross aisle
        rows = np.flatnonzero(grid.sum(axis=1) > 0) if grid.sum(axis=1).max() == size - 3 else np.flatnonzero(grid.sum(axis=0) > 0)
        assert set(np.diff(rows)) == {3}  # one shelf row every pitch cells


def test_furniture_adds_obstacles_and_the_layout_stays_completable():
    plain = [rooms_layout(np.random.default_rng(s), 16, 16).obstacle_grid().sum() for s in range(10)]
    furnished = [rooms_layout(np.random.default_rng(s), 16, 16, furniture=12) for s in range(10)]
    assert np.mean([f.obstacle_grid().sum() for f in furnished]) >= np.mean(plain) + 6
    assert all(is_completable(f.obstacle_grid(), f.start) for f in furnished)


def test_the_same_seed_draws_the_same_floors_and_another_seed_others():
    def floors(seed: int) -> list:
        rng = np.random.default_rng(seed)
        return [rooms_layout(rng, 16, 16, furniture=4) for _ in range(3)] + [aisles_layout(rng, 16, 16) for _ in range(3)]

    assert floors(7) == floors(7)
    assert floors(7) != floors(8)


@pytest.mark.parametrize("layout", ["rooms", "aisles"])
def test_training_floors_vary_their_options_and_are_all_coverable(layout: str):
    floors = training_floors(np.random.default_rng(3), layout, 16, 40)
    assert len(floors) == 40 and all(f.width == f.height == 16 for f in floors)
    assert all(is_completable(f.obstacle_grid(), f.start) for f in floors)
    counts = {len(f.obstacles) for f in floors}
    assert len(counts) > 10  # furniture and room sizes / pitches drawn per layout
    assert floors == training_floors(np.random.default_rng(3), layout, 16, 40)
    with pytest.raises(ValueError, match="'hall'"):
        training_floors(np.random.default_rng(3), "hall", 16, 4)


@pytest.mark.parametrize(
    "call, named",
    [
        (lambda rng: rooms_layout(rng, 16, 16, room=2), "room"),
        (lambda rng: rooms_layout(rng, 16, 16, door=0), "door"),
        (lambda rng: aisles_layout(rng, 16, 16, pitch=1), "pitch"),
        (lambda rng: aisles_layout(rng, 16, 16, cross_aisles=-1), "cross_aisles"),
        (lambda rng: rooms_layout(rng, 9, 9, furniture=200), "furniture"),
        (lambda rng: aisles_layout(rng, 99, 9), "width"),
    ],
)
def test_impossible_parameters_fail_with_a_message_naming_them(call, named: str):
    with pytest.raises(ValueError, match=named):
        call(np.random.default_rng(0))


def run_scenarios(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "covrl.sim_server", "scenarios", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)


def test_the_scenarios_command_writes_floor_files_the_planner_covers_through_a_simulator(tmp_path: Path, sim_server: tuple[str, str]):
    out = tmp_path / "rooms.jsonl"
    result = run_scenarios("--layout", "rooms", "--size", "16", "--obstacles", "5", "--count", "4", "--seed", "3", "--out", str(out))
    assert result.returncode == 0, result.stderr
    scenarios = read_scenarios(out)
    assert len(scenarios) == 4 and all(s.width == 16 and is_completable(s.obstacle_grid(), s.start) for s in scenarios)
    again = run_scenarios("--layout", "rooms", "--size", "16", "--obstacles", "5", "--count", "4", "--seed", "3")
    assert [line for line in again.stdout.splitlines() if line] == out.read_text().splitlines()

    endpoint, sim_id = sim_server
    rows = tmp_path / "episodes.csv"
    evaluated = subprocess.run(
        [sys.executable, "-m", "covrl", "eval", "--agent", "rollout", "--scenarios", str(out), "--connect", endpoint, "--sim", sim_id, "--csv", str(rows)],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=120,
    )
    assert evaluated.returncode == 0, evaluated.stderr
    episodes = list(csv.DictReader(rows.open()))
    assert len(episodes) == 4 and all(e["success"] in ("1", "True", "true") for e in episodes), episodes


def test_the_scenarios_command_refuses_floor_options_it_cannot_honour():
    result = run_scenarios("--layout", "aisles", "--size", "9", "--pitch", "1", "--count", "1", "--seed", "0")
    assert result.returncode == 2 and "pitch" in result.stderr
    result = run_scenarios("--layout", "hallway", "--size", "9", "--count", "1", "--seed", "0")
    assert result.returncode == 2 and "hallway" in result.stderr
    result = run_scenarios("--size", "9", "--count", "1", "--seed", "0")  # random layouts need --obstacles
    assert result.returncode == 2 and "--obstacles" in result.stderr


def test_the_scenarios_command_says_in_one_line_when_its_out_file_cannot_be_written(tmp_path: Path):
    result = run_scenarios("--obstacles", "2", "--count", "1", "--seed", "0", "--out", str(tmp_path))
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert f"--out {tmp_path}: cannot write it (Is a directory)" in result.stderr
    assert not list(tmp_path.parent.glob(f".{tmp_path.name}.*.tmp"))  # no temporary file left beside it
