"""Planning time per robot step: how long each agent takes to choose its moves in ``covrl eval``.

Runs the agents as ``covrl eval`` does (one session each on a local simulator, one episode per
scenario, torch on one thread) and times every call of the agent's ``act`` (which, for a learned policy, includes
building its observations from the robots' memories; for a planner, updating its maps). The
time is divided by the robot steps of the counted episodes::

    python -m experiments.planning_time --scenarios scenarios/grid32-obstacles123-50.jsonl \\
        --num-envs 16 --max-steps 2000 --agent rollout --model models/local-planner.zip [--avoid-revisits] [--average-symmetries]

With ``--num-envs 1`` every call plans for one robot, so the figure is the agent's latency per
move; with more environments a policy answers the whole batch in one call.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import numpy as np

from covrl.agents.batch import Agent, make_agent
from covrl.agents.torch_settings import configure_torch
from covrl.evaluation.evaluate_cmd import load_model_agent, mode_suffix, read_scenarios, run_agents


def timed(agent: Agent) -> Agent:
    """Make ``agent`` add the seconds spent in its ``act`` calls to ``agent.planning_seconds``."""
    act = agent.act
    agent.planning_seconds = 0.0  # type: ignore[attr-defined]

    def timed_act(obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        started = time.perf_counter()
        try:
            return act(obs, info)
        finally:
            agent.planning_seconds += time.perf_counter() - started  # type: ignore[attr-defined]

    agent.act = timed_act  # type: ignore[method-assign]
    return agent


def main(argv: list[str] | None = None) -> int:
    """Print one line per agent: success %, mean steps and milliseconds of planning per robot step."""
    parser = argparse.ArgumentParser(prog="python -m experiments.planning_time", description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", required=True, metavar="FILE", help="JSON Lines scenario file")
    parser.add_argument("--agent", action="append", default=[], metavar="NAME", help="a built-in agent (repeatable)")
    parser.add_argument("--model", action="append", default=[], metavar="PATH", help="a checkpoint (repeatable)")
    parser.add_argument("--num-envs", type=int, default=64, metavar="N", help="scenarios played at once (default 64)")
    parser.add_argument("--max-steps", type=int, default=500, metavar="N", help="episode cap (default 500)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed of sampled actions (default 0)")
    parser.add_argument("--avoid-revisits", action="store_true", help="models choose their moves avoiding revisits, as in covrl eval")
    parser.add_argument("--average-symmetries", action="store_true", help="models score their moves over the grid's 8 symmetries, as in covrl eval")
    args = parser.parse_args(argv)
    if not args.agent and not args.model:
        parser.error("give at least one --agent or --model")
    configure_torch()  # one thread, as covrl eval runs its policies
    agents = [timed(make_agent(name, seed=args.seed)) for name in args.agent]
    label = mode_suffix(args.avoid_revisits, args.average_symmetries)
    agents += [timed(load_model_agent(path, name=path + label, seed=args.seed, avoid_revisits=args.avoid_revisits,
                                      average_symmetries=args.average_symmetries)) for path in args.model]  # fmt: skip
    scenarios = read_scenarios(args.scenarios)
    results = run_agents(agents, scenarios, num_envs=args.num_envs, max_steps=args.max_steps)
    print(f"{args.scenarios}: {len(scenarios)} scenarios, --num-envs {args.num_envs}, --max-steps {args.max_steps}")
    for agent, result in zip(agents, results):
        steps = sum(episode.steps for episode in result.episodes)
        success = 100.0 * np.mean([episode.success for episode in result.episodes])
        mean_steps = np.mean([episode.steps for episode in result.episodes if episode.success] or [float("nan")])
        per_step = 1000.0 * agent.planning_seconds / max(steps, 1)  # type: ignore[attr-defined]
        print(f"{agent.name}: success {success:.1f} %, mean steps {mean_steps:.2f}, planning {per_step:.3f} ms per robot step")
    return 0


if __name__ == "__main__":
    sys.exit(main())
