"""The local simulator (``protocol.local.LocalSimulator``) lives exactly as long as its process.

It is a child process that must not outlive the process that started it (a trainer killed with
SIGKILL leaves no simulator behind) and must not die before it: Linux ties the death signal to the
thread that forked the child, so a simulator started from a short-lived thread would stop under
its clients as soon as that thread ended.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

from conftest import REPO_ROOT
from covrl.protocol.client import SimClient
from covrl.protocol.local import LocalSimulator


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, dead but not yet reaped, counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_a_simulator_started_from_a_thread_that_ends_keeps_serving():
    started: list[LocalSimulator] = []
    worker = threading.Thread(target=lambda: started.append(LocalSimulator().start()))
    worker.start()
    worker.join()
    sim = started[0]
    try:
        time.sleep(1.0)  # the death signal, if it came, would have stopped it by now
        assert sim.process is not None and sim.process.poll() is None, sim.stderr_text()
        with SimClient(sim.endpoint, sim_id=sim.sim_id) as client:
            assert client.hello["simulator"]["id"] == sim.sim_id
    finally:
        sim.stop()


def test_a_simulator_goes_with_a_parent_killed_by_sigkill():
    # A parent that starts its simulator from a thread, prints the simulator's pid, and waits.
    parent = subprocess.Popen(
        [sys.executable, "-c",
         "import threading, time\n"
         "from covrl.protocol.local import LocalSimulator\n"
         "sims = []\n"
         "t = threading.Thread(target=lambda: sims.append(LocalSimulator().start())); t.start(); t.join()\n"
         "print(sims[0].process.pid, flush=True)\n"
         "time.sleep(600)\n"],
        cwd=REPO_ROOT, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        sim_pid = int(parent.stdout.readline())
        assert _alive(sim_pid)
        parent.kill()
        parent.wait()
        deadline = time.monotonic() + 30
        while _alive(sim_pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(sim_pid), f"the simulator {sim_pid} outlived its SIGKILLed parent"
    finally:
        parent.kill()
        parent.wait()
        if "sim_pid" in locals() and _alive(sim_pid):
            os.kill(sim_pid, 9)


def test_a_forked_child_starts_its_own_simulator():
    # A worker forked after its parent started a simulator (gymnasium's AsyncVectorEnv forks on
    # Linux) has no spawning thread of its own until it needs one; it must not wait on the parent's.
    script = (
        "import os\n"
        "from covrl.protocol.local import LocalSimulator\n"
        "with LocalSimulator():\n"
        "    pass\n"
        "pid = os.fork()\n"
        "if pid == 0:\n"
        "    with LocalSimulator() as sim:\n"
        "        print('child started', sim.sim_id, flush=True)\n"
        "    os._exit(0)\n"
        "print('child exit', os.waitpid(pid, 0)[1], flush=True)\n"
    )
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, capture_output=True, text=True, timeout=90)
    assert done.returncode == 0, done.stderr
    assert "child started local-" in done.stdout and "child exit 0" in done.stdout, done.stdout + done.stderr
