"""The command line as a newcomer meets it: quiet training output, periodic evaluation,
suggestions for mistyped options, numbers written ``1e4``, ``--version``, exit codes."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import REPO_ROOT, covrl_in_process, dead_endpoint, free_port
from covrl import __version__
from covrl.cli import build_parser
from covrl.trainer.hyperparams import HyperparamError, resolve_hyperparams

COVRL = [sys.executable, "-m", "covrl"]


def covrl(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    """Run ``covrl ARGS`` to completion (text output, not a terminal)."""
    return subprocess.run([*COVRL, *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout)


def test_training_prints_a_few_progress_lines_and_sends_sb3_tables_to_the_log_and_periodic_evaluation_keeps_the_best(tmp_path):
    scenarios = tmp_path / "eval.jsonl"
    scenarios.write_text("\n".join((REPO_ROOT / "scenarios" / "open-100.jsonl").read_text().splitlines()[:4]) + "\n")
    run = tmp_path / "run"
    result = covrl(
        "train", "--algo", "ppo", "--steps", "2e3", "--n-envs", "2", "--set", "n_steps=128", "n_epochs=1",
        "--seed", "0", "--out", str(run), "--eval-scenarios", str(scenarios), "--eval-every", "1000",
        "--max-steps", "30",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "rollout/" not in result.stdout and "-----" not in result.stdout  # no SB3 table on the terminal
    progress = [line for line in result.stdout.splitlines() if "steps/s" in line and "/2000 steps" in line]
    assert 5 <= len(progress) <= 11, result.stdout
    assert "reward" in progress[-1]
    assert len(result.stdout.splitlines()) <= 20, result.stdout
    log = (run / "train.log").read_text()
    assert "| rollout/" in log and "| eval/" in log and "mean_steps" in log  # SB3's nested table
    # Training episodes end at 30 steps; the evaluation plays to the grid's 500, as covrl eval does.
    assert max(float(v) for v in re.findall(r"ep_len_mean\s*\|\s*([\d.]+)", log)) <= 30
    assert max(float(v) for v in re.findall(r"mean_steps\s*\|\s*([\d.]+)", log)) > 30
    assert (run / "best_model.zip").is_file()
    assert list((run / "tb").glob("events.out.tfevents.*"))


def test_eval_every_without_eval_scenarios_is_refused_in_one_line(tmp_path, capfd):
    code, _, err = covrl_in_process(capfd, "train", "--algo", "ppo", "--steps", "64", "--eval-every", "32", "--connect",
                                    f"tcp/127.0.0.1:{free_port()}", "--out", str(tmp_path / "run"))  # fmt: skip
    assert code == 2
    assert "--eval-every needs --eval-scenarios" in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()


def test_a_mistyped_option_gets_a_suggestion(capfd):
    code, _, err = covrl_in_process(capfd, "train", "--algorithm", "ppo")
    assert code == 2
    assert "unrecognized arguments: --algorithm ppo" in err and "did you mean --algo?" in err


def test_version():
    result = covrl("--version", timeout=60)
    assert result.returncode == 0 and result.stdout.startswith(f"covrl {__version__} (protocol ")


def test_building_the_command_line_loads_no_learning_library():
    # covrl sim serve, router, sim list and --help start in a fraction of a second: torch and SB3
    # load only in the commands that train or load a policy.
    probe = "import sys; from covrl.cli import build_parser; build_parser(); print(sorted({'torch', 'stable_baselines3'} & set(sys.modules)))"
    result = subprocess.run([sys.executable, "-c", probe], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


def test_step_counts_take_scientific_notation_and_underscores():
    parser = build_parser()
    assert parser.parse_args(["train", "--steps", "1e4"]).steps == 10_000
    assert parser.parse_args(["train", "--steps", "100_000"]).steps == 100_000
    assert parser.parse_args(["imitate", "--steps", "2.5e5"]).steps == 250_000
    for bad in ("1.5", "0", "-1e3", "lots"):
        with pytest.raises(SystemExit):
            parser.parse_args(["train", "--steps", bad])


def test_the_dotted_set_of_the_imitate_help_is_accepted():
    help_text = " ".join(build_parser()._subparsers._group_actions[0].choices["imitate"].format_help().split())
    assert "--set policy_kwargs.net_arch=[512,512]" in help_text
    params = resolve_hyperparams("maskable_ppo", overrides=["policy_kwargs.net_arch=[512,512]"])
    assert params["policy_kwargs"]["net_arch"] == [512, 512]
    nested = resolve_hyperparams("ppo", overrides=["policy_kwargs.net_arch.pi=[32]"])["policy_kwargs"]["net_arch"]
    assert nested == {"pi": [32], "vf": [64, 64]}  # the other entries are kept
    with pytest.raises(HyperparamError, match="must be an integer, got 'many'"):
        resolve_hyperparams("ppo", overrides=["n_steps=many"])


@pytest.mark.parametrize("command", [("train", "--algo", "ppo", "--steps", "64"), ("eval", "--agent", "random", "--scenarios", "scenarios/open-100.jsonl")])
def test_an_unreachable_simulator_is_exit_2_for_train_and_eval(command, tmp_path):
    extra = ("--out", str(tmp_path / "run")) if command[0] == "train" else ()
    with dead_endpoint() as endpoint:
        result = covrl(*command, "--connect", endpoint, *extra, timeout=120)
    assert result.returncode == 2, result.stderr
    assert "covrl sim serve --listen" in result.stderr


def test_ctrl_c_in_eval_is_one_line_and_exit_130_not_a_traceback():
    # SIGINT as from a terminal: a process started in the background of a shell inherits it ignored.
    process = subprocess.Popen([*COVRL, "eval", "--agent", "rollout", "--scenarios", "scenarios/obstacles10-500.jsonl"],
                               cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    try:
        # Any of its threads may have forked the simulator: each thread lists its own children.
        threads = Path(f"/proc/{process.pid}/task")
        has_child = lambda: any(c.read_text().split() for c in threads.glob("*/children"))  # noqa: E731
        deadline = time.monotonic() + 120
        while process.poll() is None and not has_child() and time.monotonic() < deadline:
            time.sleep(0.05)  # until the evaluation has started its simulator process
        assert process.poll() is None, process.communicate()[1]
        time.sleep(1.0)
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr and stderr.splitlines()[-1] == "covrl eval: interrupted", stderr


def test_sim_list_with_nothing_there_exits_1_and_suggests_the_endpoint_given():
    with dead_endpoint() as endpoint:
        result = covrl("sim", "list", "--connect", endpoint, "--timeout", "0.5", timeout=60)
    assert result.returncode == 1
    assert f"covrl sim serve --listen {endpoint}" in result.stderr


def test_nothing_imports_rich_and_it_is_not_a_dependency():
    sources = [p for folder in ("covrl", "protocol", "sim_server", "trainer", "evaluation", "benchmarks") for p in (REPO_ROOT / folder).rglob("*.py")]
    assert not [p for p in sources if "import rich" in p.read_text() or "from rich" in p.read_text()]
    assert '"rich' not in (REPO_ROOT / "pyproject.toml").read_text()
    assert 'license = "MIT"' in (REPO_ROOT / "pyproject.toml").read_text()
