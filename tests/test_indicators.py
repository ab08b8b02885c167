"""The success rates that a mean return and a mean length allow, checked on real episodes of the world."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import REPO_ROOT
from covrl.agents.batch import make_agent
from covrl.evaluation.indicators import success_bounds
from covrl.evaluation.runner import evaluate
from covrl.rules.scenarios import read_scenarios
from covrl.sim_server.in_process import InProcessSession

SCENARIOS = REPO_ROOT / "scenarios"


def _episodes(agent: str, scenario_file: str, max_steps: int = 500) -> list:
    scenarios = read_scenarios(SCENARIOS / scenario_file)
    return evaluate(lambda s: InProcessSession(**s), make_agent(agent, seed=0), scenarios, max_steps=max_steps).episodes


def _bounds_hold(episodes: list, to_cover: int, shortest: int, max_steps: int = 500, collisions: bool = True) -> tuple:
    success = np.mean([e.success for e in episodes])
    bounds = success_bounds(
        float(np.mean([e.ret for e in episodes])), float(np.mean([e.steps for e in episodes])), to_cover, shortest,
        max_steps=max_steps, collisions=collisions,
    )  # fmt: skip
    assert bounds.feasible
    assert bounds.low - 1e-9 <= success <= bounds.high + 1e-9, (success, bounds)
    return success, bounds


def test_the_bounds_hold_the_true_success_rate_of_real_episodes():
    # The open grid (no collisions): a random walk covers about half the layouts in 500 steps, the
    # planner all of them, quickly; a mix of the two lies in between.
    walk = _episodes("random", "open-100.jsonl")
    planner = _episodes("rollout", "open-100.jsonl")
    walk_rate, walk_bounds = _bounds_hold(walk, 80, 25, collisions=False)
    assert 0.2 < walk_rate < 0.9 and 0 < walk_bounds.low and walk_bounds.high < 1  # informative both ways
    assert _bounds_hold(planner, 80, 25, collisions=False)[0] == 1.0
    _bounds_hold(walk[:60] + planner[:40], 80, 25, collisions=False)
    # Five obstacles: the walk collides; 75 cells to cover after the start on every layout of the set.
    _bounds_hold(_episodes("random", "obstacles5-100.jsonl"), 75, 24)
    _bounds_hold(_episodes("rollout", "obstacles5-100.jsonl") + walk[:50], (75, 80), 24)  # two grids
    # A shorter cap: the walk's episodes are cut at 60 steps, and the bounds know the cap.
    capped = _episodes("random", "open-100.jsonl", max_steps=60)
    assert _bounds_hold(capped, 80, 25, max_steps=60, collisions=False)[0] < 0.1


def test_means_that_no_mix_of_episodes_has_are_reported_as_infeasible():
    # Without collisions the return plus 0.09 per step is never below 0.
    assert not success_bounds(-20.0, 100.0, 80, 25, collisions=False).feasible
    # A mean length of 100 with at most a few successes needs episodes longer than the cap's mix allows.
    assert not success_bounds(-7.31, 149.37, 80, 25, collisions=False).feasible
    # The same means with a cap of 200 are possible.
    assert success_bounds(-7.31, 149.37, 80, 25, max_steps=200, collisions=False).feasible


@pytest.mark.parametrize(
    "args, fragment",
    [
        ((float("nan"), 100.0, 80, 25), "finite"),
        ((1.0, 0.0, 80, 25), "mean_length positive"),
        ((1.0, 100.0, 0, 25), "1 <= to_cover"),
        ((1.0, 100.0, 80, 600), "shortest_success <= max_steps"),
    ],
)
def test_bad_arguments_name_the_problem(args, fragment):
    with pytest.raises(ValueError, match=fragment):
        success_bounds(*args)


def test_every_shipped_model_trained_on_means_the_paper_reward_allows_and_the_paper_a2c_rows_need_a_shorter_cap():
    from experiments.paper_indicators import covrl_table, feasible_caps

    rows = covrl_table()[2:]
    assert len(rows) >= 10 and not [row for row in rows if "impossible" in row]  # covrl's own logs are consistent
    caps = feasible_caps(-7.31, 149.37, 0)  # Table 3, A2C 500k
    assert caps and 200 in caps and 500 not in caps


def test_checkpoint_bounds_apply_only_to_the_paper_grid_with_random_obstacles():
    from covrl.evaluation.indicators import checkpoint_success_bounds, paper_success_bounds

    training = {"ep_rew_mean": 4.0, "ep_len_mean": 140.0}
    paper = {"env": {"width": 9, "height": 9, "obstacles": 5, "max_steps": 200}, "training": training}
    assert checkpoint_success_bounds(paper) == paper_success_bounds(4.0, 140.0, 5, 200)  # its own cap, not 500
    assert checkpoint_success_bounds({**paper, "env": {"obstacles": 0}}) == paper_success_bounds(4.0, 140.0, 0, 500)
    for env in ({"width": 16, "height": 16, "obstacles": 5}, {"obstacles": 7}, {"obstacles": [0.06]},
                {"obstacles": 5, "scenarios": "pool.jsonl"}):  # fmt: skip
        assert checkpoint_success_bounds({"env": env, "training": training}) is None, env
    assert checkpoint_success_bounds({"env": {"obstacles": 5}, "training": None}) is None
