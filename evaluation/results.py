"""``covrl results``: RESULTS.md, regenerated from the shipped models and the scenario sets.

For each of the repository's scenario sets (the paper's three evaluations) it evaluates every
model under ``models/`` (sampling actions, taking the most likely one, and the most likely one that
does not lead back where the robot has been: :mod:`covrl.agents.revisits`), the random agent and
the classical ``rollout`` planner through a local simulator process. RESULTS.md then gives the
paper's Tables 3 to 7 row by row, each beside covrl's model of the same algorithm, setting and
step count, with the training time it took here, and beside Tables 3 and 5 the training curves
and the training success rates that each row's mean reward and length allow (:mod:`covrl.evaluation.indicators`);
then the full table of every model and planner per set, with a GIF of a typical episode; then
the size-free models beside the classical planners on the larger grids and floors of ``scenarios/``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from covrl.agents.batch import Agent, make_agent
from covrl.evaluation.cache import EvaluationCache, file_digest
from covrl.evaluation.evaluate_cmd import load_model_agent, run_agents
from covrl.evaluation.runner import Evaluation
from covrl.evaluation.indicators import SuccessBounds, checkpoint_success_bounds, paper_success_bounds
from covrl.evaluation.metrics import Summary, episode_metrics, summarize
from covrl.evaluation.paper import EVALUATION_ROWS, TABLE_SETS, TRAINING_ROWS, TRAINING_TITLES, PaperRow, row_model
from covrl.evaluation.report import format_markdown
from covrl.rules.episode import episode_cap
from covrl.rules.files import write_atomic
from covrl.rules.scenarios import read_scenarios


#: How every model plays every set, one row each: the row label's suffix and the agent's options.
MODES: dict[str, dict[str, bool]] = {
    "sampled": {"deterministic": False},
    "most likely action": {"deterministic": True},
    "avoiding revisits": {"avoid_revisits": True},
}
#: The rows of the models of the ``local`` observation besides :data:`MODES`: the grid's symmetries averaged.
LOCAL_MODES: dict[str, dict[str, bool]] = {
    "8 symmetries": {"average_symmetries": True},
    "avoiding revisits, 8 symmetries": {"avoid_revisits": True, "average_symmetries": True},
}


@dataclass(frozen=True)
class ModelInfo:
    """A shipped model: its name, what it was trained as, and what its checkpoint recorded."""

    name: str
    path: Path
    algo: str
    obstacles: object
    observation: str
    width: int
    max_steps: int | None
    steps: int
    training: dict | None
    train_seconds: float | None
    training_bounds: SuccessBounds | None

    @classmethod
    def read(cls, path: Path) -> "ModelInfo":
        """The model at ``path``, from the settings its checkpoint carries."""
        from covrl.agents.checkpoints import read_settings  # SB3 and torch: not for every covrl command's start

        settings = read_settings(path)
        env = settings.get("env", {})
        return cls(
            name=path.stem,
            path=path,
            algo=str(settings.get("algo")),
            obstacles=env.get("obstacles"),
            observation=str(env.get("observation", "paper")),
            width=int(env.get("width", 9)),
            max_steps=env.get("max_steps"),
            steps=int(settings.get("num_timesteps", 0)),
            training=settings.get("training"),
            train_seconds=settings.get("train_seconds"),
            training_bounds=checkpoint_success_bounds(settings),
        )


#: Where ``covrl results`` keeps its finished evaluations unless told otherwise (git ignores it).
DEFAULT_CACHE = ".cache/results"

#: The scenario sets beyond the paper's 9 x 9 grid (``scenarios/README.md``), by file: the size-free
#: models, the random agent and the classical planners are evaluated on those in the folder.
BEYOND_SETS: dict[str, str] = {
    "grid16-obstacles16-100.jsonl": "16 x 16, 16 random obstacles (6%), 100 layouts",
    "grid16-obstacles32-100.jsonl": "16 x 16, 32 random obstacles (12%), 100 layouts",
    "grid32-obstacles61-50.jsonl": "32 x 32, 61 random obstacles (6%), 50 layouts",
    "grid32-obstacles123-50.jsonl": "32 x 32, 123 random obstacles (12%), 50 layouts",
    "rooms16-100.jsonl": "16 x 16 floors of rooms, 100 layouts",
    "aisles16-100.jsonl": "16 x 16 floors of shelf aisles, 100 layouts",
    "rooms32-50.jsonl": "32 x 32 floors of rooms, 50 layouts",
    "aisles32-50.jsonl": "32 x 32 floors of shelf aisles, 50 layouts",
}
#: The built-in agents beside the models: the random baseline and the classical planners, on the
#: paper's sets and beyond 9 x 9.
PAPER_BASELINES = ("random", "rollout")
BEYOND_BASELINES = ("random", "frontier", "rollout")


def write_results(models_dir: Path, scenarios_dir: Path, out: Path, figures: Path, num_envs: int = 64,
                  cache: EvaluationCache | None = None) -> Path:
    """Evaluate everything and write ``out`` (Markdown) and the episode GIFs under ``figures``.

    The document has three parts: the paper's Tables 3 to 7, each row beside covrl's model of the
    same algorithm, setting and step count (:mod:`covrl.evaluation.paper`), with training curves beside
    the training tables; every model and the classical planners on each of the paper's sets; and,
    on the :data:`BEYOND_SETS` present in ``scenarios_dir``, the size-free models beside the
    classical planners.

    :param cache: evaluations already made with the same agents, scenario files and code are
        taken from it, and the others are added to it (:mod:`covrl.evaluation.cache`), each as soon as
        it is finished, so that an interrupted run loses only the agent it was playing; None: evaluate all.
    :return: the path written.
    """
    from covrl.agents.memory import SIZE_FREE_OBSERVATIONS
    from covrl.agents.torch_settings import configure_torch
    from covrl.protocol.local import LocalSimulator

    configure_torch()  # one thread, as in training: the simulator process needs the other core
    models = [ModelInfo.read(path) for path in sorted(models_dir.glob("*.zip"))]
    started = time.time()
    summaries: dict[str, dict[str, Summary]] = {}  # set file -> agent label -> summary
    full_sections = []
    # One simulator process for the whole run; every agent gets its own session on it.
    with LocalSimulator(extra_args=["--max-envs", str(max(num_envs, 1))]) as sim:
        run = _Run(sim.endpoint, sim.sim_id, num_envs, cache)
        for table, (file, title) in TABLE_SETS.items():
            section, summaries[file] = _set_section(file, title.split(": ", 1)[1], PAPER_BASELINES, models,
                                                    scenarios_dir, out, figures, run)  # fmt: skip
            full_sections.append(section)
        size_free = [m for m in models if m.observation in SIZE_FREE_OBSERVATIONS]
        beyond: dict[str, dict[str, Summary]] = {}
        beyond_sections = []
        for file, title in BEYOND_SETS.items():
            if (scenarios_dir / file).is_file():
                section, beyond[file] = _set_section(file, title, BEYOND_BASELINES, size_free, scenarios_dir, out,
                                                     figures, run, strip=True)  # fmt: skip
                beyond_sections.append(section)

    header = [
        "# Results",
        "",
        "Generated by `covrl results` from the models in `models/` (see `models/README.md` for how each was",
        "trained) and the scenario sets in `scenarios/`; every evaluation row is one episode per layout",
        "through a simulator process, episode cap 500 on the paper's 9 x 9 grid (beyond it the grid's cap,",
        "`rules/episode.py`), sampled actions unless a row says otherwise",
        f"(`covrl eval --seed 0`). Evaluation took {time.time() - started:.0f} s{_cached(cache)}. Columns: see the README's",
        "Evaluation section.",
        "",
        "## The paper's experiments, row by row",
        "",
        "Each of the paper's rows beside covrl's model of the same algorithm, setting and step count",
        "(the paper's observation, reward and hyperparameters; `models/paper-*.zip`). *trained in*: the",
        "wall time of that model's training here (2 CPU cores, the simulator a separate process).",
        "",
    ]
    paper_sections = []
    for table in (3, 4, 5, 6, 7):
        if table in TRAINING_TITLES:
            paper_sections.append(_training_table(table, models, out))
        else:
            paper_sections.append(_evaluation_table(table, models, summaries[TABLE_SETS[table][0]]))
    body = header + paper_sections + ["## Every model and the classical planners on each set", ""] + full_sections
    if beyond:
        body += _beyond_part(beyond, size_free) + beyond_sections
    return write_atomic(out, "\n".join(body) + "\n")


def _set_section(
    file: str, title: str, baselines: tuple[str, ...], models: list[ModelInfo], scenarios_dir: Path, out: Path,
    figures: Path, run: "_Run", strip: bool = False,
) -> tuple[str, dict[str, Summary]]:
    """Evaluate the ``baselines`` and every model (in each of the :data:`MODES`, and of the
    :data:`LOCAL_MODES` for models of the ``local`` observation) on one set.

    :param run: the simulator, the number of environments and the cache of the evaluations.
    :param strip: show the typical episode as a PNG strip of snapshots (for long episodes on large
        grids, whose GIF would weigh megabytes) instead of a GIF of every step.
    :return: the set's Markdown section (its table, and a GIF or strip of the best learned agent's
        median success), and each agent's summary by row label.
    """
    from covrl.evaluation.render import render_episode

    scenarios = read_scenarios(scenarios_dir / file)
    agents = [_Planned(name, lambda name=name: make_agent(name), {"agent": name, "seed": 0}) for name in baselines]
    for model in models:
        digest = file_digest(model.path)
        for mode, options in (MODES | LOCAL_MODES if model.observation == "local" else MODES).items():
            label = f"{model.name} ({mode})"
            build = lambda path=model.path, options=options, label=label: load_model_agent(path, name=label, **options)  # noqa: E731
            agents.append(_Planned(label, build, {"model": digest, "seed": 0, **options}))
    evaluations, cached = run.evaluate(agents, scenarios, scenarios_dir / file)
    by_agent, best = {}, None
    for evaluation in evaluations:
        metrics = [episode_metrics(e, scenarios[e.scenario]) for e in evaluation.episodes]
        by_agent[evaluation.agent] = summarize(evaluation.agent, metrics)
        if evaluation.agent not in baselines:
            key = (by_agent[evaluation.agent].success, -by_agent[evaluation.agent].mean_steps)
            if best is None or key > best[0]:
                best = (key, evaluation)
    lines = [f"### {title} (`scenarios/{file}`)", "", format_markdown(list(by_agent.values())), ""]
    if best is not None:
        successes = sorted((e for e in best[1].episodes if e.success), key=lambda e: e.steps)
        if successes:
            typical = successes[len(successes) // 2]  # the median successful episode
            figure = figures / f"{Path(file).stem}.{'png' if strip else 'gif'}"
            scenario = scenarios[typical.scenario]
            render_episode(typical, scenario, figure, cell=max(8, 288 // scenario.width) if strip else 32)
            lines += [f"A typical episode of {best[1].agent} (median length of its successes, {typical.steps} steps):", ""]
            lines += [f"![{title}]({_link(figure, out)})", ""]
    print(f"{file}: {len(scenarios)} layouts x {len(agents)} agents done ({cached} from the cache)", file=sys.stderr)
    return "\n".join(lines), by_agent


@dataclass(frozen=True)
class _Planned:
    """An agent to evaluate: its row label, how to build it, and what identifies it in the cache."""

    label: str
    build: Callable[[], Agent]
    identity: dict


@dataclass
class _Run:
    """Where a ``covrl results`` run evaluates: one simulator, ``num_envs`` environments per
    session, and the cache (None: evaluate everything, store nothing)."""

    connect: str
    sim_id: str
    num_envs: int
    cache: EvaluationCache | None

    def evaluate(self, agents: list[_Planned], scenarios: list, scenarios_file: Path) -> tuple[list[Evaluation], int]:
        """Each agent's evaluation, in order, from the cache where it holds one, else run.

        Each one is stored as soon as it is finished, so an interrupted run loses at most the
        agent it was playing, and a progress line per agent goes to stderr.

        :return: the evaluations and how many came from the cache.
        """
        cache = self.cache
        keys = [cache.key({"label": a.label, **a.identity}, scenarios_file, self.num_envs) if cache else None for a in agents]
        found = [cache.get(key) if cache else None for key in keys]
        todo = [i for i, evaluation in enumerate(found) if evaluation is None]
        for n, i in enumerate(todo, 1):
            started = time.time()
            (found[i],) = run_agents([agents[i].build()], scenarios, [self.connect], self.sim_id, num_envs=self.num_envs)
            if cache is not None:
                cache.put(keys[i], found[i])
            print(f"{scenarios_file.name}: {agents[i].label} evaluated in {time.time() - started:.0f} s "
                  f"({n} of {len(todo)} to run)", file=sys.stderr)  # fmt: skip
        return found, len(agents) - len(todo)  # type: ignore[return-value]


def _cached(cache: EvaluationCache | None) -> str:
    """How many evaluations came from the cache, for the document's header (nothing without one)."""
    if cache is None or not cache.hits:
        return ""
    return f" ({cache.hits} of {cache.hits + cache.misses} evaluations taken from the cache of earlier runs)"


def _beyond_part(beyond: dict[str, dict[str, Summary]], size_free: list[ModelInfo]) -> list[str]:
    """The heading of the beyond-9 x 9 part and its table of every agent on every set: success % /
    mean steps, and the mean steps over ``rollout``'s on the same set."""
    names = ", ".join(f"`{m.name}`" for m in size_free) or "none in this folder"
    files = list(beyond)
    lines = [
        "## Beyond 9 x 9: larger grids and floors",
        "",
        "The models whose observation is the same on every grid (size-free: " + names + ") beside the",
        "random agent and the classical planners `frontier` and `rollout`, on the larger sets of",
        "`scenarios/README.md`, which no training run used. The episode cap is the grid's "
        f"({episode_cap(16, 16):,} steps on",
        f"16 x 16, {episode_cap(32, 32):,} on 32 x 32). Each cell: success % / mean steps, and the",
        "mean steps over `rollout`'s where both covered every layout.",
        "",
        "| agent | " + " | ".join(f"`{Path(file).stem}`" for file in files) + " |",
        "|---|" + "---|" * len(files),
    ]
    labels = list(dict.fromkeys(label for file in files for label in beyond[file]))
    for label in labels:
        cells = []
        for file in files:
            summary, rollout = beyond[file].get(label), beyond[file].get("rollout")
            if summary is None:
                cells.append("-")
                continue
            both = rollout is not None and label != "rollout" and summary.success == rollout.success == 100
            ratio = f" ({summary.mean_steps / rollout.mean_steps:.2f}x)" if both else ""
            cells.append(f"{summary.success:g} / {summary.mean_steps:.2f}{ratio}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines + [""]


def _paper_models(models: list[ModelInfo], algo: str, obstacles: int) -> list[ModelInfo]:
    """The models trained like the paper in one setting, on the paper observation.

    ``paper-<algo>-...`` keeps the paper's hyperparameters; ``<algo>-...`` is a documented variant
    of them (``a2c-nsteps32-500k``, models/README.md).
    """
    return sorted(
        (m for m in models if m.name.startswith((f"paper-{algo}-", f"{algo}-")) and m.algo == algo
         and m.observation == "paper" and m.obstacles == obstacles),
        key=lambda m: (m.steps, m.name),
    )  # fmt: skip


def _matched(rows: tuple[PaperRow, ...], table: int, models: list[ModelInfo]) -> list[tuple[PaperRow | None, ModelInfo | None]]:
    """The table's paper rows, each with its covrl model (or None), then covrl's other paper-like models."""
    by_name = {m.name: m for m in models}
    pairs: list[tuple[PaperRow | None, ModelInfo | None]] = []
    used: set[str] = set()
    for row in (r for r in rows if r.table == table):
        name = row_model(row)
        model = by_name.get(name) if name else None
        pairs.append((row, model))
        if model is not None:
            used.add(model.name)
        # covrl's models of the same algorithm and setting with no paper row of their own (a
        # run on its way to the next milestone, a documented variant) follow the row before them.
        if row.algo is not None and not any(r.table == table and r.algo == row.algo and (r.steps or 0) > (row.steps or 0) for r in rows):
            trained = row.obstacles if row.trained_obstacles is None else row.trained_obstacles
            for extra in _paper_models(models, row.algo, trained):
                if extra.name not in used:
                    pairs.append((None, extra))
                    used.add(extra.name)
    return pairs


def _absent(row: PaperRow | None, models: list[ModelInfo]) -> str:
    """What the covrl cell of a paper row without a model of its own says: a variant of the same
    algorithm, setting and step count when there is one (it has its own row below), else that
    nothing was trained yet."""
    if row is None or row.algo is None or row.steps is None:
        return "not trained yet"
    trained = row.obstacles if row.trained_obstacles is None else row.trained_obstacles
    variants = [m.name for m in _paper_models(models, row.algo, trained)
                if not m.name.startswith("paper-") and abs(m.steps - row.steps) <= 0.01 * row.steps]  # fmt: skip
    if not variants:
        return "not trained yet"
    return f"not trained with the paper's hyperparameters; a variant: `{variants[0]}` (its row below)"


def _trained_in(model: ModelInfo | None) -> str:
    if model is None:
        return "-"
    if model.train_seconds is None:
        return "not recorded"
    return f"{model.train_seconds / 60:.1f} min"


def _model_label(row: PaperRow | None, model: ModelInfo | None) -> str:
    if row is not None:
        return row.label
    assert model is not None
    if not model.name.startswith("paper-"):
        return f"covrl only: `{model.name}` ({_steps(model.steps)} steps; not the paper's hyperparameters, see models/README.md)"
    return f"covrl only: `{model.name}` ({_steps(model.steps)} steps; the paper has no row)"


def _steps(steps: int) -> str:
    return f"{steps / 1e6:.2f}M" if steps >= 1_000_000 else f"{steps / 1e3:.0f}k"


def _training_table(table: int, models: list[ModelInfo], out: Path) -> str:
    lines = [f"### {TRAINING_TITLES[table]}", "",
             "Mean reward and mean episode length of the last 100 training episodes when the model was saved,",
             "and the training success rates these two means allow under the paper's reward",
             "(`evaluation/indicators.py`; the paper's episodes cut at 500 steps, covrl's at their own cap).", "",
             "| row | paper: mean reward / length | success they allow | covrl: mean reward / length "
             "| success they allow | covrl model | trained in |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    curves = []
    for row, model in _matched(TRAINING_ROWS, table, models):
        paper, paper_allow = "-", "-"
        if row is not None:
            paper = f"{row.numbers[0]:.2f} / {row.numbers[1]:.2f}"
            paper_allow = paper_success_bounds(row.numbers[0], row.numbers[1], row.obstacles).describe()
        ours_allow = "-"
        if model is None:
            ours, name = _absent(row, models), "-"
        else:
            name = f"`{model.name}`"
            ours = ("not recorded" if not model.training
                    else f"{model.training['ep_rew_mean']:.2f} / {model.training['ep_len_mean']:.2f}")  # fmt: skip
            ours_allow = model.training_bounds.describe() if model.training_bounds else "-"
            curve = model.path.with_suffix(".curves.png")
            if curve.exists():
                curves.append(f"![{model.name}]({_link(curve, out)})")
        lines.append(f"| {_model_label(row, model)} | {paper} | {paper_allow} | {ours} | {ours_allow} | {name} "
                     f"| {_trained_in(model)} |")  # fmt: skip
    lines.append("")
    if curves:
        lines += ["Training curves (mean reward and mean episode length against steps, as in the paper's figures):", ""]
        lines += [*curves, ""]
    return "\n".join(lines)


def _evaluation_table(table: int, models: list[ModelInfo], by_agent: dict[str, Summary]) -> str:
    file, title = TABLE_SETS[table]
    lines = [f"### {title} (`scenarios/{file}`)", "",
             "success % / mean steps / coverage % / redundancy % / best episode", "",
             "| row | paper | covrl | covrl model | trained in |", "|---|---|---|---|---|"]  # fmt: skip
    for row, model in _matched(EVALUATION_ROWS, table, models):
        paper = " / ".join("-" if v is None else f"{v:g}" for v in row.numbers) if row is not None else "-"
        if row is not None and row.algo is None:
            summary, name = by_agent.get("random"), "`random` agent"
        elif model is None:
            summary, name = None, "-"
        else:
            summary, name = by_agent.get(f"{model.name} (sampled)"), f"`{model.name}`"
        ours = _absent(row, models) if summary is None else (
            f"{summary.success:g} / {summary.mean_steps:.2f} / {summary.coverage:.2f} / {summary.redundancy:.2f} / "
            f"{'-' if summary.best is None else summary.best}"
        )
        lines.append(f"| {_model_label(row, model)} | {paper} | {ours} | {name} | {_trained_in(model)} |")
    lines.append("")
    return "\n".join(lines)


def _link(path: Path, document: Path) -> str:
    """``path`` relative to the folder of ``document``, for a Markdown link."""
    return Path(os.path.relpath(path.resolve(), document.resolve().parent)).as_posix()


def add_results_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``results`` to the ``covrl`` subcommands."""
    parser = subparsers.add_parser(
        "results",
        help="regenerate RESULTS.md from the shipped models and the scenario sets",
        description="Evaluate every model in --models, the random agent and the rollout planner on the "
        "paper's three scenario sets and write RESULTS.md beside the paper's numbers; then the size-free "
        "models (observation local) beside the random agent and the frontier and rollout planners on the "
        "larger grids and floors of --scenarios.",
    )
    parser.add_argument("--models", default="models", metavar="DIR", help="folder of model zips (default %(default)s)")
    parser.add_argument("--scenarios", default="scenarios", metavar="DIR", help="folder of the scenario sets (default %(default)s)")
    parser.add_argument("--out", default="RESULTS.md", metavar="FILE", help="Markdown file to write (default %(default)s)")
    parser.add_argument("--figures", default="results", metavar="DIR", help="folder for the episode GIFs (default %(default)s)")
    parser.add_argument("--cache", default=DEFAULT_CACHE, metavar="DIR",
                        help="folder of finished evaluations, reused while the agent, the scenario file and the code "
                        "that plays the episodes are unchanged (default %(default)s)")  # fmt: skip
    parser.add_argument("--no-cache", action="store_true", help="evaluate everything again, and store nothing")
    parser.set_defaults(func=run_results)
    return parser


def run_results(args: argparse.Namespace) -> int:
    """``covrl results``: write RESULTS.md; 2 when a folder is missing, 130 when interrupted (Ctrl-C)."""
    for folder in (args.models, args.scenarios):
        if not Path(folder).is_dir():
            print(f"covrl results: no folder {folder}; run it from the repository's root", file=sys.stderr)
            return 2
    out = Path(args.out).resolve()
    figures = Path(args.figures).resolve()
    cache = None if args.no_cache else EvaluationCache(args.cache)
    try:
        written = write_results(Path(args.models), Path(args.scenarios), out, figures, cache=cache)
    except KeyboardInterrupt:
        kept = "nothing was kept (--no-cache)" if cache is None else (
            f"the evaluations finished so far are in {cache.folder}; the same command goes on from them")
        print(f"covrl results: interrupted before {args.out} was written; {kept}", file=sys.stderr)
        return 130
    print(f"wrote {written}")
    return 0
