"""``covrl bench`` as a subprocess: the JSON it prints has the documented structure.

Only the shape and the sign of the numbers are checked; benchmarks are never timed tests.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
LATENCY_KEYS = {"p50_us", "p99_us", "steps_per_s", "repeats", "calls"}


def run_bench(*args: str) -> dict[str, Any]:
    """Run ``python -m covrl bench <args> --quick --json`` and return the parsed JSON."""
    command = [sys.executable, "-m", "covrl", "bench", *args, "--quick", "--json"]
    done = subprocess.run(command, cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def assert_latency_figures(figures: dict[str, Any]) -> None:
    """A :func:`covrl.benchmarks.timing.summarise` dict: the keys, every number positive, p99 >= p50."""
    assert set(figures) == LATENCY_KEYS
    assert all(figures[key] > 0 for key in LATENCY_KEYS)
    assert figures["p99_us"] >= figures["p50_us"]


def assert_common(results: dict[str, Any], suite: str) -> None:
    assert results["quick"] is True
    assert results["command"] == f"covrl bench {suite} --quick"
    machine = results["machine"]
    assert machine["cores"] >= 1 and machine["cpu"]
    assert {"numpy", "zenoh", "torch", "msgpack"} <= set(machine["packages"])
    assert list(results["suites"]) == [suite]
    assert [t["name"] for t in results["targets"]]  # every target listed, measured or not


def test_sim_suite_json() -> None:
    results = run_bench("sim")
    assert_common(results, "sim")
    rows = results["suites"]["sim"]
    nine = {(9, o, n) for o in (0, 5) for n in (1, 16, 64, 256)}
    assert {(r["size"], r["obstacles"], r["num_envs"]) for r in rows} == nine | {(16, 32, 1), (32, 123, 1)}  # quick: 1 env on large grids
    for row in rows:
        assert_latency_figures({k: v for k, v in row.items() if k in LATENCY_KEYS})
    assert all(t["met"] is None for t in results["targets"])  # no channel or train suite ran


@pytest.mark.timeout(120)
def test_channel_suite_json() -> None:
    results = run_bench("channel")
    assert_common(results, "channel")
    rows = results["suites"]["channel"]
    assert [r["num_envs"] for r in rows] == [1, 16, 64, 256]
    for row in rows:
        assert row["payload_bytes"] > 0
        for kind in ("echo", "remote", "in_process"):
            assert_latency_figures(row[kind])
        assert set(row["ratios"]) == {"remote_p50_over_echo_p50", "remote_over_in_process_steps"}
        assert all(value > 0 for value in row["ratios"].values())
    measured = {t["name"]: t for t in results["targets"]}
    assert measured["1 env: remote step p50 / raw echo p50"]["met"] in (True, False)
    assert measured["64 envs: remote / in-process env-steps/s"]["value"] > 0


def test_exp1_suite_json_and_report(tmp_path: Path) -> None:
    out = tmp_path / "bench.md"
    command = [sys.executable, "-m", "covrl", "bench", "exp1", "--quick", "--json", "--out", str(out)]
    done = subprocess.run(command, cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    results = json.loads(done.stdout)
    assert list(results["suites"]) == ["exp1"]
    (row,) = results["suites"]["exp1"]
    assert row["steps"] == 128 and row["obstacles"] == 0 and row["compiled"] is False  # quick: SB3's own update
    for kind in ("lookahead", "in_process"):
        assert row[kind]["timesteps"] == 128  # two rollouts of 64 steps, one environment
        assert 0 < row[kind]["rollout_seconds"] <= row[kind]["seconds"]
        assert row[kind]["fps"] == pytest.approx(128 / row[kind]["seconds"])
    assert row["ratio"] == pytest.approx(row["lookahead"]["seconds"] / row["in_process"]["seconds"])
    measured = {t["name"]: t for t in results["targets"]}
    assert measured["Exp 1 (PPO, 500k steps) wall time: through Zenoh / in-process"]["value"] == pytest.approx(row["ratio"])
    markdown = out.read_text()
    assert "## The paper's Exp 1, whole" in markdown and "one environment, 128 steps" in markdown
    assert "| through Zenoh, lookahead |" in markdown and "| in-process |" in markdown


def test_teacher_suite_json_and_report(tmp_path: Path) -> None:
    out = tmp_path / "bench.md"
    command = [sys.executable, "-m", "covrl", "bench", "teacher", "--quick", "--json", "--out", str(out)]
    done = subprocess.run(command, cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr  # the suite itself fails when a pool labels differently
    results = json.loads(done.stdout)
    assert results["command"] == "covrl bench teacher --quick --out bench.md" and list(results["suites"]) == ["teacher"]
    rows = results["suites"]["teacher"]
    assert [(r["lookahead"], r["processes"]) for r in rows] == [(1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2)]
    assert all(r["states"] == 2 * 16 * 4 and r["ms_per_state"] > 0 for r in rows)  # quick: 4 steps of 16 robots per size
    assert rows[0]["speedup"] == pytest.approx(1.0)
    markdown = out.read_text()
    assert "## The imitation teacher's labelling" in markdown and "| 2 | this process |" in markdown
