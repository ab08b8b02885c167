"""The evaluation cache of ``covrl results``: what it returns, what makes a key new, and bad files."""

from __future__ import annotations

import gzip

from conftest import REPO_ROOT
from covrl.agents.batch import make_agent
from covrl.evaluation.cache import EvaluationCache, code_fingerprint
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
