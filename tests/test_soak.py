"""Soak test (issue 12): a legitimate trainer steps its session while hostile clients attack.

The trainer (``SimClient``, 16 environments, random moves, in this process) first steps alone,
then for the whole attack of ``tests/soak_attackers.py`` (another process: fuzzing, the heaviest
accepted session reset in a loop and refused heavy requests, session hogs, ghosts without
tokens or vanishing with open sessions, a rogue queryable forging replies). It must never time
out, every step must be answered by the simulator with the right shapes, and the simulator's
own step count for the session must equal what the trainer sent (nothing lost). The step
latency percentiles, alone and under attack, are printed (``pytest -s``), never asserted:
machines are shared and noisy.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np

from conftest import REPO_ROOT, SimProcess
from covrl.protocol.client import RemoteSession, SimClient

NUM_ENVS = 16
UNLOADED_SECONDS = 3.0
ATTACK_SECONDS = 15.0
RSS_TARGET = 2000 * 1024 * 1024
# Which attackers run (all by default); e.g. COVRL_SOAK_ATTACKERS=heavy to see one kind's effect.
ATTACKER_NAMES = os.environ.get("COVRL_SOAK_ATTACKERS", "fuzz,heavy,hog,ghost,rogue")


def step_for(session: RemoteSession, rng: np.random.Generator, seconds: float) -> list[float]:
    """Step ``session`` with random moves for ``seconds``; return each step's latency in seconds."""
    latencies = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        actions = rng.integers(0, 4, size=NUM_ENVS)
        started = time.perf_counter()
        reply = session.step(actions)
        latencies.append(time.perf_counter() - started)
        assert reply["obs"].shape == (NUM_ENVS, 11) and reply["reward"].shape == (NUM_ENVS,)
    return latencies


def percentiles(latencies: list[float]) -> str:
    """``p50 / p99 / max`` in milliseconds."""
    p50, p99 = np.percentile(latencies, [50, 99]) * 1000
    return f"p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {max(latencies) * 1000:.1f} ms over {len(latencies)} steps"


def test_a_trainer_keeps_stepping_while_hostile_clients_attack(start_sim_server):
    sim: SimProcess = start_sim_server()
    rng = np.random.default_rng(0)
    with SimClient(sim.endpoint, sim_id=sim.sim_id) as trainer:
        session = trainer.create(num_envs=NUM_ENVS, obstacles=5, seed=0)
        session.reset(seed=0)
        alone = step_for(session, rng, UNLOADED_SECONDS)
        attackers = subprocess.Popen(
            [sys.executable, str(REPO_ROOT / "tests" / "soak_attackers.py"), sim.endpoint, sim.sim_id, str(ATTACK_SECONDS), ATTACKER_NAMES],
            cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        try:
            attacked = step_for(session, rng, ATTACK_SECONDS)
            out, err = attackers.communicate(timeout=ATTACK_SECONDS + 60)
        finally:
            if attackers.poll() is None:
                attackers.kill()
                attackers.wait()
        assert attackers.returncode == 0, err[-3000:]
        counts = json.loads(out.strip().splitlines()[-1])
        failed = {name: count for name, count in counts.items() if isinstance(count, str)}
        assert not failed, f"attackers failed to run: {failed}\n{err[-3000:]}"

        # Nothing of the trainer's was lost: the simulator counted every step it sent.
        (entry,) = [e for e in trainer.status()["sessions"] if e["session"] == session.id[:8]]
        assert entry["steps"] == NUM_ENVS * (len(alone) + len(attacked))
        if counts.get("rogue"):
            assert trainer.refused_replies > 0  # the rogue's forged replies were dropped
        rss = int(open(f"/proc/{sim.process.pid}/statm").read().split()[1]) * 4096
        assert rss < RSS_TARGET, f"simulator RSS {rss / 2**20:.0f} MB"
        print(f"\nalone:          {percentiles(alone)}\nunder attack:   {percentiles(attacked)}"
              f"\nattackers: {counts}; forged replies dropped: {trainer.refused_replies}; "
              f"simulator RSS {rss / 2**20:.0f} MB")
