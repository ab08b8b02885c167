"""Moves scored over the grid's eight symmetries (``covrl eval --average-symmetries``).

The averaged scores of a shipped size-free policy are checked for what averaging over a group
guarantees whatever the network: turning the robot's map turns the scores. Then the policy is
evaluated with them through a simulator process and Zenoh, with and without the revisit rule.
"""

from __future__ import annotations

import numpy as np
import pytest

from covrl.agents.batch import PolicyAgent, _action_logits
from covrl.agents.checkpoints import load_policy
from covrl.agents.memory import RobotMemory
from covrl.agents.symmetries import local_symmetries, symmetric_log_probs
from covrl.cli import main
from covrl.evaluation.evaluate_cmd import load_model_agent, run_agents
from covrl.rules.scenarios import read_scenarios
from covrl.sim_server.in_process import InProcessSession

from conftest import REPO_ROOT

MODEL = REPO_ROOT / "models" / "local-floor-planner-lookahead2.zip"


def _local_observations(n: int = 24) -> np.ndarray:
    """``local`` observations of robots part way through random episodes of a 16 x 16 grid."""
    session = InProcessSession(num_envs=n, width=16, height=16, obstacles=[0, 30], seed=3, autoreset=True)
    reply = session.reset(seed=3)
    memory = RobotMemory(n, 16, 16)
    memory.reset(reply["obs"])
    rng = np.random.default_rng(3)
    for _ in range(20):
        actions = np.array([rng.choice(np.flatnonzero(row)) for row in memory.action_mask()])
        reply = session.step(actions)
        memory.step(actions, reply["obs"])
    return memory.observe("local")


def test_the_averaged_scores_of_a_turned_map_are_the_turned_scores():
    model, _ = load_policy(MODEL, device="cpu")
    obs = _local_observations()
    index, action = local_symmetries()
    scores = symmetric_log_probs(lambda views: _action_logits(model, views), obs)
    plain = _action_logits(model, obs)
    assert scores.shape == (len(obs), 4) and not np.allclose(scores, plain)  # the views disagree somewhat
    for g in range(8):
        turned = symmetric_log_probs(lambda views: _action_logits(model, views), obs[:, index[g]])
        # in the map turned by g, move a is the original's move action[g, a]
        np.testing.assert_allclose(turned, scores[:, action[g]], rtol=1e-5, atol=1e-5)
    # most states keep the network's own favourite move
    assert (scores.argmax(axis=1) == plain.argmax(axis=1)).mean() > 0.7


def test_a_size_free_policy_covers_its_layouts_with_averaged_scores(sim_server):
    # 16 x 16 layouts it never saw, through a simulator process: with the rule and with the most
    # likely averaged move every layout is covered; sampled moves repeat under the same seed.
    endpoint, sim_id = sim_server
    scenarios = read_scenarios(REPO_ROOT / "scenarios" / "grid16-obstacles32-100.jsonl")[:8]
    rule, likely, sampled, again = run_agents(
        [load_model_agent(MODEL, avoid_revisits=True, average_symmetries=True),
         load_model_agent(MODEL, deterministic=True, average_symmetries=True),
         load_model_agent(MODEL, average_symmetries=True), load_model_agent(MODEL, average_symmetries=True)],
        scenarios, connect=[endpoint], sim_id=sim_id, num_envs=8,
    )  # fmt: skip
    assert all(e.success for e in rule.episodes) and all(e.success for e in likely.episodes)
    assert not any(e.collided for e in sampled.episodes)
    assert [e.actions for e in again.episodes] == [e.actions for e in sampled.episodes]


def test_a_policy_of_another_observation_is_refused_in_one_line(tmp_path, capsys):
    model, settings = load_policy(REPO_ROOT / "models" / "imitation-planner.zip", device="cpu")
    with pytest.raises(ValueError, match="symmetries needs a policy of the 'local' observation.*observes 'egocentric'"):
        PolicyAgent(model, settings["env"], name="x", average_symmetries=True)
    file = str(REPO_ROOT / "scenarios" / "open-100.jsonl")
    assert main(["eval", "--model", str(MODEL), "--scenarios", file, "--average-symmetries", "--avoid-revisits"]) == 0
    assert f"{MODEL} (avoiding revisits, 8 symmetries)" in capsys.readouterr().out
    egocentric = str(REPO_ROOT / "models" / "imitation-planner.zip")
    assert main(["eval", "--model", egocentric, "--scenarios", file, "--average-symmetries"]) == 2
    assert "without --average-symmetries" in capsys.readouterr().err
