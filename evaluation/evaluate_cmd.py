"""``covrl eval``: evaluate policies and built-in agents on a scenario file, one row each.

Every agent plays one episode per scenario through a simulator (a local simulator process
unless ``--connect`` names one), and the results are printed as a table in the paper's columns
(see :mod:`covrl.evaluation.metrics` for the definitions), optionally with one CSV row and one
trajectory line per episode. Agents ask only for what the simulator offers in its ``hello``
(the ``paper`` observation will do for every built-in agent and shipped model), and an agent
that cannot play on this simulator (a preset it lacks, spaces that do not fit the policy) gets
an error line of its own while the other rows are evaluated.
"""

from __future__ import annotations

import argparse
import re
import sys
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from covrl.agents.batch import AGENTS, Agent, PolicyAgent, make_agent
from covrl.evaluation.episodes import write_trajectories
from covrl.evaluation.metrics import Summary, episode_metrics, summarize
from covrl.evaluation.report import format_table, write_csv
from covrl.evaluation.runner import Evaluation, SessionLike, evaluate
from covrl.rules.episode import episode_cap
from covrl.rules.scenarios import Scenario, read_scenarios


class _AppendAgent(argparse.Action):
    """Collect ``--model`` and ``--agent`` into one list, in command-line order."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, value: Any, option: str | None = None) -> None:
        entries = list(getattr(namespace, self.dest, None) or [])
        entries.append((self.const, value))
        setattr(namespace, self.dest, entries)


def add_eval_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``eval`` to the ``covrl`` subcommands."""
    parser = subparsers.add_parser(
        "eval",
        help="evaluate policies and built-in agents on a scenario file",
        description="Run one episode per scenario for each --model / --agent (one table row each, in the "
        "order given) through a simulator, and print success %, mean steps, coverage %, redundancy %, "
        "best episode, the lower bound on steps, and the paper's redundancy reading.",
    )
    parser.add_argument("--model", dest="agents", action=_AppendAgent, const="model", metavar="PATH", help="a checkpoint written by covrl train (repeatable)")
    parser.add_argument("--agent", dest="agents", action=_AppendAgent, const="agent", metavar="NAME", help=f"a built-in agent: {', '.join(AGENTS)} (repeatable)")
    parser.add_argument("--list-agents", action="store_true", help="print the built-in agent names, one per line, and exit")
    parser.add_argument("--scenarios", metavar="FILE", help="JSON Lines scenario file, e.g. scenarios/open-100.jsonl")
    parser.add_argument("--connect", action="append", metavar="EP", help="Zenoh endpoint of a running simulator (default: start a local one)")
    parser.add_argument("--sim", metavar="ID", help="id of the simulator to use (default: the first one found)")
    parser.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration file")
    parser.add_argument("--csv", metavar="OUT", help="write one CSV row per episode")
    parser.add_argument("--trajectories", metavar="OUT", help="write one JSON line per episode (positions and actions)")
    parser.add_argument("--deterministic", action="store_true", help="policies take their most likely action instead of sampling")
    parser.add_argument("--avoid-revisits", action="store_true",
                        help="policies take their most likely move among those that lead where the robot has been least "
                        "often (cell and covered count, from its memory; never a move its rays show blocked): a rule on "
                        "top of the policy, deterministic")  # fmt: skip
    parser.add_argument("--average-symmetries", action="store_true",
                        help="policies of the local observation score each move by their log-probabilities averaged "
                        "over the grid's 8 rotations and reflections of what the robot sees (8 network passes in one "
                        "batch); with --avoid-revisits the rule chooses on these scores")  # fmt: skip
    parser.add_argument("--num-envs", type=int, default=64, metavar="N", help="the most scenarios played at once (default %(default)s; fewer when the simulator refuses that many on a large grid)")
    parser.add_argument("--max-steps", type=int, metavar="N", help="episode cap (default: the grid's, 500 steps per 81 cells rounded up: the paper's 500 on 9 x 9)")
    parser.add_argument("--initial-coverage", choices=("start", "window"), default="start", help="coverage at reset for built-in agents (default %(default)s, the paper's); policies use their training setting")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random agent and of policies' sampled actions (default %(default)s)")
    parser.add_argument("--repeat", type=int, default=1, metavar="N",
                        help="evaluate each agent N times, with seeds --seed, --seed + 1, ...: one row per seed, then "
                        "each agent's mean and range over them (the sampled moves differ, the layouts do not; default 1)")  # fmt: skip
    parser.set_defaults(func=run_eval, agents=None)
    return parser


def run_eval(args: argparse.Namespace) -> int:
    """``covrl eval``: print the table; write the CSV and trajectories when asked.

    :return: 0 on success, 2 on bad arguments or files or an unreachable simulator (as
        ``covrl train``), 1 when the simulator fails or an agent could not be evaluated (the
        other rows are printed).
    """
    from covrl.protocol.errors import ProtocolError, SimulatorUnreachable

    if args.list_agents:
        print("\n".join(AGENTS))
        return 0
    if not args.agents:
        return _usage("give at least one --model PATH or --agent NAME (see --list-agents)")
    if not args.scenarios:
        return _usage("give --scenarios FILE, e.g. --scenarios scenarios/open-100.jsonl")
    if args.num_envs < 1 or args.repeat < 1 or (args.max_steps is not None and args.max_steps < 1):
        return _usage("--num-envs, --repeat and --max-steps must be positive")
    for option, out in (("--csv", args.csv), ("--trajectories", args.trajectories)):
        problem = _unwritable(out)
        if problem:  # said before the evaluation, not after it
            return _usage(f"{option} {out}: {problem}")
    try:
        scenarios = read_scenarios(args.scenarios)
        sizes = {(s.width, s.height) for s in scenarios}
        if len(sizes) > 1:
            raise ValueError(f"{args.scenarios} mixes grid sizes {sorted(sizes)}; use one size per file")
        seeds = range(args.seed, args.seed + args.repeat)
        agents = [_build_agent(kind, value, args, seed) for kind, value in args.agents for seed in seeds]
    except (OSError, ValueError) as exc:
        return _usage(str(exc))
    cap = episode_cap(scenarios[0].width, scenarios[0].height) if args.max_steps is None else args.max_steps
    if any(kind == "model" for kind, _ in args.agents):
        from covrl.agents.torch_settings import configure_torch

        configure_torch()  # one thread, as in training: the simulator process needs the other core
    try:
        results = run_agent_rows(agents, scenarios, args.connect, args.sim, args.zenoh_config, args.num_envs, cap)
    except (ProtocolError, RuntimeError) as exc:
        print(f"covrl eval: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, SimulatorUnreachable) else 1
    rows, summaries, failed = [], [], []
    for result in results:
        if isinstance(result, AgentFailure):
            failed.append(result)
            continue
        metrics = [episode_metrics(e, scenarios[e.scenario]) for e in result.episodes]
        rows.extend(zip(result.episodes, metrics))
        summaries.append(summarize(result.agent, metrics))
    print(f"{args.scenarios}: {len(scenarios)} scenarios, one episode each, max {cap} steps")
    if summaries:
        print(format_table(summaries))
    if args.repeat > 1:
        print(format_repeats(summaries))
    for failure in failed:  # the rows that could not be evaluated, one line each
        print(f"covrl eval: {failure.agent}: not evaluated: {failure.message}", file=sys.stderr)
    try:
        if args.csv:
            write_csv(args.csv, rows)
        if args.trajectories:
            write_trajectories(args.trajectories, [episode for episode, _ in rows])
    except OSError as exc:  # the table above is printed: only the file is missing
        return _usage(f"could not write {exc.filename or 'the output file'}: {exc.strerror or exc}")
    return 1 if failed else 0


def _unwritable(out: str | None) -> str:
    """Why the output file ``out`` could not be written (its folder cannot be created, or it is a
    folder), or ``""``. The folder is created here, as writing it would."""
    if not out:
        return ""
    path = Path(out)
    if path.is_dir():
        return "is a directory; give a file name"
    if path.parent.exists() and not path.parent.is_dir():
        return f"{path.parent} is a file, not a folder"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"cannot create its folder {path.parent} ({exc.strerror or exc})"
    return ""


def _usage(message: str) -> int:
    print(f"covrl eval: {message}", file=sys.stderr)
    return 2


def _build_agent(kind: str, value: str, args: argparse.Namespace, seed: int) -> Agent:
    """The agent of one ``--model`` or ``--agent``, drawing with ``seed``; its label names the seed under ``--repeat``."""
    label = value + (mode_suffix(args.avoid_revisits, args.average_symmetries) if kind == "model" else "")
    name = label if args.repeat == 1 else f"{label} {_SEED_TAG.format(seed)}"
    if kind == "agent":
        agent = make_agent(value, seed=seed)
        agent.initial_coverage = args.initial_coverage
        agent.name = name
        return agent
    return load_model_agent(value, deterministic=args.deterministic, name=name, seed=seed, avoid_revisits=args.avoid_revisits,
                            average_symmetries=args.average_symmetries)  # fmt: skip


def mode_suffix(avoid_revisits: bool, average_symmetries: bool) -> str:
    """How a model's row label says it chooses its moves: `` (avoiding revisits, 8 symmetries)``, or nothing."""
    modes = ["avoiding revisits"] * avoid_revisits + ["8 symmetries"] * average_symmetries
    return f" ({', '.join(modes)})" if modes else ""


#: How a row label names its seed under ``--repeat``, and the pattern that takes it off again.
_SEED_TAG = "[seed {}]"
_SEED_LABEL = re.compile(r" \[seed -?\d+\]$")


def format_repeats(summaries: Sequence[Summary]) -> str:
    """One line per agent of the ``--repeat`` rows (labels ending in ``[seed N]``): the mean,
    lowest and highest success % and mean steps over its seeds."""
    groups: dict[str, list[Summary]] = {}
    for summary in summaries:
        groups.setdefault(_SEED_LABEL.sub("", summary.agent), []).append(summary)
    lines = []
    for name, group in groups.items():
        success, steps = [s.success for s in group], [s.mean_steps for s in group]
        lines.append(
            f"{name}: over {len(group)} seeds, success {sum(success) / len(group):.2f}% ({min(success):g}-{max(success):g}), "
            f"mean steps {sum(steps) / len(group):.2f} ({min(steps):.2f}-{max(steps):.2f})"
        )
    return "\n".join(lines)


def load_model_agent(
    path: str | Path,
    deterministic: bool = False,
    name: str | None = None,
    seed: int | None = 0,
    avoid_revisits: bool = False,
    average_symmetries: bool = False,
) -> PolicyAgent:
    """A trained policy from a ``covrl train`` checkpoint, with the environment settings it carries.

    :param seed: seed of the sampled actions (see :class:`~covrl.agents.batch.PolicyAgent`).
    :param avoid_revisits: choose moves by the revisit rule (:mod:`covrl.agents.revisits`).
    :param average_symmetries: score moves averaged over the grid's symmetries (:mod:`covrl.agents.symmetries`).

    :raises ValueError: when there is no checkpoint at ``path``, or the revisit rule or the symmetry
        averaging does not fit the policy.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no checkpoint at {path}; train one with: covrl train --out runs/NAME")
    from covrl.agents.checkpoints import load_policy

    model, settings = load_policy(path, device="cpu")
    return PolicyAgent(
        model, settings.get("env", {}), name=name or str(path), deterministic=deterministic, seed=seed,
        avoid_revisits=avoid_revisits, average_symmetries=average_symmetries,
    )  # fmt: skip


@dataclass
class AgentFailure:
    """An agent that could not be evaluated on this simulator (its row is an error).

    :param agent: the agent's row label.
    :param message: why, in one line.
    :param error: the exception behind it.
    """

    agent: str
    message: str
    error: BaseException | None = None


def run_agents(
    agents: list[Agent],
    scenarios: list[Scenario],
    connect: list[str] | None = None,
    sim_id: str | None = None,
    zenoh_config: str | None = None,
    num_envs: int = 64,
    max_steps: int | None = None,
) -> list[Evaluation]:
    """Evaluate each agent in its own session on one simulator (a local process unless ``connect``).

    :return: one :class:`Evaluation` per agent, in order.
    :raises ProtocolError, ValueError, RuntimeError: the error of the first agent that could not be
        evaluated (see :func:`run_agent_rows`).
    """
    results = run_agent_rows(agents, scenarios, connect, sim_id, zenoh_config, num_envs, max_steps)
    for result in results:
        if isinstance(result, AgentFailure):
            raise result.error or ValueError(f"{result.agent}: {result.message}")
    return results  # type: ignore[return-value]


def run_agent_rows(
    agents: list[Agent],
    scenarios: list[Scenario],
    connect: list[str] | None = None,
    sim_id: str | None = None,
    zenoh_config: str | None = None,
    num_envs: int = 64,
    max_steps: int | None = None,
) -> list[Evaluation | AgentFailure]:
    """Evaluate each agent in its own session on one simulator (a local process unless ``connect``).

    An agent the simulator cannot serve (a preset missing from its ``hello``, settings it
    refuses, spaces that do not fit the policy, a simulator that breaks the scenario order)
    becomes an :class:`AgentFailure` and the next agent is evaluated; a simulator that is lost
    or unreachable ends the whole evaluation.

    :return: one :class:`Evaluation` or :class:`AgentFailure` per agent, in order.
    :raises ProtocolError: when the simulator is unreachable or lost.
    """
    from covrl.protocol.client import SimClient
    from covrl.protocol.errors import ProtocolError, RequestTimeout, SimulatorLost, SimulatorUnreachable

    with ExitStack() as stack:
        if not connect:
            from covrl.protocol.local import LocalSimulator

            local = stack.enter_context(LocalSimulator(extra_args=["--max-envs", str(max(num_envs, 1))]))
            connect, sim_id = [local.endpoint], local.sim_id
        client = stack.enter_context(SimClient(connect, sim_id=sim_id, zenoh_config=zenoh_config))
        limit = int(client.hello.get("limits", {}).get("max_envs_per_session", num_envs))
        num_envs = min(num_envs, limit)
        results: list[Evaluation | AgentFailure] = []
        for agent in agents:
            progress = _progress(agent.name, len(scenarios))
            try:
                results.append(evaluate(_opener(client, agent), agent, scenarios, num_envs, max_steps, progress))
            except (SimulatorLost, SimulatorUnreachable, RequestTimeout):
                raise
            except ProtocolError as exc:
                results.append(AgentFailure(agent.name, f"{exc.message} ({exc.code})", exc))
            except (ValueError, RuntimeError) as exc:
                results.append(AgentFailure(agent.name, str(exc), exc))
            finally:
                if progress is not None:
                    sys.stderr.write("\n")
        return results


def _opener(client: Any, agent: Agent) -> Callable[[dict[str, Any]], SessionLike]:
    """``open_session`` for :func:`~covrl.evaluation.runner.evaluate`: check the presets against ``hello``,
    create the session, and let the agent refuse it (closing it then)."""
    from covrl.protocol.presets import check_presets

    def open_session(settings: dict[str, Any]) -> SessionLike:
        check_presets(client, settings)
        session = client.create(**settings)
        try:
            agent.check_session(session)
        except BaseException:
            session.close()
            raise
        return session

    return open_session


def _progress(name: str, total: int) -> Callable[[int], None] | None:
    """A progress printer on stderr when it is a terminal, else None."""
    if not sys.stderr.isatty():
        return None

    def show(done: int) -> None:
        sys.stderr.write(f"\r{name}: {done}/{total} episodes")
        sys.stderr.flush()

    return show
