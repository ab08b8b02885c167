"""The simulator-side commands as subprocesses: ``scenarios``, ``sim list`` and ``router``."""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Callable

from conftest import REPO_ROOT, RawClient, SimProcess, free_port, unique_id
from covrl.rules.scenarios import Scenario, coverable_mask, read_scenarios


def run_module(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """Run ``python -m covrl.sim_server ARGS`` to completion."""
    return subprocess.run(
        [sys.executable, "-m", "covrl.sim_server", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout
    )


def test_scenarios_are_completable_reproducible_and_the_same_on_stdout_and_in_a_file(tmp_path: Path):
    out = tmp_path / "layouts.jsonl"
    written = run_module("scenarios", "--obstacles", "12", "--count", "20", "--seed", "5", "--size", "8", "--out", str(out))
    assert written.returncode == 0, written.stderr
    assert written.stdout == ""
    printed = run_module("scenarios", "--obstacles", "12", "--count", "20", "--seed", "5", "--size", "8")
    assert printed.stdout == out.read_text()
    scenarios = read_scenarios(out)
    assert len(scenarios) == 20 and len(set(scenarios)) > 1
    for scenario in scenarios:
        assert (scenario.width, scenario.height, len(scenario.obstacles)) == (8, 8, 12)
        obstacles = scenario.obstacle_grid()
        assert coverable_mask(obstacles, scenario.start)[~obstacles].all(), "every free cell is coverable"
    other_seed = run_module("scenarios", "--obstacles", "12", "--count", "20", "--seed", "6", "--size", "8")
    assert other_seed.stdout != printed.stdout
    assert [Scenario.from_dict(json.loads(line)) for line in printed.stdout.splitlines()] == scenarios


def test_scenarios_with_too_many_obstacles_fail_with_a_message():
    result = run_module("scenarios", "--obstacles", "80", "--count", "1", "--seed", "0")
    assert result.returncode == 2
    assert "obstacles" in result.stderr and "Traceback" not in result.stderr


def test_list_shows_each_simulator_and_its_load(start_sim_server: Callable[..., SimProcess]):
    sim = start_sim_server()
    with RawClient(sim.endpoint, sim.sim_id) as client:
        client.create(num_envs=3)
        result = run_module("list", "--connect", sim.endpoint, "--timeout", "1")
    assert result.returncode == 0, result.stderr
    header, row = result.stdout.splitlines()
    assert header.split() == ["ID", "SESSIONS", "ENVS", "STEPS/S"]
    assert row.split()[:3] == [sim.sim_id, "1", "3"]


def test_list_without_simulators_says_how_to_start_one():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    result = run_module("list", "--connect", endpoint, "--timeout", "0.5")
    assert result.returncode == 1  # nothing found
    assert result.stdout == ""
    assert f"covrl sim serve --listen {endpoint}" in result.stderr  # the endpoint given, not the default


def test_router_relays_between_a_simulator_and_a_client():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(
        [sys.executable, "-m", "covrl.sim_server", "router", "--listen", endpoint],
        cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in router.stdout], daemon=True).start()
    sim = None
    try:
        assert lines.get(timeout=30).strip() == f"covrl-router ready on {endpoint}"
        sim = SimProcess(("--connect", endpoint), sim_id=unique_id("sim"))
        # SimProcess listens on its own port too; the client only knows the router.
        sim.wait_ready()
        with RawClient(endpoint, sim.sim_id) as client:
            session = client.create(num_envs=2)["session"]
            assert client.request("reset", {"client": client.client_id, "session": session}).ok
    finally:
        if sim is not None:
            assert sim.stop() == 0, sim.log()
        router.send_signal(signal.SIGINT)
        assert router.wait(timeout=15) == 0
