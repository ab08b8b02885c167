"""``covrl train`` as a user runs it: subprocesses, real simulators, real Zenoh on loopback.

Runs are a few thousand steps at most; long runs (``--steps 10000000``) are only ever
interrupted or cut off by killing their simulator once a first checkpoint exists.
"""

from __future__ import annotations

import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from conftest import REPO_ROOT, free_port, unique_id
from deploy_helpers import DEPLOY_ZENOH, covrl_process, start_router, start_sim  # noqa: F401  (fixture)
from covrl.agents.checkpoints import load_policy, read_settings
from covrl.protocol.codec import encode
from covrl.protocol.keys import rpc_queryable, sim_token
from covrl.protocol.transport import open_zenoh
from covrl.rules.scenarios import Scenario, write_scenarios

TRAIN = [sys.executable, "-m", "covrl", "train"]
RUN_TIMEOUT = 120


def covrl_train(*args: str, timeout: float = RUN_TIMEOUT) -> subprocess.CompletedProcess:
    """Run ``covrl train ARGS`` to completion and return the finished process (text output)."""
    return subprocess.run([*TRAIN, *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout)


def _as_foreground() -> None:
    """In the child: take Ctrl-C's default action, as a trainer run from a terminal does.

    A test suite started in the background of a non-interactive shell (as CI may be) inherits an
    ignored SIGINT, and so would the trainer: it would never see the test's Ctrl-C.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start_covrl_train(*args: str) -> subprocess.Popen:
    """Start ``covrl train ARGS`` in the background (text output on pipes)."""
    return subprocess.Popen(
        [*TRAIN, *args], cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_as_foreground
    )


def communicate(process: subprocess.Popen, timeout: float = 60) -> tuple[str, str]:
    """``process.communicate(timeout)``; on a timeout, fail with the stuck trainer's thread stacks."""
    try:
        return process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGUSR1)  # covrl train dumps its threads' stacks (faulthandler)
        time.sleep(2)
        process.kill()
        out, err = process.communicate()
        raise AssertionError(f"covrl train did not end within {timeout} s; its output:\n{out[-3000:]}\n{err[-6000:]}") from None


def wait_for_file(pattern_dir: Path, pattern: str, process: subprocess.Popen, timeout: float = RUN_TIMEOUT) -> Path:
    """Wait until a file matching ``pattern`` appears in ``pattern_dir`` while ``process`` runs."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = sorted(pattern_dir.glob(pattern))
        if found:
            return found[0]
        if process.poll() is not None:
            out, err = process.communicate()
            raise AssertionError(f"covrl train exited with {process.returncode} early:\n{out}\n{err}")
        time.sleep(0.1)
    process.kill()
    raise AssertionError(f"no {pattern} in {pattern_dir} after {timeout} s")


def command_lines() -> list[str]:
    """The command lines of the processes running on this machine (Linux ``/proc``)."""
    lines = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            lines.append(cmdline.read_bytes().replace(b"\0", b" ").decode(errors="replace"))
        except OSError:  # gone meanwhile
            pass
    return lines


def assert_one_line_error(result_stderr: str, *fragments: str) -> None:
    """The user-facing error: no traceback, one ``covrl train: error:`` line containing ``fragments``."""
    assert "Traceback" not in result_stderr, result_stderr
    lines = [line for line in result_stderr.splitlines() if line.startswith("covrl train:")]
    assert len(lines) == 1, result_stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def test_ppo_run_with_a_local_simulator_then_resume(tmp_path):
    run = tmp_path / "ppo-run"
    result = covrl_train(
        "--algo", "ppo", "--steps", "1536", "--n-envs", "2", "--set", "n_steps=128", "n_epochs=2",
        "learning_rate=lin_3e-4", "--save-every", "512", "--seed", "1", "--out", str(run),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "started local simulator local-" in result.stdout and str(run / "model.zip") in result.stdout
    assert "(step_000000512.zip, step_000001024.zip, step_000001536.zip)" in result.stdout  # the last one once
    assert (run / "settings.json").is_file() and list((run / "tb").glob("events.out.tfevents.*"))
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert names == ["step_000000512.zip", "step_000001024.zip", "step_000001536.zip"]

    model, settings = load_policy(run / "model.zip", device="cpu")
    assert model.num_timesteps == 1536 and settings["algo"] == "ppo"
    assert settings["env"]["obstacles"] == 0 and settings["env"]["observation"] == "paper"
    assert settings["hyperparams"]["n_steps"] == 128 and settings["hyperparams"]["vf_coef"] == 0.05
    assert model.n_steps == 128 and model.vf_coef == 0.05
    assert settings["hyperparams"]["learning_rate"] == "lin_3e-4" and model.lr_schedule(0.5) == pytest.approx(1.5e-4)

    first = read_settings(run / "checkpoints" / "step_000001536.zip")
    assert first["train_seconds"] > 0 and first["training"]["ep_len_mean"] > 0  # RESULTS.md's columns
    resumed = covrl_train("--resume", str(run / "checkpoints" / "step_000001536.zip"), "--steps", "2048")
    assert resumed.returncode == 0, resumed.stderr
    assert read_settings(run / "model.zip")["num_timesteps"] == 2048
    assert read_settings(run / "model.zip")["train_seconds"] > first["train_seconds"]  # adds up over resumes
    assert read_settings(run / "model.zip")["seed"] == 1  # the run's seed, not forgotten by the resume
    assert (run / "checkpoints" / "step_000002048.zip").is_file()
    assert len(list((run / "tb").glob("events.out.tfevents.*"))) == 2  # same run directory, continued


def test_a_run_trains_on_the_layouts_of_a_scenario_file_and_keeps_them_when_resumed(tmp_path):
    # One layout whose start is walled into a corner: its episodes end within a few moves (covered
    # or collided), where a random 9 x 9 layout's last hundreds of steps.
    pocket = Scenario(9, 9, start=(0, 0), obstacles=((2, 0), (1, 1), (0, 2)))
    write_scenarios(tmp_path / "pocket.jsonl", [pocket])
    run = tmp_path / "pool-run"
    result = covrl_train(
        "--algo", "ppo", "--scenarios", str(tmp_path / "pocket.jsonl"), "--steps", "512", "--n-envs", "2",
        "--set", "n_steps=128", "n_epochs=1", "--save-every", "512", "--seed", "0", "--out", str(run),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "1 layout(s) from --scenarios" in result.stdout
    settings = read_settings(run / "checkpoints" / "step_000000512.zip")
    assert settings["env"]["scenarios"] == [pocket.to_dict()]
    assert 0 < settings["training"]["ep_len_mean"] < 30

    mixed = tmp_path / "mixed.jsonl"
    write_scenarios(mixed, [pocket, Scenario(16, 16, start=(0, 0), obstacles=())])
    refused = covrl_train("--algo", "ppo", "--scenarios", str(mixed), "--out", str(tmp_path / "never"))
    assert refused.returncode == 2 and not (tmp_path / "never").exists()
    assert_one_line_error(refused.stderr, "layout 2 is 16x16, the first 9x9")

    again = covrl_train("--resume", str(run / "checkpoints" / "step_000000512.zip"), "--scenarios", "other.jsonl")
    assert again.returncode == 2
    assert_one_line_error(again.stderr, "--scenarios cannot change a resumed run")
    resumed = covrl_train("--resume", str(run / "checkpoints" / "step_000000512.zip"), "--steps", "1024")
    assert resumed.returncode == 0, resumed.stderr
    settings = read_settings(run / "checkpoints" / "step_000001024.zip")
    assert settings["env"]["scenarios"] == [pocket.to_dict()] and 0 < settings["training"]["ep_len_mean"] < 30


def test_max_steps_caps_the_training_episodes_and_a_resumed_run_keeps_the_cap(tmp_path):
    run = tmp_path / "capped"
    result = covrl_train(
        "--algo", "a2c", "--max-steps", "20", "--steps", "400", "--save-every", "200", "--seed", "0", "--out", str(run),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "0 obstacles, episodes cut at 20 steps" in result.stdout
    settings = read_settings(run / "checkpoints" / "step_000000400.zip")
    # No policy covers the 81 open cells in 20 moves: every episode is cut at 20.
    assert settings["env"]["max_steps"] == 20 and settings["training"]["ep_len_mean"] == 20

    again = covrl_train("--resume", str(run / "checkpoints" / "step_000000400.zip"), "--max-steps", "30")
    assert again.returncode == 2
    assert_one_line_error(again.stderr, "--max-steps 30 does not match the checkpoint being resumed (20)")
    resumed = covrl_train("--resume", str(run / "checkpoints" / "step_000000400.zip"), "--steps", "600")
    assert resumed.returncode == 0, resumed.stderr
    assert read_settings(run / "model.zip")["training"]["ep_len_mean"] == 20


def test_a2c_run_interrupted_by_ctrl_c_prints_a_resume_command_that_works(sim_server, tmp_path):
    endpoint, sim_id = sim_server
    run = tmp_path / "a2c-run"
    process = start_covrl_train(
        "--algo", "a2c", "--steps", "10000000", "--n-envs", "2", "--save-every", "200",
        "--connect", endpoint, "--sim", sim_id, "--out", str(run), "--reconnect", "--reconnect-timeout", "30", "--no-overlap",
    )  # fmt: skip
    wait_for_file(run / "checkpoints", "step_*.zip", process)
    process.send_signal(signal.SIGINT)
    _, stderr = communicate(process)
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr, stderr
    line = next(line for line in stderr.splitlines() if "resume with: " in line)
    checkpoint = Path(line.split("checkpoint saved to ")[1].split(";")[0])
    model, settings = load_policy(checkpoint, device="cpu")
    assert settings["algo"] == "a2c" and settings["hyperparams"]["n_steps"] == 5 and model.num_timesteps >= 200

    command = shlex.split(line.split("resume with: ")[1])
    assert command[:4] == ["covrl", "train", "--resume", str(checkpoint)]
    assert command[command.index("--connect") + 1] == endpoint and command[command.index("--sim") + 1] == sim_id
    assert "--reconnect" in command and command[command.index("--reconnect-timeout") + 1] == "30"  # how the run went on, too
    assert "--no-overlap" in command and "--lookahead" not in command
    target = model.num_timesteps + 100
    command[command.index("--steps") + 1] = str(target)  # the printed command, shortened
    resumed = covrl_train(*command[2:])
    assert resumed.returncode == 0, resumed.stderr
    assert read_settings(run / "model.zip")["num_timesteps"] >= target


def test_ppo_run_stopped_by_sigterm_saves_a_checkpoint_and_stops_its_local_simulator(tmp_path):
    """``kill`` and ``docker stop`` send SIGTERM: it must stop a run as Ctrl-C does.

    Started as the long runs are: a compiled update (``--steps`` far off), its own local simulator,
    ``--reconnect``; the signal comes once the run has checkpointed and is learning.
    """
    run = tmp_path / "terminated"
    process = start_covrl_train(
        "--algo", "ppo", "--steps", "10000000", "--n-envs", "4", "--set", "n_steps=64", "n_epochs=2",
        "--save-every", "256", "--out", str(run), "--reconnect",
    )  # fmt: skip
    # The second checkpoint comes after the first (compiled) update.
    first = wait_for_file(run / "checkpoints", "step_000000512.zip", process)
    sim_id = read_settings(first)["simulators"][0]["id"]
    assert [cmd for cmd in command_lines() if f"--id {sim_id}" in cmd], f"no process serves {sim_id}"
    process.send_signal(signal.SIGTERM)
    _, stderr = communicate(process)
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr and "lost the simulator" not in stderr, stderr
    line = next(line for line in stderr.splitlines() if "resume with: covrl train --resume" in line)
    assert "interrupted at" in line
    checkpoint = Path(line.split("checkpoint saved to ")[1].split(";")[0])
    assert read_settings(checkpoint)["num_timesteps"] >= read_settings(first)["num_timesteps"]
    # The local simulator went with the trainer: no process of the run is left.
    assert not [cmd for cmd in command_lines() if f"--id {sim_id}" in cmd], f"local simulator {sim_id} still running"


def test_ctrl_c_pressed_again_and_again_does_not_cut_the_checkpoint_short(tmp_path):
    """The first Ctrl-C stops the run; the ones after it, while the checkpoint is written and the
    simulator stopped, are ignored (with a word), so the user still gets a checkpoint and its resume line."""
    run = tmp_path / "impatient"
    process = start_covrl_train(
        "--algo", "ppo", "--steps", "10000000", "--n-envs", "4", "--set", "n_steps=64", "n_epochs=2",
        "--save-every", "256", "--no-compile", "--out", str(run),
    )  # fmt: skip
    wait_for_file(run / "checkpoints", "step_*.zip", process)
    for _ in range(100):  # about 2 s of Ctrl-C every 20 ms, or until the trainer has exited
        if process.poll() is not None:
            break
        process.send_signal(signal.SIGINT)
        time.sleep(0.02)
    _, stderr = communicate(process)
    # 130, or killed by a Ctrl-C that came once the interpreter had begun to exit (Python gives
    # SIGINT back its default action then), after everything below was done.
    assert process.returncode in (130, -signal.SIGINT), stderr
    assert "Traceback" not in stderr and "before training started" not in stderr, stderr
    assert "already stopping" in stderr, stderr
    lines = [line for line in stderr.splitlines() if "resume with: covrl train --resume" in line]
    assert len(lines) == 1, stderr
    checkpoint = Path(lines[0].split("checkpoint saved to ")[1].split(";")[0])
    model, _ = load_policy(checkpoint, device="cpu")  # written whole
    assert model.num_timesteps >= 256


def test_simulator_killed_mid_run_saves_a_checkpoint_and_says_how_to_resume(start_sim_server, tmp_path):
    sim = start_sim_server()
    run = tmp_path / "lost-run"
    process = start_covrl_train(
        "--algo", "ppo", "--steps", "10000000", "--n-envs", "2", "--set", "n_steps=64", "n_epochs=1",
        "--save-every", "256", "--connect", sim.endpoint, "--sim", sim.sim_id, "--out", str(run),
    )  # fmt: skip
    wait_for_file(run / "checkpoints", "step_*.zip", process)
    sim.process.kill()
    _, stderr = communicate(process)
    assert process.returncode == 2, stderr
    assert_one_line_error(stderr, f"lost the simulator {sim.sim_id}", "checkpoint saved to", "resume with: covrl train --resume")
    checkpoint = Path(stderr.split("checkpoint saved to ")[1].split(";")[0])
    assert checkpoint.is_file() and read_settings(checkpoint)["num_timesteps"] >= 256


def test_all_sims_spreads_the_environments_over_every_simulator_behind_a_router(covrl_process, tmp_path):
    """Simulators and trainer in Zenoh client mode (--zenoh-config), reaching each other through a router."""
    _, router = start_router(covrl_process)
    client_mode = str(DEPLOY_ZENOH / "client.json5")
    sim_ids = [unique_id("sim"), unique_id("sim")]
    for sim_id in sim_ids:
        start_sim(covrl_process, sim_id, "--zenoh-config", client_mode, "--connect", router)
    run = tmp_path / "spread"
    result = covrl_train(
        "--algo", "ppo", "--steps", "256", "--n-envs", "3", "--set", "n_steps=64", "n_epochs=1",
        "--connect", router, "--zenoh-config", client_mode, "--all-sims", "--out", str(run),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    settings = read_settings(run / "model.zip")
    assert sorted(sim["id"] for sim in settings["simulators"]) == sorted(sim_ids)
    assert settings["n_envs"] == 3


def test_no_simulator_is_one_clear_line_and_exit_2(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    result = covrl_train("--algo", "ppo", "--steps", "100", "--connect", endpoint, "--out", str(tmp_path / "run"))
    assert result.returncode == 2
    assert_one_line_error(result.stderr, endpoint, "covrl sim serve --listen")


def test_protocol_version_mismatch_names_both_versions(tmp_path):
    """A fake simulator that refuses every request as a protocol 2.0.0 simulator would."""
    endpoint, fake = f"tcp/127.0.0.1:{free_port()}", unique_id("fake")
    refusal = encode({"code": "version_mismatch", "message": "client speaks protocol 1.0.0, simulator speaks 2.0.0"})

    def refuse(query: zenoh.Query) -> None:
        query.reply_err(refusal)

    zsession = open_zenoh(listen=[endpoint])
    try:
        queryable = zsession.declare_queryable(rpc_queryable(fake), refuse)
        token = zsession.liveliness().declare_token(sim_token(fake))
        result = covrl_train("--algo", "ppo", "--steps", "100", "--connect", endpoint, "--out", str(tmp_path / "run"))
        token.undeclare()
        queryable.undeclare()
    finally:
        zsession.close()
    assert result.returncode == 2
    assert_one_line_error(result.stderr, "1.0.0", "2.0.0")


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--algo", "ppo", "--set", "n_step=64"], "'n_step'"),
        (["--algo", "a2c", "--set", "batch_size=64"], "'batch_size'"),
        (["--steps", "100"], "--algo is required"),
        (["--resume", "no-such-checkpoint.zip"], "no-such-checkpoint.zip"),
        (["--algo", "maskable_ppo", "--compile", "--steps", "100"], "--compile: only PPO's and A2C's updates are compiled"),
        (["--algo", "ppo", "--scenarios", "no-such-layouts.jsonl"], "--scenarios no-such-layouts.jsonl"),
        (["--algo", "ppo", "--scenarios", "scenarios/obstacles5-100.jsonl", "--obstacles", "5"], "drop --obstacles"),
        (["--algo", "ppo", "--scenarios", "README.md"], "--scenarios: README.md"),
        (["--algo", "ppo", "--steps", "10", "--out", "README.md/run"], "--out README.md/run: cannot create the run directory"),
        (["--algo", "ppo", "--max-steps", "0"], "--max-steps: expected a positive integer"),
    ],
)
def test_invalid_arguments_are_one_line_and_exit_2(args, fragment):
    result = covrl_train(*args)
    assert result.returncode == 2
    assert_one_line_error(result.stderr, fragment)
