"""``covrl watch``: the live view drawn from a real simulator's step stream."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from covrl.evaluation.watch import format_frame, pick_row
from covrl.protocol.client import SimClient
from covrl.sim_server.settings import WorldSettings
from covrl.sim_server.world import CoverageWorld

REPO_ROOT = Path(__file__).resolve().parent.parent


def test_format_frame_draws_north_up_with_the_robot_and_counts():
    scenario = {"width": 4, "height": 3, "start": [0, 0], "obstacles": [[1, 1], [3, 2]]}
    world = CoverageWorld(WorldSettings.from_dict({"scenarios": [scenario]}))
    world.reset()
    world.step(np.array([2]))  # north to (0, 1); the rays have met (1, 1), not (3, 2)
    frame = {"stream": "0123456789abcdef", "seq": 7, **world.frame("step")}
    text = format_frame(frame, pick_row(frame, 0))
    header, *rows = text.splitlines()
    assert header.startswith("stream 0123456789abcdef  env 0")
    assert "env 0" in header and "frame 7 (step)" in header and "step 1" in header
    assert f"covered {int(world.covered[0])}/{int(world.coverable[0])}" in header
    assert rows == [
        ": : . +",  # y = 2: covered (0,2), (1,2); (3,2) an obstacle not yet sensed
        "@ # . .",  # y = 1: the robot at (0,1), the sensed obstacle (1,1)
        ": : . .",  # y = 0
    ]
    assert pick_row(frame, 5) is None


def _watch_while_stepping(command: list[str], step) -> subprocess.CompletedProcess:
    """Run ``covrl watch`` (``command``) and call ``step()`` until it exits; its finished process."""
    watcher = subprocess.Popen(command, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        # Frames are published only once the watcher's subscription has reached the simulator.
        while watcher.poll() is None and time.monotonic() < deadline:
            step()
            time.sleep(0.02)
        out, err = watcher.communicate(timeout=30)
    finally:
        if watcher.poll() is None:
            watcher.kill()
            watcher.wait()
    return subprocess.CompletedProcess(command, watcher.returncode, out, err)


def test_watch_draws_frames_of_a_stepping_session_and_exits_after_n(sim_server):
    endpoint, sim_id = sim_server
    command = [sys.executable, "-m", "covrl", "watch", "--connect", endpoint, "--frames", "3", "--timeout", "60", "--plain"]
    with SimClient(endpoint, sim_id=sim_id) as client:
        session = client.create(num_envs=2, obstacles=3, seed=4)
        session.reset()
        done = _watch_while_stepping(command, lambda: session.step(np.array([0, 2])))
    out, err = done.stdout, done.stderr
    assert done.returncode == 0, err
    assert f"covrl/sim/{sim_id}/stream/*" in err
    headers = [line for line in out.splitlines() if line.startswith("stream ")]
    assert len(headers) == 3
    assert all(f"stream {session.stream}  env 0" in line for line in headers)
    assert session.id not in out + err  # the session id is a secret; the stream id is not
    grid_lines = [line for line in out.splitlines() if line and not line.startswith("stream ")]
    assert len(grid_lines) == 3 * 9 and sum(line.count("@") for line in grid_lines) == 3


def test_watch_one_stream_by_its_id(sim_server):
    endpoint, sim_id = sim_server
    with SimClient(endpoint, sim_id=sim_id) as client:
        other = client.create(num_envs=1, seed=1)
        watched = client.create(num_envs=1, seed=2)
        assert watched.stream and watched.stream != other.stream
        command = [sys.executable, "-m", "covrl", "watch", "--connect", endpoint, "--sim", sim_id,
                   "--stream", watched.stream, "--frames", "2", "--timeout", "60", "--plain"]  # fmt: skip
        other.reset()
        watched.reset()

        def step_both() -> None:
            other.step(np.array([0]))
            watched.step(np.array([2]))

        done = _watch_while_stepping(command, step_both)
    assert done.returncode == 0, done.stderr
    assert f"covrl/sim/{sim_id}/stream/{watched.stream}" in done.stderr
    headers = [line for line in done.stdout.splitlines() if line.startswith("stream ")]
    assert len(headers) == 2 and all(line.startswith(f"stream {watched.stream}  ") for line in headers)


def test_watch_refuses_the_old_session_option():
    done = subprocess.run([sys.executable, "-m", "covrl", "watch", "--session", "0" * 32, "--frames", "1"],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 2
    assert "--stream" in done.stderr and "secret" in done.stderr


def test_watch_without_a_simulator_says_how_to_start_one(tmp_path):
    from conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    done = subprocess.run([sys.executable, "-m", "covrl", "watch", "--connect", endpoint, "--frames", "1"],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 2
    assert "covrl sim serve --listen" in done.stderr
