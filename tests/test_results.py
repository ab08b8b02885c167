"""``covrl results`` writes RESULTS.md with one table per scenario set, beside the paper's rows."""

from __future__ import annotations

import subprocess
import sys

from sim_server.layouts import read_scenarios, write_scenarios
from evaluation.results import SETS

from conftest import REPO_ROOT


def test_results_tables_for_every_set(tmp_path):
    scenarios = tmp_path / "scenarios"
    scenarios.mkdir()
    for scenario_set in SETS:  # the first three layouts of each repository set
        write_scenarios(scenarios / scenario_set.file, read_scenarios(REPO_ROOT / "scenarios" / scenario_set.file)[:3])
    (tmp_path / "models").mkdir()
    out = tmp_path / "RESULTS.md"
    done = subprocess.run(
        [sys.executable, "-m", "covrl", "results", "--models", str(tmp_path / "models"), "--scenarios", str(scenarios),
         "--out", str(out), "--figures", str(tmp_path / "figures")],
        capture_output=True, text=True, timeout=180, cwd=REPO_ROOT,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    text = out.read_text()
    for scenario_set in SETS:
        assert f"## {scenario_set.title}" in text
    assert text.count("| rollout | 3 | 100.0 |") == 3  # the planner covers every layout
    assert "PPO 40M: 99 / 104.78" in text
