"""Faults, with real processes on loopback: simulators and trainers that die or freeze.

- A simulator killed (SIGKILL) is noticed by its clients through its liveliness token, with
  or without a router in between; one that freezes (SIGSTOP: no FIN, like a host that vanished)
  is noticed once its Zenoh lease expires, so detection is bounded by the lease.
- ``covrl train`` losing its simulator saves a checkpoint and stops with the command that
  resumes the run, and that command works against a restarted simulator.
- A trainer killed with SIGKILL has its sessions freed on the simulator (seen in ``status``).

Simulators that only listen are ``python -m covrl.sim_server serve`` processes (the ``start_sim_server``
fixture); ``covrl sim serve`` connects one to a router.

Detection times are printed as ``measured: ...`` lines (``pytest -s`` shows them); the tests
do not assert on them, only that detection happens.
"""

from __future__ import annotations

import json
import shlex
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import SimProcess, unique_id
from deploy_helpers import (  # noqa: F401  (fixtures)
    DEPLOY_ZENOH,
    CovrlProcess,
    covrl_process,
    start_router,
    start_sim,
    wait_until,
)
from covrl.protocol.client import SimClient
from covrl.protocol.errors import SimulatorLost

# A lease short enough for a quick test: a frozen peer is dropped after about this long.
TEST_LEASE_MS = 1000
# How long a trainer may take to notice, save and exit; generous, not a measurement.
TRAINER_EXIT_TIMEOUT = 60.0
# A small PPO run: short rollouts so that training steps the simulator within a second.
TRAIN_ARGS = ("--algo", "ppo", "--n-envs", "2", "--set", "n_steps=64", "--seed", "0")


def measured(what: str, seconds: float) -> None:
    """Print one measurement (shown with ``pytest -s``)."""
    print(f"\nmeasured: {what}: {seconds * 1000:.0f} ms")


def kill_and_time_until_lost(process: CovrlProcess | SimProcess, client: SimClient, signum: int) -> float:
    """Send ``signum`` to ``process`` and return the seconds until ``client`` marks itself lost."""
    started = time.monotonic()
    process.process.send_signal(signum)
    wait_until(lambda: client.lost, f"the client to notice the simulator's {signal.Signals(signum).name}", timeout=30)
    return time.monotonic() - started


def assert_lost_on_request(client: SimClient, session) -> None:
    with pytest.raises(SimulatorLost) as caught:
        session.step(np.zeros(session.num_envs, dtype=np.int64))
    assert "covrl sim serve" in caught.value.message  # says how to start one again


# ---------------------------------------------------------------------- simulator faults


def test_killed_simulator_is_noticed(start_sim_server):
    sim = start_sim_server()
    with SimClient(sim.endpoint, sim_id=sim.sim_id) as client:
        session = client.create()
        session.reset()
        measured("SIGKILLed simulator, direct connection, noticed by its client after",
                 kill_and_time_until_lost(sim, client, signal.SIGKILL))
        assert_lost_on_request(client, session)


def test_killed_simulator_is_noticed_through_a_router(covrl_process):
    _, router_endpoint = start_router(covrl_process)
    sim_id = unique_id("sim")
    sim = start_sim(covrl_process, sim_id, "--zenoh-config", str(DEPLOY_ZENOH / "client.json5"), "--connect", router_endpoint)
    with SimClient(router_endpoint, sim_id=sim_id) as client:
        session = client.create()
        session.reset()
        measured("SIGKILLed simulator behind a router, noticed by its client after",
                 kill_and_time_until_lost(sim, client, signal.SIGKILL))
        assert_lost_on_request(client, session)


def test_frozen_simulator_is_noticed_when_its_lease_expires(start_sim_server, tmp_path: Path):
    """SIGSTOP keeps the TCP connection open: only the Zenoh lease can tell the peer is gone."""
    config = tmp_path / "lease.json5"
    config.write_text(json.dumps({"transport": {"link": {"tx": {"lease": TEST_LEASE_MS}}}}))
    sim = start_sim_server("--zenoh-config", str(config))
    with SimClient(sim.endpoint, sim_id=sim.sim_id) as client:
        session = client.create()
        session.reset()
        took = kill_and_time_until_lost(sim, client, signal.SIGSTOP)
        measured(f"SIGSTOPped simulator with a {TEST_LEASE_MS} ms lease, noticed by its client after", took)
        assert_lost_on_request(client, session)
        # Thaw it before the client closes: closing Zenoh while a reconnection to a frozen
        # peer hangs in its handshake takes Zenoh's 10 s close timeout.
        sim.process.send_signal(signal.SIGCONT)


# ---------------------------------------------------------------------- the trainer's side


def wait_for_training(observer: SimClient, min_steps: int = 64) -> dict:
    """Wait until one session on the observer's simulator has stepped ``min_steps`` times; return it."""
    def training_session():
        sessions = observer.status()["sessions"]
        return next((s for s in sessions if s["steps"] >= min_steps), None)

    return wait_until(training_session, "the trainer to step its session", timeout=60, interval=0.1)


def test_trainer_saves_and_prints_the_resume_command_when_its_simulator_dies(start_sim_server, covrl_process, tmp_path: Path):
    sim = start_sim_server()
    sim_id, endpoint = sim.sim_id, sim.endpoint
    run = tmp_path / "run"
    trainer = covrl_process("train", "--connect", endpoint, "--sim", sim_id, "--steps", "1000000",
                            "--out", str(run), *TRAIN_ARGS, ready=None)
    with SimClient(endpoint, sim_id=sim_id) as observer:
        wait_for_training(observer)
    killed = time.monotonic()
    sim.process.send_signal(signal.SIGKILL)
    code = trainer.wait(TRAINER_EXIT_TIMEOUT)
    measured("simulator SIGKILLed under covrl train: trainer saved and exited after", time.monotonic() - killed)

    assert code == 2, trainer.output()
    message = trainer.log()
    assert f"lost the simulator {sim_id}" in message, trainer.output()
    checkpoint = Path(message.split("checkpoint saved to ", 1)[1].split(";", 1)[0])
    assert checkpoint.is_file() and checkpoint.parent == run / "checkpoints", message
    command = shlex.split(message.split("resume with: ", 1)[1].splitlines()[0])
    assert command[:4] == ["covrl", "train", "--resume", str(checkpoint)], command

    # The printed command resumes the run once the simulator is back (shortened to a few steps).
    start_sim_server(sim_id=sim_id, endpoint=endpoint)
    done_at = int(checkpoint.stem.rsplit("_", 1)[-1]) + 128
    command[command.index("--steps") + 1] = str(done_at)
    resumed = covrl_process(*command[1:], ready=None)
    assert resumed.wait(TRAINER_EXIT_TIMEOUT) == 0, resumed.output()
    assert (run / "model.zip").is_file()


def test_killed_trainer_has_its_sessions_freed(start_sim_server, covrl_process, tmp_path: Path):
    sim = start_sim_server()
    sim_id, endpoint = sim.sim_id, sim.endpoint
    trainer = covrl_process("train", "--connect", endpoint, "--sim", sim_id, "--steps", "1000000",
                            "--out", str(tmp_path / "run"), *TRAIN_ARGS, ready=None)
    with SimClient(endpoint, sim_id=sim_id) as observer:
        wait_for_training(observer)
        killed = time.monotonic()
        trainer.process.send_signal(signal.SIGKILL)
        wait_until(lambda: observer.status()["load"]["sessions"] == 0, "the simulator to free the trainer's session", timeout=30)
        measured("covrl train SIGKILLed: its session freed on the simulator after", time.monotonic() - killed)
        assert observer.status()["load"]["envs"] == 0
