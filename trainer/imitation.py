"""Imitation of a classical planner (DAgger): a learned planner's fast start.

The student is the very policy ``covrl train --algo maskable_ppo`` trains (SB3's
``MaskablePPO`` with its ``MlpPolicy``), on the ``egocentric`` observation, stepping remote
simulators through :class:`~covrl.trainer.vec_env.RemoteVecEnv` like any training run (the simulators
give the paper's observation; the robot's memory, :mod:`covrl.agents.memory`, adds the rest). The teacher
is the project's ``rollout`` planner (:class:`covrl.agents.planners.RolloutPlanner`), and it sees
exactly what the student sees: its map is read back out of the student's observation
(:func:`covrl.rules.observation.egocentric_memory`), so the student can, in principle, imitate
it perfectly and the result stays map-less.

DAgger (Ross et al., 2011), one round after another:

1. play ``steps / rounds`` environment steps: the teacher's moves in the first round (with
   some random safe moves), the student's own (most likely, or sampled with ``sample``; always
   masked) moves afterwards, so that later rounds visit the states its own mistakes lead to;
2. label every visited state with *all* the moves the teacher rates best (the rollout's
   shortest simulated coverage; there are often ties), and keep every round's states, each
   once, a state seen again (a loop) weighing more;
3. fit the actor on all of them, maximising the probability the masked policy gives to the
   set of best moves, and the critic on the discounted returns of the episodes played.

``init`` starts from an earlier run's policy instead, every round played by the student.
With ``symmetries`` (``local`` observation only), every state of a minibatch is shown turned or
mirrored by one of the grid's eight symmetries drawn at random, its labels turned with it
(:func:`covrl.agents.symmetries.local_symmetries`): eight times the states for the price of one
teacher call. The rollout planner's tie-break orders are not all symmetric, so on the turned map
the planner itself might rate other moves best: the labels are its best moves on the map it saw.
With ``sizes``, every round plays one session per grid size (random obstacles), and with
``floors`` one more per size and floor kind, whose session deals layouts of
:func:`covrl.rules.floors.training_floors` (rooms behind walls with doorways, shelf aisles).
The result is an ordinary covrl checkpoint: ``covrl eval --model`` evaluates it, and
``covrl train --resume`` continues it with MaskablePPO on the real reward (the hyperparameters
stored in it are those of that PPO phase).
"""

from __future__ import annotations

import contextlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from covrl.agents.checkpoints import algorithm_class, read_settings, save_checkpoint
from covrl.agents.local_window import QUANTUM
from covrl.agents.memory import SIZE_FREE_OBSERVATIONS
from covrl.agents.planner_pool import PlannerPool, PlannerPoolError
from covrl.protocol.errors import ProtocolError
from covrl.protocol.version import PROTOCOL_VERSION
from covrl.rules.files import write_atomic
from covrl.rules.floors import LAYOUTS as FLOOR_LAYOUTS
from covrl.rules.floors import training_floors
from covrl.trainer.hyperparams import model_kwargs, resolve_hyperparams
from covrl.trainer.remote_env import Obstacles, env_settings
from covrl.agents.torch_settings import configure_torch
from covrl.trainer.errors import TrainingStopped, UsageError
from covrl.trainer.simulators import Endpoints, open_simulators
from covrl.trainer.stopping import raise_if_stop_requested
from covrl.agents.symmetries import local_symmetries
from covrl.trainer.teacher import TEACHERS, RolloutTeacher
from covrl.trainer.train import check_not_env_settings, default_run_dir, load_on, make_run_dir


# A state seen again (the student looping through it) weighs up to this many times one seen once.
REPEAT_WEIGHT = 4.0
# Layouts a floor session deals in turn (drawn once per run, from the run's seed).
FLOORS_PER_WORLD = 128


@dataclass
class ImitationResult:
    """What :func:`run_imitation` produced.

    :param run_dir: the run directory.
    :param model_path: the final checkpoint (``<run_dir>/model.zip``).
    :param num_timesteps: environment steps played in all rounds.
    :param wall_time: seconds from the first step to the last save.
    :param rounds: per round: states kept so far, the student's agreement with the teacher
        (on the round's own states, before fitting them, loops counted at every pass), and the
        success rate and mean length of the episodes that ended in the round (the first round:
        the teacher's).
    """

    run_dir: Path
    model_path: Path
    num_timesteps: int
    wall_time: float
    rounds: list[dict[str, float]]


def run_imitation(
    steps: int = 400_000,
    rounds: int = 4,
    n_envs: int = 64,
    obstacles: Obstacles = (0, 10),
    epochs: int = 8,
    noise: float = 0.2,
    teacher_name: str = "rollout",
    batch_size: int = 512,
    learning_rate: float = 1e-3,
    config: str | Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    connect: Endpoints = None,
    sim_id: str | list[str] | None = None,
    zenoh_config: str | None = None,
    seed: int | None = None,
    out: str | Path | None = None,
    init: str | Path | None = None,
    sample: bool = False,
    width: int = 9,
    height: int = 9,
    verbose: int = 1,
    observation: str = "egocentric",
    sizes: list[int] | tuple[int, ...] = (),
    density: tuple[float, float] | None = None,
    floors: list[str] | tuple[str, ...] = (),
    symmetries: bool = False,
    teacher_lookahead: int = 1,
    teacher_processes: int = 0,
    floor_teacher_lookahead: int | None = None,
) -> ImitationResult:
    """
    Train a MaskablePPO policy by DAgger on the ``rollout`` planner (see the module docstring).

    :param steps: environment steps over all rounds (labelled states kept for the fit).
    :param rounds: DAgger rounds; the first is played by the teacher, the rest by the student.
    :param n_envs: environments stepped together.
    :param obstacles: obstacles per layout, or ``[low, high]`` drawn per layout.
    :param epochs: passes over all states kept so far, after each round.
    :param teacher_name: ``"rollout"`` (the planner on the robot's own map) or ``"privileged"``
        (the planner on the true layout; see :class:`RolloutTeacher`).
    :param noise: in the first round, the chance of a random safe move instead of the teacher's.
    :param batch_size: states per gradient step.
    :param learning_rate: Adam's step size for the fit.
    :param config: YAML hyperparameters of MaskablePPO (network, and the PPO phase that may follow).
    :param overrides: ``key=value`` hyperparameter overrides, applied after ``config``.
    :param connect: Zenoh endpoint(s) of a running simulator (``None``: start a local one). Any
        simulator with the ``paper`` observation will do: the egocentric observation and the
        action masks are computed on this side (:mod:`covrl.agents.memory`).
    :param sim_id: the simulator(s) to use.
    :param zenoh_config: Zenoh JSON5 configuration file.
    :param seed: seed of the layouts and the network (``None``: random).
    :param out: run directory (default ``runs/imitation-<obstacles>obs-<timestamp>``).
    :param init: a checkpoint of an earlier ``covrl imitate`` run to go on from: its policy and
        hyperparameters (``config`` and ``overrides`` must not be given), every round played by
        the student, the step count continuing from the checkpoint's.
    :param sample: the student plays moves drawn from its policy (as ``covrl eval`` does by
        default) instead of its most likely ones.
    :param width: grid width in cells.
    :param height: grid height in cells.
    :param verbose: 1 prints one line per round, 0 nothing.
    :param observation: the student's observation: ``"egocentric"`` (the grid's size) or ``"local"``
        (:mod:`covrl.agents.local_window`, the same size on every grid; the teacher then reads the
        robots' memories).
    :param sizes: square grid sides to train on together (``local`` only; ``width``/``height``
        are then ignored): every round plays ``n_envs`` environments of each size, on one
        simulator, ``steps`` split evenly between them.
    :param density: with ``sizes``, the fraction of a grid's cells that are obstacles, ``(low,
        high)``, drawn per layout (instead of ``obstacles``).
    :param floors: with ``sizes``, floor kinds (``"rooms"``, ``"aisles"``) to train on as well:
        for each size and kind, ``n_envs`` more environments that deal ``FLOORS_PER_WORLD``
        generated floors. A floor session whose layouts exceed the simulator's work budget is
        refused by it (fewer ``n_envs``, smaller sizes, or a larger ``--max-request-work``).
    :param symmetries: fit every state in a random one of its eight rotations and reflections
        (``local`` only; see the module docstring).
    :param teacher_lookahead: the teacher's moves simulated before its base policy (1: the ``rollout``
        planner; 2 plans a little shorter coverage on the larger grids, at several times the
        labelling time).
    :param teacher_processes: worker processes the teacher plans in while the environments step
        (:class:`~covrl.agents.planner_pool.PlannerPool`; 0: in this process). The labels are the same.
    :param floor_teacher_lookahead: with ``floors``, the teacher's lookahead on the floor sessions
        (``None``: ``teacher_lookahead``), e.g. 1 where looking two moves ahead plans no shorter.
    :raises UsageError: invalid arguments, or an ``out`` that already holds a run.
    """
    if teacher_name not in TEACHERS:
        raise UsageError(f"--teacher {teacher_name!r}: choose one of {', '.join(TEACHERS)}")
    for option, moves in (("--teacher-lookahead", teacher_lookahead), ("--floor-teacher-lookahead", floor_teacher_lookahead)):
        if moves is not None and (isinstance(moves, bool) or not isinstance(moves, int) or not 1 <= moves <= 3):
            raise UsageError(f"{option} {moves!r}: expected 1, 2 or 3 moves (each more costs up to 4x the labelling time)")
    if floor_teacher_lookahead is not None and not floors:
        raise UsageError("--floor-teacher-lookahead needs --floors: it sets the teacher's lookahead on the floor sessions")
    floor_teacher_lookahead = teacher_lookahead if floor_teacher_lookahead is None else floor_teacher_lookahead
    if isinstance(teacher_processes, bool) or not isinstance(teacher_processes, int) or teacher_processes < 0:
        raise UsageError(f"--teacher-processes {teacher_processes!r}: expected 0 (plan in this process) or more worker processes")
    if not 0 <= noise <= 1:
        raise UsageError(f"--noise {noise}: expected a probability in [0, 1]")
    if steps < 1 or rounds < 1 or n_envs < 1 or epochs < 1 or batch_size < 1 or learning_rate <= 0:
        raise UsageError("--steps, --rounds, --n-envs, --epochs, --batch-size and --lr must be positive")
    if observation not in ("egocentric", "local"):
        raise UsageError(f"--observation {observation!r}: choose egocentric or local")
    if sizes and observation not in SIZE_FREE_OBSERVATIONS:
        raise UsageError("--sizes needs --observation local: the egocentric observation's size is the grid's")
    if symmetries and observation != "local":
        raise UsageError("--symmetries needs --observation local: it turns the robot-centred local window")
    if floors and not sizes:
        raise UsageError("--floors needs --sizes: the floor sessions are drawn at each of those grid sizes")
    unknown = [kind for kind in floors if kind not in FLOOR_LAYOUTS]
    if unknown:
        raise UsageError(f"--floors {unknown[0]!r}: choose among {', '.join(FLOOR_LAYOUTS)}")
    worlds = max(1, len(sizes) * (1 + len(floors)))
    if steps < rounds * n_envs * worlds:
        raise UsageError(f"--steps {steps} is less than one step per environment and round ({rounds} x {n_envs} x {worlds})")
    obstacles = list(obstacles) if isinstance(obstacles, (list, tuple)) else obstacles
    if not (2 <= width <= 64 and 2 <= height <= 64):
        raise UsageError(f"--width {width} --height {height}: grid sides must be 2..64 cells")
    check_not_env_settings(overrides)
    env_kwargs = env_settings(obstacles=obstacles, seed=seed, observation=observation, width=width, height=height)
    world_kwargs = [
        env_settings(obstacles=_obstacle_range(size, density) if density else obstacles, observation=observation,
                     seed=None if seed is None else seed + 1000 * number, width=size, height=size)
        for number, size in enumerate(sizes)
    ] or [env_kwargs]  # fmt: skip
    names = [str(size) for size in sizes]
    lookaheads = [teacher_lookahead] * len(world_kwargs)  # each world's teacher, floors appended below
    floor_rng = np.random.default_rng(None if seed is None else [seed, 1])
    for kind in floors:
        for size in sizes:
            try:
                layouts = [layout.to_dict() for layout in training_floors(floor_rng, kind, size, FLOORS_PER_WORLD)]
            except ValueError as exc:
                raise UsageError(f"--floors {kind} --sizes {size}: {exc}") from None
            world_kwargs.append(env_settings(scenarios=layouts, observation=observation, seed=None if seed is None else seed + 1000 * len(names)))
            names.append(f"{kind}{size}")
            lookaheads.append(floor_teacher_lookahead)
    env_kwargs = world_kwargs[0]
    start_from: dict[str, Any] = {}
    if init is not None:
        if config is not None or overrides:
            raise UsageError("--config/--set cannot change the policy of --init: its hyperparameters come from the checkpoint")
        try:
            start_from = read_settings(init)
        except ValueError as exc:
            raise UsageError(f"--init: {exc}") from None
        if start_from.get("algo") != "maskable_ppo" or start_from["env"].get("observation") != observation:
            raise UsageError(f"--init {init}: not a MaskablePPO policy on the {observation} observation")
        hyperparams = start_from["hyperparams"]
    else:
        hyperparams = resolve_hyperparams("maskable_ppo", config, overrides)
    run_dir = Path(out) if out is not None else default_run_dir("imitation", obstacles)
    if (run_dir / "settings.json").exists():
        raise UsageError(f"--out {run_dir} already holds a run; choose another --out")
    sim_ids = [sim_id] if isinstance(sim_id, str) else list(sim_id or [])
    imitation = {"teacher": teacher_name, "steps": steps, "rounds": rounds, "epochs": epochs, "noise": noise,
                 "batch_size": batch_size, "learning_rate": learning_rate,
                 "init": None if init is None else str(init), "sample": sample,
                 "sizes": list(sizes), "density": None if density is None else list(density),
                 "floors": list(floors), "symmetries": symmetries, "teacher_lookahead": teacher_lookahead,
                 "floor_teacher_lookahead": floor_teacher_lookahead if floors else None}  # fmt: skip
    # (teacher_processes changes how fast the labels come, not what they are: not recorded)
    if start_from:
        imitation["before"] = start_from.get("imitation")
    settings: dict[str, Any] = {
        "algo": "maskable_ppo",
        "env": env_kwargs,
        "hyperparams": hyperparams,
        "seed": seed,
        "total_steps": steps,
        "save_every": None,
        "protocol": PROTOCOL_VERSION,
        "imitation": imitation,
    }
    configure_torch()  # as covrl train does
    if seed is not None:
        torch.manual_seed(seed)

    with contextlib.ExitStack() as stack:
        sims = open_simulators(connect, sim_ids, False, zenoh_config, n_envs, env_kwargs, 5.0, verbose)
        stack.callback(sims.close)
        envs = [sims.env]
        for more in world_kwargs[1:]:  # the other sizes and floors: more sessions on the same simulators
            other = open_simulators(sims.endpoint, [client.sim_id for client in sims.clients], False, zenoh_config,
                                    n_envs, more, 5.0, 0)  # fmt: skip
            stack.callback(other.close)
            envs.append(other.env)
        env = envs[0]
        settings["n_envs"] = env.num_envs
        settings["simulators"] = [client.hello.get("simulator", {}) for client in sims.clients]
        cls = algorithm_class("maskable_ppo")
        if init is not None:
            model = load_on(cls, init, env, device="cpu")
        else:
            model = cls("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **model_kwargs(hyperparams))
        # Step counts go on from the checkpoint's: covrl train --resume continues from here.
        started_at = int(model.num_timesteps) if init is not None else 0
        settings["total_steps"] = started_at + steps
        pool = stack.enter_context(PlannerPool(teacher_processes)) if teacher_processes else None
        teachers = [
            RolloutTeacher(int(kwargs["width"]), int(kwargs["height"]), teacher_name == "privileged", observation == "local",
                           lookahead, pool)
            for kwargs, lookahead in zip(world_kwargs, lookaheads)
        ]
        quantum = QUANTUM if observation == "local" else 1.0
        fit = _Fit(model.policy, learning_rate, batch_size, float(hyperparams.get("gamma", 0.99)), seed, quantum,
                   local_symmetries() if symmetries else None)  # fmt: skip
        rng = np.random.default_rng(seed)
        make_run_dir(run_dir)
        write_atomic(run_dir / "settings.json", json.dumps(settings, indent=2, sort_keys=True).encode())

        started, played, history = time.time(), started_at, []
        obs = [one.reset() for one in envs]
        per_env = steps // worlds // env.num_envs
        per_round = [per_env // rounds + (1 if r < per_env % rounds else 0) for r in range(rounds)]

        def save(name: str, path: Path | None = None) -> Path:
            model.num_timesteps = played
            settings["imitation"]["history"] = history
            return save_checkpoint(model, path or run_dir / "checkpoints" / f"{name}.zip", settings)

        for number, length in enumerate(per_round):
            try:
                raise_if_stop_requested()  # a signal's KeyboardInterrupt lost on its way up stops here
                student = None if number == 0 and init is None else (fit.sample if sample else fit.act)
                parts = []
                for number_of_world, (one, teacher) in enumerate(zip(envs, teachers)):
                    obs[number_of_world], part = _play(one, obs[number_of_world], length, teacher, student, fit, rng, noise)
                    parts.append(part)
                stats = _merge_worlds(parts, names)
                for _ in range(epochs):
                    fit.epoch()
                played += length * env.num_envs * worlds
                stats["states"] = float(len(fit))
                stats["steps"] = float(played)
                history.append(stats)
                if verbose:
                    who = "teacher" if student is None else "student"
                    print(f"round {number + 1}/{rounds}: {played} steps, {len(fit)} states; {who} agreed "
                          f"{stats['agreement']:.3f} with the teacher, {stats['new_states']:.0f} new states, "
                          f"success {stats['success']:.3f}, length {stats['length']:.1f}; "
                          f"{time.time() - started:.0f} s", flush=True)  # fmt: skip
            except (KeyboardInterrupt, ProtocolError, PlannerPoolError) as exc:
                if not history:
                    raise
                # The policy as fitted so far is kept; the states of an unfinished round are not.
                saved = save(f"imitation_{played}_steps")
                command = f"covrl train --resume {saved} --steps N"
                lost = not isinstance(exc, KeyboardInterrupt)
                if isinstance(exc, ProtocolError):
                    what = f"simulator lost ({exc})"
                elif lost:
                    what = f"teacher's planner lost ({exc})"
                else:
                    what = "interrupted"
                raise TrainingStopped(
                    "lost" if lost else "interrupted",
                    f"{what} after round {len(history)} of {rounds}; the policy as fitted so far is saved "
                    f"to {saved}; evaluate it with covrl eval --model, or fine-tune it with: {command}",
                    saved,
                    command,
                ) from None
        save(f"imitation_{played}_steps")
        model_path = save("model", run_dir / "model.zip")
    result = ImitationResult(run_dir, model_path, played, time.time() - started, history)
    if verbose:
        print(f"done: {played} steps in {result.wall_time:.1f} s\n  model: {model_path}\n"
              f"  evaluate: covrl eval --model {model_path} --scenarios scenarios/obstacles10-500.jsonl\n"
              f"  fine-tune with PPO: covrl train --resume {model_path} --steps N")  # fmt: skip
    return result


def _obstacle_range(size: int, density: tuple[float, float]) -> list[int]:
    """Obstacle counts ``[low, high]`` on a ``size x size`` grid for the fractions ``density``."""
    low, high = density
    if not 0 <= low <= high < 1:
        raise UsageError(f"--density {low}-{high}: expected fractions 0 <= low <= high < 1")
    return [round(low * size * size), round(high * size * size)]


def _merge_worlds(parts: list[dict[str, float]], names: list[str]) -> dict[str, float]:
    """One round's statistics over the worlds played: overall (episodes weighed by world) and per
    world, named by its size or floor kind and size (``success_16``, ``success_rooms16``)."""
    if len(parts) == 1:
        return parts[0]
    episodes = np.array([part["episodes"] for part in parts])
    merged = {
        "agreement": float(np.mean([part["agreement"] for part in parts])),
        "episodes": float(episodes.sum()),
        "new_states": float(sum(part["new_states"] for part in parts)),
    }
    for key in ("success", "length"):
        values = np.array([part[key] for part in parts])
        ended = episodes > 0
        merged[key] = float(np.average(values[ended], weights=episodes[ended])) if ended.any() else float("nan")
    for name, part in zip(names, parts):
        for key in ("agreement", "success", "length"):
            merged[f"{key}_{name}"] = part[key]
    return merged


def _play(
    env: Any,
    obs: np.ndarray,
    length: int,
    teacher: RolloutTeacher,
    student: Callable[[np.ndarray, np.ndarray], np.ndarray] | None,
    fit: "_Fit",
    rng: np.random.Generator,
    noise: float,
) -> tuple[np.ndarray, dict[str, float]]:
    """Play ``length`` steps in every environment, label them, and add them to ``fit``.

    Without a ``student`` the teacher plays, one of its best moves at random, and a random safe
    move with probability ``noise``, so that the first round also shows states off its paths.
    """
    n = env.num_envs
    agreed, successes, lengths = 0, [], []
    trace: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    for _ in range(length):
        masks = env.action_masks()
        pending = teacher.submit(env, obs)
        if student is None:
            labels = pending()
            choices = np.where((rng.random(n) < noise)[:, None], masks, labels)
            actions = np.array([rng.choice(np.flatnonzero(row)) for row in choices])
            next_obs, rewards, dones, infos = env.step(actions)
        else:  # the student needs no labels to move: the teacher plans (in its pool, if any) while the step runs
            actions = student(obs, masks)
            next_obs, rewards, dones, infos = env.step(actions)
            labels = pending()
        agreed += int(labels[np.arange(n), actions].sum())
        trace.append((fit.encode(obs), masks, labels, rewards.astype(np.float32), dones))
        for info in (info for info, done in zip(infos, dones) if done):
            successes.append(float(info.get("is_success", False)))
            lengths.append(float(info["episode"]["l"]))
        obs = next_obs
    new = fit.add(trace)
    stats = {
        "agreement": agreed / (length * n),
        "success": float(np.mean(successes)) if successes else float("nan"),
        "length": float(np.mean(lengths)) if lengths else float("nan"),
        "episodes": float(len(successes)),
        "new_states": float(new),
    }
    return obs, stats


class _Fit:
    """The kept states and the supervised fit of a MaskablePPO policy's actor and critic."""

    def __init__(
        self,
        policy: Any,
        learning_rate: float,
        batch_size: int,
        gamma: float,
        seed: int | None,
        quantum: float = 1.0,
        symmetries: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.policy = policy
        # (observation index, move) permutations a minibatch's states are turned by, one drawn per state.
        self.symmetries = symmetries
        # Observations are kept as small integers: 0/1 planes (quantum 1), or multiples of quantum in [-1, 1].
        self.quantum = quantum
        self.optimizer = torch.optim.Adam(policy.parameters(), lr=learning_rate)
        self.batch_size = batch_size
        self.gamma = gamma
        self.rng = np.random.default_rng(seed)
        self.obs = np.zeros((0, *policy.observation_space.shape), dtype=np.uint8 if quantum == 1 else np.int8)
        self.masks = np.zeros((0, policy.action_space.n), dtype=bool)
        self.labels = np.zeros((0, policy.action_space.n), dtype=bool)
        self.returns = np.zeros(0, dtype=np.float32)  # NaN: the episode did not end within the round
        self.weights = np.zeros(0, dtype=np.float32)  # 1 + times seen again, at most REPEAT_WEIGHT
        self._seen: dict[bytes, int] = {}  # packed observation -> index of the kept state

    def __len__(self) -> int:
        return len(self.obs)

    def encode(self, obs: np.ndarray) -> np.ndarray:
        """Observations as kept: ``obs / quantum`` as small integers."""
        return np.rint(np.asarray(obs) / self.quantum).astype(self.obs.dtype)

    def add(self, trace: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]) -> int:
        """Keep a round's states not kept before, with the discounted return of each (of the episodes that ended).

        A state the student loops through is played again and again; it is kept once (its
        labels depend on the observation alone), so loops do not crowd out everything else, but
        it weighs up to ``REPEAT_WEIGHT`` times as much in the fit: it is where the student fails.

        :return: the number of new states.
        """
        obs, masks, labels, rewards, dones = (np.stack(column) for column in zip(*trace))  # (T, n, ...)
        returns = np.full(rewards.shape, np.nan, dtype=np.float32)
        running = np.full(rewards.shape[1], np.nan, dtype=np.float32)
        for t in range(len(rewards) - 1, -1, -1):
            running = np.where(dones[t], rewards[t], rewards[t] + self.gamma * running)
            returns[t] = running
        obs = obs.reshape(-1, obs.shape[-1])
        new, repeats = [], []
        rows = np.packbits(obs, axis=1) if self.quantum == 1 else obs
        for i, key in enumerate(row.tobytes() for row in rows):
            kept = self._seen.get(key)
            if kept is None:
                self._seen[key] = len(self) + len(new)
                new.append(i)
            else:
                repeats.append(kept)
        # Concatenated once here, not at every epoch.
        self.obs = np.concatenate([self.obs, obs[new]])
        self.masks = np.concatenate([self.masks, masks.reshape(-1, masks.shape[-1])[new]])
        self.labels = np.concatenate([self.labels, labels.reshape(-1, labels.shape[-1])[new]])
        self.returns = np.concatenate([self.returns, returns.reshape(-1)[new]])
        self.weights = np.concatenate([self.weights, np.ones(len(new), dtype=np.float32)])
        np.add.at(self.weights, np.asarray(repeats, dtype=np.int64), 1.0)
        np.minimum(self.weights, REPEAT_WEIGHT, out=self.weights)
        return len(new)

    @torch.no_grad()
    def act(self, obs: np.ndarray, masks: np.ndarray) -> np.ndarray:
        """The student's most likely allowed move in each observation."""
        return self._masked_logits(obs, masks).argmax(dim=1).numpy()

    @torch.no_grad()
    def sample(self, obs: np.ndarray, masks: np.ndarray) -> np.ndarray:
        """An allowed move drawn from the student's policy in each observation."""
        return torch.distributions.Categorical(logits=self._masked_logits(obs, masks)).sample().numpy()

    def _masked_logits(self, obs: np.ndarray, masks: np.ndarray) -> torch.Tensor:
        logits = self._logits(torch.as_tensor(obs, dtype=torch.float32))
        return logits.masked_fill(~torch.as_tensor(masks, dtype=torch.bool), -torch.inf)

    def epoch(self) -> None:
        """One pass over every kept state, in random minibatches."""
        obs, masks, labels, returns, weights = self.obs, self.masks, self.labels, self.returns, self.weights
        order = self.rng.permutation(len(obs))
        self.policy.set_training_mode(True)
        for start in range(0, len(order), self.batch_size):
            batch = order[start : start + self.batch_size]
            x_batch, masks_batch, labels_batch = obs[batch], masks[batch], labels[batch]
            if self.symmetries is not None:
                index, moves = self.symmetries
                turn = self.rng.integers(len(index), size=len(batch))
                x_batch = np.take_along_axis(x_batch, index[turn], axis=1)
                masks_batch = np.take_along_axis(masks_batch, moves[turn], axis=1)
                labels_batch = np.take_along_axis(labels_batch, moves[turn], axis=1)
            x = torch.as_tensor(x_batch, dtype=torch.float32) * self.quantum
            allowed = torch.as_tensor(masks_batch, dtype=torch.bool)
            best = torch.as_tensor(labels_batch, dtype=torch.bool) & allowed
            log_probs = torch.log_softmax(self._logits(x).masked_fill(~allowed, -1e9), dim=1)
            # -log P(one of the best moves): any of the teacher's tied moves is right.
            weight = torch.as_tensor(weights[batch])
            actor_loss = -(weight * torch.logsumexp(log_probs.masked_fill(~best, -1e9), dim=1)).sum() / weight.sum()
            target = torch.as_tensor(returns[batch])
            ended = ~torch.isnan(target)
            critic_loss = torch.tensor(0.0)
            if ended.any():
                values = self.policy.predict_values(x).squeeze(1)
                critic_loss = torch.nn.functional.mse_loss(values[ended], target[ended])
            # Actor and critic are separate networks, and Adam scales each parameter's step on its
            # own, so the critic's larger loss does not drown the actor's (a shared gradient-norm
            # clip would: it once held the actor to 66% agreement with the teacher).
            self.optimizer.zero_grad()
            (actor_loss + 0.5 * critic_loss).backward()
            self.optimizer.step()
        self.policy.set_training_mode(False)

    def _logits(self, obs: torch.Tensor) -> torch.Tensor:
        features = self.policy.extract_features(obs, self.policy.pi_features_extractor)
        return self.policy.action_net(self.policy.mlp_extractor.forward_actor(features))
