"""The evaluation cache of ``covrl results``: what it returns, what makes a key new, and bad files."""

from __future__ import annotations

import gzip
import json
import subprocess
import sys

from conftest import REPO_ROOT
from covrl.agents.batch import make_agent
from covrl.evaluation.cache import EvaluationCache, code_fingerprint, code_modules
from covrl.evaluation.runner import evaluate
from covrl.rules.scenarios import read_scenarios, write_scenarios
from covrl.sim_server.in_process import InProcessSession


def _evaluation(scenarios):
    return evaluate(lambda s: InProcessSession(**s), make_agent("rollout"), scenarios)


def test_a_stored_evaluation_comes_back_episode_for_episode(tmp_path):
    scenarios_file = tmp_path / "five.jsonl"
    write_scenarios(scenarios_file, read_scenarios(REPO_ROOT / "scenarios" / "obstacles5-100.jsonl")[:5])
    evaluation = _evaluation(read_scenarios(scenarios_file))
    cache = EvaluationCache(tmp_path / "cache")
    key = cache.key({"agent": "rollout", "seed": 0}, scenarios_file, 64)
    assert cache.get(key) is None and cache.misses == 1
    cache.put(key, evaluation)
    back = cache.get(key)
    assert back is not None and cache.hits == 1
    assert back.agent == evaluation.agent and back.settings == evaluation.settings
    assert [e.to_json() for e in back.episodes] == [e.to_json() for e in evaluation.episodes]


def test_the_key_changes_with_the_agent_the_scenario_bytes_the_batch_the_cap_and_the_code(tmp_path):
    scenarios_file = tmp_path / "s.jsonl"
    scenarios = read_scenarios(REPO_ROOT / "scenarios" / "open-100.jsonl")
    write_scenarios(scenarios_file, scenarios[:3])
    cache = EvaluationCache(tmp_path, fingerprint=code_fingerprint())
    assert len(cache.fingerprint) == 64 and cache.fingerprint == code_fingerprint()  # stable while the code is
    agent = {"agent": "rollout", "seed": 0}
    keys = {cache.key(agent, scenarios_file, 64)}
    keys.add(cache.key({"agent": "rollout", "seed": 1}, scenarios_file, 64))
    keys.add(cache.key(agent, scenarios_file, 64, max_steps=200))
    keys.add(cache.key(agent, scenarios_file, 16))  # sampled moves are drawn per batch
    keys.add(EvaluationCache(tmp_path, fingerprint="other code").key(agent, scenarios_file, 64))
    write_scenarios(scenarios_file, scenarios[:4])
    keys.add(cache.key(agent, scenarios_file, 64))
    assert len(keys) == 6


def test_an_unreadable_file_is_reported_and_evaluated_again(tmp_path, capsys):
    cache = EvaluationCache(tmp_path, fingerprint="x")
    scenarios_file = tmp_path / "s.jsonl"
    write_scenarios(scenarios_file, read_scenarios(REPO_ROOT / "scenarios" / "open-100.jsonl")[:2])
    key = cache.key({"agent": "rollout", "seed": 0}, scenarios_file, 64)
    for content in (b"not gzip", gzip.compress(b"{not json"), gzip.compress(b'{"format": 1, "key": "another"}')):
        (tmp_path / f"{key}.json.gz").write_bytes(content)
        assert cache.get(key) is None
        assert "ignoring the unreadable cache file" in capsys.readouterr().err
    assert cache.hits == 0 and cache.misses == 3


_EVALUATE_AND_LIST_MODULES = """
import json, sys
from covrl.agents.batch import make_agent
from covrl.evaluation.evaluate_cmd import load_model_agent, run_agents
from covrl.rules.scenarios import read_scenarios
scenarios = read_scenarios(sys.argv[1])[:2]
agents = [make_agent("rollout"), load_model_agent(sys.argv[2], avoid_revisits=True), load_model_agent(sys.argv[3])]
evaluations = run_agents(agents, scenarios, num_envs=2)
assert all(len(e.episodes) == 2 for e in evaluations)
print(json.dumps(sorted(name for name in sys.modules if name == "covrl" or name.startswith("covrl."))))
"""


def test_the_code_in_the_key_holds_every_module_an_evaluation_loads_and_not_the_training_only_ones():
    # a fresh interpreter evaluates a planner, a size-free policy with the rule and an egocentric
    # one whose checkpoint names the frontier-distance layer; the simulator's process runs
    # covrl.sim_server, which the key holds whole
    scenarios = REPO_ROOT / "scenarios" / "obstacles5-100.jsonl"
    models = REPO_ROOT / "models"
    out = subprocess.run(
        [sys.executable, "-c", _EVALUATE_AND_LIST_MODULES, str(scenarios),
         str(models / "local-floor-planner-lookahead2.zip"), str(models / "imitation-planner.zip")],
        capture_output=True, text=True, timeout=300, check=True,
    )  # fmt: skip
    loaded = set(json.loads(out.stdout.strip().splitlines()[-1]))
    modules = code_modules()
    assert {"covrl.agents.revisits", "covrl.agents.local_window", "covrl.trainer.networks"} <= loaded
    assert loaded <= set(modules), f"evaluation loads modules outside the key: {sorted(loaded - set(modules))}"
    assert "covrl.sim_server.server" in modules and all(path.is_file() for path in modules.values())
    # the teacher's worker pool and the training loops decide no episode of an evaluation
    assert not {"covrl.agents.planner_pool", "covrl.trainer.imitation", "covrl.trainer.train"} & set(modules)


def test_imports_are_read_in_every_form_covrl_could_write_them(tmp_path):
    from covrl.evaluation.cache import _imported_modules

    source = tmp_path / "probe.py"
    source.write_text(
        "import numpy\nimport covrl.rules.grid as grid\nfrom covrl.agents import memory, RobotMemory\n"
        "from . import planners\nfrom .robot_map import RobotMap\nfrom ..rules import rays\n"
        "def later():\n    from covrl.protocol.errors import ProtocolError\n"
    )
    # read as if it were covrl/agents/probe.py: relative imports resolve against covrl.agents
    found = _imported_modules("covrl.agents.probe", source, is_package=False)
    assert found == {
        "covrl.rules.grid", "covrl.agents", "covrl.agents.memory", "covrl.agents.planners",
        "covrl.agents.robot_map", "covrl.rules", "covrl.rules.rays", "covrl.protocol.errors",
    }  # fmt: skip
