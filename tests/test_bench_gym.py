"""``covrl bench gym`` as a subprocess: its rows, its target and its Markdown section.

Only the shape and the sign of the numbers are checked; benchmarks are never timed tests.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.timeout(240)
def test_gym_suite_reports_the_three_vector_envs_and_the_make_vec_target(tmp_path) -> None:
    out = tmp_path / "bench.md"
    command = [sys.executable, "-m", "covrl", "bench", "gym", "--quick", "--json", "--out", str(out)]
    done = subprocess.run(command, cwd=REPO_ROOT, capture_output=True, text=True, timeout=230)
    assert done.returncode == 0, done.stderr
    results = json.loads(done.stdout)
    rows = results["suites"]["gym"]
    assert [r["kind"] for r in rows] == ["RemoteVecEnv", "make_vec", "SyncVectorEnv"]
    assert all(r["num_envs"] == 16 and r["steps_per_s"] > 0 and r["repeats"] == 1 for r in rows)
    assert rows[0]["over_remote_vec_env"] == 1.0
    target = next(t for t in results["targets"] if t["name"].startswith("16 envs: gymnasium.make_vec"))
    assert target["value"] == rows[1]["over_remote_vec_env"] and target["met"] is not None
    markdown = out.read_text()
    assert "## Gymnasium vector environments" in markdown and "| make_vec | 16 |" in markdown
