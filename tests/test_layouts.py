"""Layouts: the paper's random rule, coverability and scenario files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from covrl.rules.scenarios import (
    Scenario,
    coverable_mask,
    has_free_neighbour,
    is_completable,
    random_layout,
    reachable_mask,
    read_scenarios,
    write_scenarios,
)


def test_random_layouts_follow_the_paper_rule():
    rng = np.random.default_rng(0)
    for _ in range(200):
        s = random_layout(rng, 9, 9, 10)
        grid = s.obstacle_grid()
        assert len(set(s.obstacles)) == 10 and s.start not in s.obstacles
        assert has_free_neighbour(grid, s.start)


def test_completable_layouts_have_every_free_cell_coverable():
    rng = np.random.default_rng(1)
    for _ in range(100):
        s = random_layout(rng, 9, 9, 10, completable=True)
        assert is_completable(s.obstacle_grid(), s.start)


def test_walled_in_cells_are_not_coverable():
    grid = np.zeros((5, 5), dtype=bool)
    for x, y in [(1, 0), (1, 1), (0, 1), (2, 0), (2, 1), (2, 2), (1, 2), (0, 2)]:
        grid[y, x] = True
    mask = coverable_mask(grid, (4, 4))
    assert not mask[0, 0]
    assert not is_completable(grid, (4, 4))
    # Two walls deep is not needed for a cell that a reachable cell's window touches.
    grid2 = np.zeros((5, 5), dtype=bool)
    grid2[0, 1] = grid2[1, 0] = grid2[1, 1] = True
    assert not coverable_mask(grid2, (4, 4))[0, 0]


def _flood(obstacles: np.ndarray, start: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Reachable and coverable cells by the definitions, cell by cell (the oracle of the bit-mask search)."""
    height, width = obstacles.shape
    reached = np.zeros_like(obstacles)
    todo = [start]
    while todo:
        x, y = todo.pop()
        if 0 <= x < width and 0 <= y < height and not obstacles[y, x] and not reached[y, x]:
            reached[y, x] = True
            todo += [(x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)]
    coverable = np.array([[not obstacles[y, x] and reached[max(0, y - 1) : y + 2, max(0, x - 1) : x + 2].any()
                           for x in range(width)] for y in range(height)])  # fmt: skip
    return reached, coverable


@pytest.mark.parametrize("width, height, obstacles", [(9, 9, 10), (9, 9, 40), (16, 7, 30), (32, 32, 300), (2, 2, 2)])
def test_reachable_and_coverable_cells_match_their_definitions(width, height, obstacles):
    rng = np.random.default_rng(width * height + obstacles)
    for _ in range(60):
        s = random_layout(rng, width, height, obstacles)
        grid = s.obstacle_grid()
        reached, coverable = _flood(grid, s.start)
        assert np.array_equal(reachable_mask(grid, s.start), reached)
        assert np.array_equal(coverable_mask(grid, s.start), coverable)


def test_start_on_random_layout_is_uniform_enough():
    rng = np.random.default_rng(2)
    starts = [random_layout(rng, 3, 3, 0).start for _ in range(900)]
    counts = np.bincount([x + 3 * y for x, y in starts], minlength=9)
    assert counts.min() > 60  # 100 expected per cell


def test_scenario_files_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    scenarios = [random_layout(rng, 9, 9, 5) for _ in range(5)]
    path = tmp_path / "s.jsonl"
    write_scenarios(path, scenarios)
    assert read_scenarios(path) == scenarios
    first = json.loads(path.read_text().splitlines()[0])
    assert set(first) == {"width", "height", "start", "obstacles"}


def test_bad_scenario_file_names_file_and_line(tmp_path):
    path = tmp_path / "bad.jsonl"
    path.write_text('{"width": 9, "height": 9, "start": [0, 0]}\n{"width": 9, "height": 9, "start": [0, 0], "obstacles": [[3, 3], [3, 3]]}\n')
    with pytest.raises(ValueError, match=r"bad.jsonl:2: .*repeats"):
        read_scenarios(path)


def test_too_many_obstacles_is_a_clear_error():
    with pytest.raises(ValueError, match="obstacles must be in 0..7"):
        random_layout(np.random.default_rng(0), 3, 3, 8)
    assert Scenario.from_dict({"width": 3, "height": 3, "start": [1, 1]}).obstacles == ()


def test_a_file_that_is_not_json_lines_says_so_with_file_and_line(tmp_path):
    path = tmp_path / "notes.jsonl"
    path.write_text('{"width": 9, "height": 9, "start": [0, 0]}\n# Shipped models\n')
    with pytest.raises(ValueError, match=r"notes.jsonl:2: not a JSON line .*one JSON value per line"):
        read_scenarios(path)
