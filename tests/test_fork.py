"""Zenoh in forked worker processes (issue 14): never a hang.

Zenoh's runtime does not survive ``fork``: a worker forked from a process that had opened a
``SimClient`` (even closed again) used to hang for ever in ``futex_wait``. Now such a worker
fails at once with a message that says to use the ``spawn`` start method, and start methods that
do not fork the Zenoh process (spawn, SB3's default forkserver) work. Each scenario runs in its
own Python process, bounded by a timeout, against a real simulator on loopback.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from conftest import REPO_ROOT

# A worker that hangs would hold the test this long before it fails (a pass takes a few seconds).
SCENARIO_TIMEOUT = 120.0

PRELUDE = """
import sys
from covrl.trainer.remote_env import RemoteCoverageEnv

ENDPOINT = sys.argv[1]


def make():
    return RemoteCoverageEnv(connect=ENDPOINT)


def open_and_close_one():
    env = RemoteCoverageEnv(connect=ENDPOINT)
    env.reset(seed=0)
    env.close()
"""


def run_scenario(tmp_path: Path, endpoint: str, body: str) -> subprocess.CompletedProcess:
    """Run PRELUDE + ``body`` (under ``if __name__ == "__main__":``) as a script; bounded."""
    script = tmp_path / "scenario.py"
    script.write_text(PRELUDE + '\n\nif __name__ == "__main__":\n' + textwrap.indent(textwrap.dedent(body), "    "))
    try:
        return subprocess.run(
            [sys.executable, str(script), endpoint], cwd=REPO_ROOT, capture_output=True, text=True,
            timeout=SCENARIO_TIMEOUT, env={"PYTHONPATH": str(REPO_ROOT), "PATH": str(Path(sys.executable).parent)},
        )
    except subprocess.TimeoutExpired as exc:
        raise AssertionError(f"the scenario hung for {SCENARIO_TIMEOUT:g} s:\n{exc.stdout}\n{exc.stderr}") from None


# Vector envs whose workers are forked from a process that had opened Zenoh (import, call).
# SB3's own default is forkserver where available (a fresh interpreter, no Zenoh inherited: it
# works like spawn); ``fork`` is what hung. gymnasium forks by default on Linux.
FORKING_VECTOR_ENVS = {
    "gymnasium AsyncVectorEnv (default context)": (
        "from gymnasium.vector import AsyncVectorEnv as VectorEnv", "VectorEnv([make, make])"),
    "stable-baselines3 SubprocVecEnv (fork)": (
        "from stable_baselines3.common.vec_env import SubprocVecEnv as VectorEnv",
        'VectorEnv([make, make], start_method="fork")'),
}


@pytest.mark.parametrize("name", list(FORKING_VECTOR_ENVS))
def test_forked_workers_fail_at_once_saying_spawn(sim_server, tmp_path: Path, name: str):
    endpoint, _ = sim_server
    imports, construct = FORKING_VECTOR_ENVS[name]
    result = run_scenario(tmp_path, endpoint, f"""
        {imports}
        open_and_close_one()
        try:
            {construct}
        except Exception as exc:
            print("failed:", type(exc).__name__)
        else:
            print("unexpectedly worked")
    """)
    assert "failed:" in result.stdout, result.stdout + result.stderr
    assert "ForkedProcessError" in result.stderr and "'spawn' start method" in result.stderr, result.stderr


def test_a_client_inherited_by_a_forked_child_refuses_to_send(sim_server, tmp_path: Path):
    endpoint, sim_id = sim_server
    result = run_scenario(tmp_path, endpoint, f"""
        import os
        from covrl.protocol.client import SimClient
        from covrl.protocol.transport import ForkedProcessError
        client = SimClient(ENDPOINT, sim_id={sim_id!r})
        pid = os.fork()
        if pid == 0:
            try:
                client.status()
            except ForkedProcessError as exc:
                print("child refused:", "spawn" in str(exc), flush=True)
            os._exit(0)
        os.waitpid(pid, 0)
        print("parent still works:", client.status()["protocol"] is not None)
        client.close()
    """)
    assert "child refused: True" in result.stdout, result.stdout + result.stderr
    assert "parent still works: True" in result.stdout, result.stdout + result.stderr


def test_spawned_workers_work(sim_server, tmp_path: Path):
    endpoint, _ = sim_server
    result = run_scenario(tmp_path, endpoint, """
        import gymnasium as gym
        open_and_close_one()
        env = gym.vector.AsyncVectorEnv([make, make], context="spawn")
        print("spawn works:", env.reset(seed=0)[0].shape)
        env.close()
    """)
    assert "spawn works: (2, 11)" in result.stdout, result.stdout + result.stderr
