"""The missed-cells diagnostic: hand-built layouts, and the trajectories of a real ``covrl eval``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from covrl.evaluation.episodes import read_trajectories, write_trajectories
from covrl.evaluation.replay import replay
from covrl.rules.scenarios import Scenario, random_layout, write_scenarios
from experiments.missed_cells import failures, main, missed_cells, viewpoint_counts

REPO_ROOT = Path(__file__).resolve().parent.parent
EAST, WEST, NORTH, SOUTH = 0, 1, 2, 3
# The corner (0, 0) walled off by two obstacles: only (0, 0) and (0, 1) can sense it.
POCKET = Scenario(9, 9, (4, 4), ((1, 0), (1, 1)))


def test_viewpoints_count_the_reachable_cells_that_can_sense_a_cell():
    views = viewpoint_counts(POCKET)
    assert views[0, 0] == 2  # indexed [y, x]
    assert views[4, 4] == 9 and views[8, 8] == 4 and views[0, 8] == 4
    assert views[0, 2] == 4  # (1, 0) and (1, 1) are obstacles: (2, 0), (3, 0), (2, 1), (3, 1)


def test_a_failed_episode_names_the_cells_it_left_with_their_viewpoints():
    actions = [WEST, WEST, WEST, WEST, EAST]  # to the west edge and back: most of the grid unseen
    episode = replay(POCKET, actions, max_steps=len(actions)).episode(0, actions)
    assert episode.truncated and not episode.success
    missed = missed_cells(episode, POCKET, "hand")
    assert missed.ended == "cap" and missed.steps == 5
    assert len(missed.cells) == episode.coverable - episode.covered
    assert (0, 0) in missed.cells and missed.viewpoints[missed.cells.index((0, 0))] == 2
    assert (0, 4) not in missed.cells  # the robot stood there


def test_a_trajectory_from_another_layout_is_refused():
    actions = [NORTH] * 3
    episode = replay(POCKET, actions, max_steps=3).episode(0, actions)
    episode.success = True  # as if it came from a layout it covered
    with pytest.raises(ValueError, match="is it from this scenario file"):
        missed_cells(episode, POCKET)


def test_the_failures_of_a_real_evaluation_agree_with_its_recorded_coverage(tmp_path, capsys):
    rng = np.random.default_rng(5)
    scenarios = [random_layout(rng, 9, 9, 5, completable=True) for _ in range(6)]
    scenario_file = tmp_path / "six.jsonl"
    write_scenarios(scenario_file, scenarios)
    command = [
        sys.executable, "-m", "covrl", "eval", "--agent", "frontier", "--scenarios", str(scenario_file),
        "--max-steps", "30", "--trajectories", str(tmp_path / "t.jsonl"),
    ]  # fmt: skip
    done = subprocess.run(command, cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    recorded = read_trajectories(tmp_path / "t.jsonl")
    failed = [e for e in recorded if not e.success]
    assert failed  # 30 steps cannot cover a 9 x 9 grid with 5 obstacles
    found, episodes = failures([tmp_path / "t.jsonl"], scenarios)
    assert episodes == 6 and [m.scenario for m in found] == [e.scenario for e in failed]
    for m, e in zip(found, failed):
        assert len(m.cells) == e.coverable - e.covered and all(1 <= v <= 9 for v in m.viewpoints)

    assert main(["--scenarios", str(scenario_file), str(tmp_path / "t.jsonl"), str(tmp_path / "t.jsonl")]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{2 * len(failed)} failed episodes of 12 in 2 file(s)\nended by: cap {2 * len(failed)}\n")
    assert f"layouts failed in every file: {', '.join(str(e.scenario) for e in failed)}" in out
    left = sorted(len(m.cells) for m in found)
    assert f"cells left by the failed episodes: {left[0]} in {2 * left.count(left[0])}" in out
    assert "| viewpoints | missed cells |" in out


def test_bad_input_names_the_problem(tmp_path, capsys):
    scenario_file = tmp_path / "one.jsonl"
    write_scenarios(scenario_file, [POCKET])
    assert main(["--scenarios", str(scenario_file), str(tmp_path / "missing.jsonl")]) == 2
    assert "missing.jsonl" in capsys.readouterr().err
    actions = [EAST]
    far = replay(POCKET, actions, max_steps=1).episode(3, actions)  # layout 3 of a one-layout file
    write_trajectories(tmp_path / "far.jsonl", [far])
    assert main(["--scenarios", str(scenario_file), str(tmp_path / "far.jsonl")]) == 2
    assert "layout 3 is not in the scenario file (1 layouts)" in capsys.readouterr().err
