"""Evaluation metrics on hand-built layouts and paths whose answers are known."""

from __future__ import annotations

import pytest

from covrl.evaluation.episodes import Episode
from covrl.evaluation.metrics import episode_metrics, paper_redundancy, redundancy_rate, revisits, summarize
from covrl.rules.bounds import lower_bound
from covrl.rules.scenarios import Scenario

OPEN = Scenario(9, 9, (4, 4), ())


def test_a_path_that_never_returns_has_no_redundancy():
    assert revisits([(0, 0), (1, 0), (2, 0), (2, 1)]) == (0, 4)
    assert redundancy_rate([(0, 0), (1, 0), (2, 0), (2, 1)]) == 0.0


def test_back_and_forth_counts_every_return_to_a_visited_cell():
    # 0,0 -> 1,0 -> 0,0 -> 1,0 -> 2,0: two moves end on visited cells; 3 distinct cells.
    assert revisits([(0, 0), (1, 0), (0, 0), (1, 0), (2, 0)]) == (2, 3)
    assert redundancy_rate([(0, 0), (1, 0), (0, 0), (1, 0), (2, 0)]) == pytest.approx(200 / 3)


def test_moves_off_the_grid_and_collisions_stay_put_and_count_as_redundant():
    assert revisits([(0, 0), (0, 0), (0, 0)]) == (2, 1)
    assert redundancy_rate([(0, 0), (0, 0), (0, 0)]) == 200.0


def test_paper_redundancy_is_steps_over_free_cells_minus_one():
    assert paper_redundancy(152, 76) == pytest.approx(100.0)
    assert paper_redundancy(38, 76) == pytest.approx(-50.0)


def test_lower_bound_on_the_open_grid_from_an_inner_start_is_25():
    # 80 cells to cover; the first step uncovers at most 8, every later one at most 3: 1 + ceil(72/3).
    assert lower_bound(OPEN) == 25


def test_lower_bound_from_a_corner_counts_the_smaller_first_window():
    # From (0, 0) the first step uncovers at most 5 cells (window of (1, 0) or (0, 1)): 1 + ceil(75/3).
    assert lower_bound(Scenario(9, 9, (0, 0), ())) == 26


def test_lower_bound_with_the_window_covered_at_reset_is_ceil_remaining_over_3():
    # 81 - 9 = 72 cells left, at most 3 per step.
    assert lower_bound(OPEN, "window") == 24


def test_lower_bound_counts_only_coverable_cells():
    # (8, 8)'s window is walled off by obstacles at (6,6..8), (7,6), (8,6): the cells behind them
    # at (7,7), (7,8), (8,7), (8,8) can never be covered from (0, 0).
    walls = ((6, 6), (6, 7), (6, 8), (7, 6), (8, 6))
    scenario = Scenario(9, 9, (0, 0), walls)
    free = 81 - len(walls)
    coverable = free - 4
    assert lower_bound(scenario) == 1 + -(-(coverable - 1 - 5) // 3)


def test_lower_bound_is_one_step_when_nothing_or_little_is_left_to_cover():
    tiny = Scenario(2, 2, (0, 0), ((1, 1),))
    assert lower_bound(tiny, "window") == 1  # covered at reset, but an episode ends on a step
    assert lower_bound(tiny) == 1  # two free neighbours are still uncovered: one step covers them


def make_episode(scenario: int, positions, success=True, collided=False, covered=81, coverable=81) -> Episode:
    return Episode(
        scenario=scenario,
        positions=list(positions),
        actions=[0] * (len(positions) - 1),
        collided=collided,
        success=success,
        steps=len(positions) - 1,
        covered_start=1,
        covered=covered,
        coverable=coverable,
    )


def test_episode_metrics_of_a_known_episode():
    episode = make_episode(0, [(4, 4), (5, 4), (4, 4)], success=False, covered=15, coverable=60)
    scenario = Scenario(9, 9, (4, 4), tuple((x, 0) for x in range(9)) + tuple((x, 8) for x in range(3)))
    m = episode_metrics(episode, scenario)
    assert m.coverage == pytest.approx(25.0)
    assert m.redundancy == pytest.approx(50.0)  # one return to (4, 4), two distinct cells
    assert m.free_cells == 69
    assert m.paper_redundancy == pytest.approx(100 * (2 - 69) / 69)
    assert not m.success and m.steps == 2


def test_a_collision_is_never_a_success():
    m = episode_metrics(make_episode(0, [(4, 4), (4, 4)], success=True, collided=True), OPEN)
    assert not m.success and m.collided


def test_summary_counts_failures_in_mean_steps_and_only_successes_in_best_and_ratio():
    metrics = [
        episode_metrics(make_episode(0, [(4, 4)] + [(4, 4)] * 30), OPEN),  # success, 30 steps
        episode_metrics(make_episode(1, [(4, 4)] + [(4, 4)] * 26), OPEN),  # success, 26 steps
        episode_metrics(make_episode(2, [(4, 4)] + [(4, 4)] * 4, success=False, covered=40), OPEN),  # failure, 4 steps
    ]
    row = summarize("agent", metrics)
    assert row.episodes == 3
    assert row.success == pytest.approx(200 / 3)
    assert row.mean_steps == pytest.approx(20.0)
    assert row.best == 26  # not 4: the short episode failed
    assert row.steps_over_bound == pytest.approx((30 / 25 + 26 / 25) / 2)
    assert row.coverage == pytest.approx((100 + 100 + 100 * 40 / 81) / 3)
    assert row.mean_lower_bound == 25
    assert row.collisions == 0


def test_summary_without_a_success_has_no_best_episode():
    row = summarize("random", [episode_metrics(make_episode(0, [(4, 4), (5, 4)], success=False, covered=9), OPEN)])
    assert row.success == 0 and row.best is None and row.steps_over_bound is None
