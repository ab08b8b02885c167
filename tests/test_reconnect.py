"""``covrl train --reconnect``: a simulator restart does not need the trainer restarted.

The simulator is SIGKILLed mid-run; a new one (same id, same port) lets the run continue to
its last step, and without one the trainer stops as without ``--reconnect``, after the timeout.
"""

from __future__ import annotations

import threading
import time

from test_train_cli import assert_one_line_error, start_covrl_train, wait_for_file

from covrl.agents.checkpoints import read_settings


def _collect(stream, lines: list[str], seen: dict[str, float]) -> None:
    """Keep the lines of ``stream``, and when each one started with a marker was first seen."""
    for line in stream:
        lines.append(line)
        for marker in ("lost simulator ", "reconnected to simulator "):
            if line.startswith(marker):
                seen.setdefault(marker, time.monotonic())


def test_a_restarted_simulator_lets_training_continue(start_sim_server, tmp_path):
    sim = start_sim_server()
    run = tmp_path / "reconnect-run"
    process = start_covrl_train(
        "--algo", "ppo", "--steps", "6000", "--set", "n_steps=256", "batch_size=64", "n_epochs=1",
        "--save-every", "256", "--connect", sim.endpoint, "--sim", sim.sim_id, "--reconnect", "--out", str(run),
    )  # fmt: skip
    lines: list[str] = []
    seen: dict[str, float] = {}
    reader = threading.Thread(
        target=_collect, args=(process.stdout, lines, seen), daemon=True
    )
    reader.start()
    wait_for_file(run / "checkpoints", "step_*.zip", process)
    killed = time.monotonic()
    sim.process.kill()
    sim.process.wait()
    start_sim_server(sim_id=sim.sim_id, endpoint=sim.endpoint)
    restarted = time.monotonic()
    stderr = process.stderr.read()
    process.wait(timeout=120)
    reader.join(timeout=10)
    stdout = "".join(lines)
    assert process.returncode == 0, stdout + stderr
    lost = next(line for line in lines if line.startswith("lost simulator "))
    assert (
        sim.sim_id in lost
        and "checkpoint saved at " in lost
        and f"for a simulator at {sim.endpoint}" in lost
    )
    assert any(
        line.startswith(f"reconnected to simulator {sim.sim_id}") for line in lines
    ), stdout
    settings = read_settings(run / "model.zip")
    assert settings["num_timesteps"] >= 6000
    print(
        f"\nsimulator restarted {restarted - killed:.1f} s after the kill; trainer noticed the loss "
        f"{seen['lost simulator '] - killed:.1f} s and continued training "
        f"{seen['reconnected to simulator '] - killed:.1f} s after the kill"
    )


def test_without_a_simulator_coming_back_it_stops_after_the_timeout(
    start_sim_server, tmp_path
):
    sim = start_sim_server()
    run = tmp_path / "gave-up-run"
    process = start_covrl_train(
        "--algo", "ppo", "--steps", "10000000", "--set", "n_steps=64", "n_epochs=1", "--save-every", "128",
        "--connect", sim.endpoint, "--sim", sim.sim_id, "--reconnect", "--reconnect-timeout", "3", "--out", str(run),
    )  # fmt: skip
    wait_for_file(run / "checkpoints", "step_*.zip", process)
    sim.process.kill()
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == 2, stdout + stderr
    assert f"lost simulator {sim.sim_id}" in stdout and "waiting up to 3 s" in stdout
    assert_one_line_error(stderr, f"lost the simulator {sim.sim_id}", "no simulator came back within 3 s",
                          "resume with: covrl train --resume")  # fmt: skip
