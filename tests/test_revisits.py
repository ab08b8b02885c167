"""Avoiding revisits (``covrl eval --avoid-revisits``): the rule's choice, step by step, and what it does to a trained policy.

The rule is checked against the test's own count of the states each robot was in, on covrl's
simulator in this process; then a shipped policy of the paper's observation is evaluated with
it through a simulator process and Zenoh, beside its most likely moves.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from covrl.agents.batch import PolicyAgent
from covrl.agents.checkpoints import load_policy
from covrl.agents.memory import RobotMemory
from covrl.agents.revisits import RevisitAvoidance
from covrl.cli import main
from covrl.evaluation.evaluate_cmd import load_model_agent, run_agents
from covrl.rules.scenarios import random_layout, read_scenarios, write_scenarios
from covrl.sim_server.in_process import InProcessSession

from conftest import REPO_ROOT


def _state(memory: RobotMemory, i: int, cell=None, covered=None) -> tuple[int, int, int]:
    cell = memory.position[i] if cell is None else cell
    covered = memory.covered_count()[i] if covered is None else covered
    return int(cell[0]), int(cell[1]), int(covered)


def test_the_rule_takes_the_least_visited_outcome_and_else_the_policys_choice():
    # Random preferences on random layouts, episodes restarting: at every step the chosen move is
    # one the rays allow, its outcome is among the least visited, and where the policy's favourite
    # allowed move leads somewhere new, it is that move.
    n, width, height = 12, 8, 7
    rng = np.random.default_rng(5)
    session = InProcessSession(num_envs=n, width=width, height=height, obstacles=[0, 8], seed=5, autoreset=True, max_steps=80)
    reply = session.reset(seed=5)
    memory, rule = RobotMemory(n, width, height), RevisitAvoidance(n)
    memory.reset(reply["obs"])
    seen = [Counter() for _ in range(n)]
    changed = kept = ended = 0
    for _ in range(400):
        scores = rng.normal(size=(n, 4))
        for i in range(n):
            seen[i][_state(memory, i)] += 1
        landing, after = memory.move_outcomes()
        allowed = memory.action_mask()
        actions = rule.choose(memory, scores)
        for i, a in enumerate(actions):
            assert allowed[i, a]
            visits = {m: seen[i][_state(memory, i, landing[i, m], after[i, m])] for m in np.flatnonzero(allowed[i])}
            assert visits[a] == min(visits.values())
            favourite = max(visits, key=lambda m: scores[i, m])
            if visits[favourite] == 0:
                assert a == favourite
                kept += 1
            else:
                changed += a != favourite
        reply = session.step(actions)
        final = reply["final"] or {"index": [], "obs": [], "info": {"collided": []}}
        assert not np.any(final["info"]["collided"])  # never a move the rays show blocked
        memory.step_autoreset(actions, reply["obs"], final["index"], list(final["obs"]), observation="paper")
        rule.reset(final["index"])
        for i in final["index"]:
            seen[i].clear()
        ended += len(final["index"])
    assert kept > 0 and changed > 0 and ended > n  # both branches of the rule were taken, over many episodes


def test_the_rule_refuses_scores_that_are_not_one_per_move():
    memory = RobotMemory(2, 5, 5)
    with pytest.raises(ValueError, match=r"expected scores of shape \(2, 4\), one per move, got \(2, 3\)"):
        RevisitAvoidance(2).choose(memory, np.zeros((2, 3)))


def test_a_policy_whose_observation_has_no_agent_side_memory_is_refused_in_one_line():
    model, settings = load_policy(REPO_ROOT / "models" / "paper-ppo-500k.zip", device="cpu")
    with pytest.raises(ValueError, match="needs the robot's memory.*observes 'lidar'.*without --avoid-revisits"):
        PolicyAgent(model, {**settings["env"], "observation": "lidar"}, name="x", avoid_revisits=True)


def test_a_paper_policy_that_loops_on_its_most_likely_moves_covers_its_layouts_avoiding_revisits(sim_server):
    # Table 2's PPO at 10M on 20 of the five-obstacle layouts, through a simulator process: its most
    # likely moves loop into the step cap on many; avoiding revisits it never collides, succeeds
    # more often, and plays the same episodes however many environments step together.
    endpoint, sim_id = sim_server
    scenarios = read_scenarios(REPO_ROOT / "scenarios" / "obstacles5-100.jsonl")[:20]
    path = REPO_ROOT / "models" / "paper-ppo-5obs-10M.zip"
    likely, avoiding, fewer = run_agents(
        [load_model_agent(path, deterministic=True), load_model_agent(path, avoid_revisits=True),
         load_model_agent(path, avoid_revisits=True)],
        scenarios, connect=[endpoint], sim_id=sim_id, num_envs=20,
    )  # fmt: skip
    assert sum(e.truncated for e in likely.episodes) >= 5
    assert not any(e.collided for e in avoiding.episodes)
    assert sum(e.success for e in avoiding.episodes) > sum(e.success for e in likely.episodes)
    again = run_agents([load_model_agent(path, avoid_revisits=True)], scenarios, connect=[endpoint],
                       sim_id=sim_id, num_envs=7)[0]  # fmt: skip
    assert [e.actions for e in again.episodes] == [e.actions for e in avoiding.episodes]


def test_eval_labels_the_rows_that_avoid_revisits(tmp_path, capsys):
    rng = np.random.default_rng(2)
    file = tmp_path / "three.jsonl"
    write_scenarios(file, [random_layout(rng, 9, 9, 5, completable=True) for _ in range(3)])
    model = str(REPO_ROOT / "models" / "paper-ppo-500k.zip")
    assert main(["eval", "--model", model, "--scenarios", str(file), "--num-envs", "3", "--avoid-revisits"]) == 0
    assert f"{model} (avoiding revisits)" in capsys.readouterr().out
