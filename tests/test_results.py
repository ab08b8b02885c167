"""``covrl results`` writes RESULTS.md: the paper's Tables 3-7 row by row beside covrl's models, then one table per set."""

from __future__ import annotations

import re
import shutil
import signal
import subprocess
import sys
import time

from covrl.rules.scenarios import read_scenarios, write_scenarios
from covrl.evaluation.paper import TABLE_SETS, TRAINING_TITLES
from covrl.evaluation.results import BEYOND_SETS

from conftest import REPO_ROOT


def test_results_tables_for_every_set(tmp_path):
    scenarios = tmp_path / "scenarios"
    scenarios.mkdir()
    for file, _ in TABLE_SETS.values():  # the first three layouts of each repository set
        write_scenarios(scenarios / file, read_scenarios(REPO_ROOT / "scenarios" / file)[:3])
    beyond = "grid16-obstacles16-100.jsonl"  # one of the larger sets, two of its layouts
    write_scenarios(scenarios / beyond, read_scenarios(REPO_ROOT / "scenarios" / beyond)[:2])
    models = tmp_path / "models"
    models.mkdir()
    for name in ("paper-ppo-500k.zip", "a2c-nsteps32-500k.zip", "local-floor-planner.zip"):
        shutil.copy(REPO_ROOT / "models" / name, models / name)
    out = tmp_path / "RESULTS.md"
    done = _results(models, scenarios, out, tmp_path)
    assert "agents done (0 from the cache)" in done.stderr
    text = out.read_text()
    # Run again: every evaluation comes from the cache, and the document is the same but for its timing.
    again = _results(models, scenarios, tmp_path / "again.md", tmp_path)
    counts = re.findall(r"x (\d+) agents done \((\d+) from the cache\)", again.stderr)
    assert len(counts) == 4 and all(total == cached for total, cached in counts), again.stderr
    second = (tmp_path / "again.md").read_text()
    assert "evaluations taken from the cache of earlier runs" in second
    assert _untimed(second) == _untimed(text)
    _beyond_checks(text, beyond)
    for mode in ("sampled", "most likely action", "avoiding revisits"):  # every model in every mode, on every set
        assert text.count(f"| paper-ppo-500k ({mode}) |") == len(TABLE_SETS), mode
    for mode in ("8 symmetries", "avoiding revisits, 8 symmetries"):  # the local observation's rows only
        # each 9 x 9 set, the larger set's own table and the table of every larger set
        assert text.count(f"| local-floor-planner ({mode}) |") == len(TABLE_SETS) + 2, mode
        assert f"| paper-ppo-500k ({mode}) |" not in text, mode
    for table, (file, title) in TABLE_SETS.items():
        assert f"### {title} (`scenarios/{file}`)" in text
    for title in TRAINING_TITLES.values():
        assert f"### {title}" in text
    assert text.count("| rollout | 3 | 100.0 |") == 3  # the planner covers every layout
    rows = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines() if line.startswith("| ")}
    # The shipped Exp 1 PPO answers the paper's row of the same algorithm and step count ...
    ppo = [line for line in text.splitlines() if line.startswith("| PPO 500k | 100 / 62.84 / 100 / 46.13 / 28 |")]
    assert len(ppo) == 1 and "`paper-ppo-500k`" in ppo[0] and "not trained yet" not in ppo[0]
    # ... rows without a covrl model say so, and the random baseline is the random agent.
    assert "not trained yet" in rows["PPO 10M"]
    assert "`random` agent" in rows["random actions"]
    assert "| PPO 40M | 91.6 / 234.63 / 98.85 / 169.68 / 49 | not trained yet |" in text
    # A documented variant of the paper's hyperparameters follows its algorithm's rows, named as such.
    variant = "covrl only: `a2c-nsteps32-500k` (500k steps; not the paper's hyperparameters, see models/README.md)"
    assert variant in rows and "not trained yet" not in rows[variant]
    # Table 1's own A2C is not in this folder: its row points at the variant of the same step count.
    assert "not trained with the paper's hyperparameters; a variant: `a2c-nsteps32-500k`" in rows["A2C 500k"]
    assert "not trained yet" in rows["A2C 300k"]  # no variant at 300k
    # Beside each training row, the success rates its two means allow: none for the paper's A2C
    # 500k under its 500-step cap, a range for covrl's PPO 500k from its own log.
    table3 = text[text.index(f"### {TRAINING_TITLES[3]}"):]
    table3 = table3[: table3.index("\n### ")]
    training = {line.split(" | ")[0].lstrip("| "): line.split(" | ") for line in table3.splitlines() if line.startswith("| ")}
    assert training["A2C 500k"][1:3] == ["-7.31 / 149.37", "none (impossible)"]
    assert re.fullmatch(r"\d+\.\d-\d+\.\d%", training["PPO 500k"][4]), training["PPO 500k"]


def test_interrupted_results_keep_what_was_finished(tmp_path):
    # Each evaluation is stored as soon as it is done: a run stopped after the first one leaves it
    # in the cache, readable, and the next run takes it from there and finishes the document.
    scenarios = tmp_path / "scenarios"
    scenarios.mkdir()
    for file, _ in TABLE_SETS.values():
        write_scenarios(scenarios / file, read_scenarios(REPO_ROOT / "scenarios" / file)[:2])
    models = tmp_path / "models"
    models.mkdir()
    shutil.copy(REPO_ROOT / "models" / "paper-ppo-500k.zip", models / "paper-ppo-500k.zip")
    cache = tmp_path / "cache"
    # SIGINT as from a terminal: a process started in the background of a shell inherits it ignored.
    first = subprocess.Popen(_command(models, scenarios, tmp_path / "RESULTS.md", tmp_path), cwd=REPO_ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not list(cache.glob("*.json.gz")) and first.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert list(cache.glob("*.json.gz")), "no evaluation was stored before the run ended or two minutes passed"
        first.send_signal(signal.SIGINT)  # Ctrl-C, mid-evaluation
        _, stderr = first.communicate(timeout=60)
        assert first.returncode == 130, stderr
        assert stderr.splitlines()[-1] == (f"covrl results: interrupted before {tmp_path / 'RESULTS.md'} was written; "
                                           f"the evaluations finished so far are in {cache}; the same command goes on from them")  # fmt: skip
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert not (tmp_path / "RESULTS.md").exists(), "the interrupted run wrote its document anyway"
    stored = len(list(cache.glob("*.json.gz")))
    sets = len(TABLE_SETS)
    assert 1 <= stored < sets * 5, stderr  # 2 baselines and 3 modes of the model per set
    again = _results(models, scenarios, tmp_path / "RESULTS.md", tmp_path)
    assert again.stderr.count(" evaluated in ") == sets * 5 - stored  # a progress line per agent run
    counts = [int(cached) for _, cached in re.findall(r"x (\d+) agents done \((\d+) from the cache\)", again.stderr)]
    assert len(counts) == sets and sum(counts) == stored, again.stderr
    assert "unreadable cache file" not in again.stderr
    text = (tmp_path / "RESULTS.md").read_text()
    assert text.count("| paper-ppo-500k (avoiding revisits) |") == sets


def _command(models, scenarios, out, tmp_path) -> list[str]:
    """``covrl results`` on these folders, with its figures and cache under ``tmp_path``."""
    return [sys.executable, "-m", "covrl", "results", "--models", str(models), "--scenarios", str(scenarios),
            "--out", str(out), "--figures", str(tmp_path / "figures"), "--cache", str(tmp_path / "cache")]  # fmt: skip


def _results(models, scenarios, out, tmp_path) -> subprocess.CompletedProcess:
    done = subprocess.run(_command(models, scenarios, out, tmp_path), capture_output=True, text=True, timeout=240, cwd=REPO_ROOT)
    assert done.returncode == 0, done.stderr
    return done


def _untimed(text: str) -> str:
    return re.sub(r"Evaluation took \d+ s( \([^)]*\))?", "Evaluation took N s", text)


def _beyond_checks(text: str, beyond: str) -> None:
    """The part beyond 9 x 9: only the set present, the size-free model beside the planners."""
    part = text[text.index("## Beyond 9 x 9"):]
    assert f"### {BEYOND_SETS[beyond]} (`scenarios/{beyond}`)" in part
    assert sum(f"(`scenarios/{file}`)" in part for file in BEYOND_SETS) == 1  # the other sets are not in the folder
    assert "| rollout | 2 | 100.0 |" in part and "| frontier | 2 |" in part
    table = part[: part.index("### ")]  # every agent on every set, one cell each
    summary = {line.split(" | ")[0].lstrip("| "): line.split(" | ")[1] for line in table.splitlines() if line.startswith("| ")}
    assert summary["rollout"].startswith("100 / ") and "x)" not in summary["rollout"]  # no ratio to itself
    assert summary["local-floor-planner (sampled)"].endswith("x) |")  # its steps over rollout's
    assert "paper-ppo-500k" not in part  # the paper's observation is sized for 9 x 9
