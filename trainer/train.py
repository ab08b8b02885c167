"""The training job behind ``covrl train``: PPO or A2C on remote coverage simulators.

Read top to bottom, :func:`run_training`:

1. settles the run's settings (fresh: the paper's defaults plus overrides; resumed: the
   settings stored in the checkpoint) and its directory ``runs/<algo>-<k>obs-<timestamp>/``;
2. opens its simulators (:func:`covrl.trainer.simulators.open_simulators`: a local one unless
   ``connect`` or a Zenoh configuration file says where they are) and the VecEnv over them;
3. builds (or loads) the SB3 model;
4. learns, with checkpoints at the paper's milestones, every ``save_every`` steps and at the
   end; on Ctrl-C or a lost or failing simulator it saves a checkpoint and raises
   :class:`~covrl.trainer.errors.TrainingStopped` carrying the exact command that resumes the run.
   With ``reconnect`` a lost simulator is waited for instead
   (:func:`~covrl.trainer.simulators.wait_for_simulators`): once one answers again, step 2
   opens a new environment and training continues.
"""

from __future__ import annotations

import contextlib
import json
import shlex
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.vec_env import VecEnv

from covrl.agents.checkpoints import algorithm_class, read_settings, renamed_objects, run_dir_of, save_checkpoint
from covrl.agents.torch_settings import configure_torch
from covrl.protocol.errors import ProtocolError, RequestTimeout, SimulatorLost
from covrl.protocol.version import PROTOCOL_VERSION
from covrl.rules.episode import episode_cap
from covrl.rules.files import write_atomic
from covrl.rules.scenarios import read_scenarios
from covrl.trainer.callbacks import (
    CoverageStatsCallback,
    MilestoneCheckpointCallback,
    ProgressCallback,
    paper_milestones,
    step_checkpoint_name,
)
from covrl.trainer.compiled_update import CompiledUpdate, compiled_update_class, worth_compiling
from covrl.trainer.errors import TrainingStopped, UsageError
from covrl.trainer.hyperparams import model_kwargs, resolve_hyperparams
from covrl.trainer.overlap import overlapped_class
from covrl.trainer.periodic_eval import evaluation_callbacks
from covrl.trainer.remote_env import env_settings
from covrl.trainer.simulators import Endpoints, Simulators, endpoint_list, open_simulators, shown, wait_for_simulators
from covrl.trainer.stopping import StopRequestCallback
from covrl.trainer.training_log import training_logger


@dataclass
class TrainResult:
    """What a finished training run produced and how well its last episodes went."""

    run_dir: Path
    model_path: Path
    checkpoints: list[Path] = field(default_factory=list)
    num_timesteps: int = 0
    wall_time: float = 0.0
    ep_rew_mean: float = float("nan")
    ep_len_mean: float = float("nan")
    success_rate: float = float("nan")
    coverage_rate: float = float("nan")


# Checkpoint settings a resumed run keeps: how the policy was started (covrl imitate).
_CARRIED_SETTINGS = ("imitation",)


#: Seconds ``--reconnect`` waits for a simulator by default.
RECONNECT_TIMEOUT = 120.0


def default_steps(obstacles: int | list[int]) -> int:
    """
    :return: the paper's training length: 500k steps without obstacles (Exp 1), 40M with (Exp 2).
    """
    return 500_000 if max(np.atleast_1d(obstacles)) == 0 else 40_000_000


def read_training_scenarios(path: str | Path) -> list[dict[str, Any]]:
    """
    Read the layouts a run trains on instead of random ones (``--scenarios``).

    :return: the scenario maps, in the file's order (the simulator deals them in turn, then again
        from the first).
    :raises UsageError: naming the file and what is wrong with it (unreadable, no layout, a bad
        line, layouts of several grid sizes).
    """
    try:
        scenarios = read_scenarios(path)
    except OSError as exc:
        raise UsageError(f"--scenarios {path}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise UsageError(f"--scenarios: {exc}; write layouts with covrl scenarios") from None
    first = scenarios[0]
    for number, scenario in enumerate(scenarios[1:], start=2):
        if (scenario.width, scenario.height) != (first.width, first.height):
            raise UsageError(
                f"--scenarios {path}: layout {number} is {scenario.width}x{scenario.height}, the first "
                f"{first.width}x{first.height}; a run trains on one grid size"
            )
    return [scenario.to_dict() for scenario in scenarios]


def layout_obstacles(env_kwargs: dict[str, Any]) -> int | list[int]:
    """
    :return: the obstacles per layout of a run's environments: its ``obstacles`` setting, or the
        largest obstacle count among its explicit ``scenarios`` (which decides the paper's milestones).
    """
    if env_kwargs.get("scenarios"):
        return max(len(scenario["obstacles"]) for scenario in env_kwargs["scenarios"])
    return env_kwargs["obstacles"]


def default_save_every(steps: int) -> int:
    """
    :return: the default period of checkpoints: a twentieth of the run, at least 10k steps.
    """
    return max(10_000, steps // 20)


def default_run_dir(algo: str, obstacles: int | list[int], base: str | Path = "runs") -> Path:
    """
    :return: a new directory name ``<base>/<algo>-<obstacles>obs-<YYYYmmdd-HHMMSS>`` (suffixed
        ``-2``, ``-3``, ... if that name is taken); a range is written ``<low>-<high>``.
    """
    count = "-".join(str(n) for n in np.atleast_1d(obstacles))
    stem = Path(base) / f"{algo}-{count}obs-{time.strftime('%Y%m%d-%H%M%S')}"
    path, n = stem, 1
    while path.exists():
        n += 1
        path = stem.with_name(f"{stem.name}-{n}")
    return path


def make_run_dir(run_dir: Path) -> None:
    """
    Create the run directory and its parents (nothing happens if it exists).

    :raises UsageError: naming the directory and the reason, when it cannot be created.
    """
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {run_dir}: cannot create the run directory ({exc.strerror or exc}); "
                         "choose a directory you can write to") from None  # fmt: skip


def resume_command(
    checkpoint: Path,
    steps: int,
    n_envs: int,
    connect: Endpoints,
    sim_ids: list[str],
    all_sims: bool,
    zenoh_config: str | None,
    device: str,
    save_every: int | None,
    flags: list[str] | tuple[str, ...] = (),
) -> str:
    """
    :param flags: the run's other options, as :func:`run_flags` gives them.
    :return: the shell command that resumes training from ``checkpoint`` with the same options.
    """
    parts = ["covrl", "train", "--resume", str(checkpoint), "--steps", str(steps), "--n-envs", str(n_envs)]
    for endpoint in endpoint_list(connect) or []:
        parts += ["--connect", endpoint]
    if zenoh_config is not None:
        parts += ["--zenoh-config", str(zenoh_config)]
    if connect is not None or zenoh_config is not None:
        for sim_id in sim_ids:
            parts += ["--sim", sim_id]
    if all_sims:
        parts += ["--all-sims"]
    if device != "auto":
        parts += ["--device", device]
    if save_every is not None:
        parts += ["--save-every", str(save_every)]
    return shlex.join([*parts, *flags])


def run_flags(
    reconnect: bool = False,
    reconnect_timeout: float = RECONNECT_TIMEOUT,
    overlap: bool = True,
    lookahead: bool | None = None,
    compile_update: bool | None = None,
    eval_scenarios: str | Path | None = None,
    eval_every: int | None = None,
) -> list[str]:
    """The ``covrl train`` options that say how a run goes on (not what it trains), where not the defaults.

    :return: e.g. ``["--reconnect", "--lookahead"]``, for :func:`resume_command`.
    """
    flags = ["--reconnect"] if reconnect else []
    if reconnect and reconnect_timeout != RECONNECT_TIMEOUT:
        flags += ["--reconnect-timeout", f"{reconnect_timeout:g}"]
    if lookahead is not None:
        flags.append("--lookahead" if lookahead else "--no-lookahead")
    if not overlap and not lookahead:
        flags.append("--no-overlap")
    if compile_update is not None:
        flags.append("--compile" if compile_update else "--no-compile")
    if eval_scenarios is not None:
        flags += ["--eval-scenarios", str(eval_scenarios)]
        if eval_every is not None:
            flags += ["--eval-every", str(eval_every)]
    return flags


def run_training(
    algo: str | None = None,
    obstacles: int | list[int] | None = None,
    steps: int | None = None,
    n_envs: int | None = None,
    connect: Endpoints = None,
    sim_id: str | list[str] | None = None,
    all_sims: bool = False,
    zenoh_config: str | None = None,
    seed: int | None = None,
    out: str | Path | None = None,
    resume: str | Path | None = None,
    device: str = "auto",
    config: str | Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    save_every: int | None = None,
    observation: str | None = None,
    width: int | None = None,
    height: int | None = None,
    milestones: list[int] | None = None,
    reconnect: bool = False,
    reconnect_timeout: float = RECONNECT_TIMEOUT,
    verbose: int = 1,
    eval_scenarios: str | Path | None = None,
    eval_every: int | None = None,
    overlap: bool = True,
    lookahead: bool | None = None,
    compile_update: bool | None = None,
    scenarios: str | Path | None = None,
    max_steps: int | None = None,
) -> TrainResult:
    """
    Train PPO or A2C on the coverage task (the paper's setup by default) and save the results.

    :param algo: ``"ppo"``, ``"a2c"`` or ``"maskable_ppo"`` (taken from the checkpoint when resuming).
    :param obstacles: obstacles per random layout (default 0, the paper's Exp 1), or a
        ``[low, high]`` range drawn per layout.
    :param steps: total environment steps of the run (default: 500k without obstacles, 40M with);
        when resuming, training continues until the model has this many steps.
    :param n_envs: environments stepped together (default: one per simulator, or the checkpoint's).
    :param connect: Zenoh endpoint of a running simulator (or router), or several endpoints
        reached through one Zenoh session; ``None`` (and no ``zenoh_config``) starts a local one.
    :param sim_id: the simulator(s) to use; with several, the environments are split over them
        (``None``: the first one found / a fresh local id).
    :param all_sims: spread the environments over every simulator found at ``connect``.
    :param zenoh_config: Zenoh JSON5 configuration file (TLS, authentication, client mode) for
        reaching remote simulators; its endpoints are used when ``connect`` is ``None``.
    :param seed: seed of the model and of the layouts (``None``: random; a resumed run keeps its own).
    :param out: run directory (default ``runs/<algo>-<obstacles>obs-<timestamp>``; the
        checkpoint's run directory when resuming).
    :param resume: a checkpoint to continue from; its algorithm, environment and
        hyperparameters are used and its step count continues.
    :param device: torch device: ``"auto"``, ``"cpu"`` or ``"cuda"``.
    :param config: YAML file of hyperparameter overrides.
    :param overrides: ``key=value`` hyperparameter overrides, applied after ``config``.
    :param save_every: steps between periodic checkpoints (default: a twentieth of ``steps``).
    :param observation: observation preset (default ``"paper"``); ``"egocentric"`` is computed
        on the trainer's side from the simulator's ``paper`` observation (:mod:`covrl.agents.memory`).
    :param width: grid width in cells (default 9, the paper's).
    :param height: grid height in cells (default 9).
    :param milestones: step counts of the named checkpoints (default: the paper's, see
        :func:`covrl.trainer.callbacks.paper_milestones`).
    :param reconnect: when the simulator is lost, save a checkpoint and wait up to
        ``reconnect_timeout`` seconds for a simulator at the same endpoint (the same ids, if
        given; a fresh local one without ``connect``), then continue training on it.
    :param reconnect_timeout: seconds to wait for a simulator after a loss, with ``reconnect``.
    :param verbose: 1 prints progress lines (a bar on a terminal) and a summary, 2 also SB3's
        log tables (always in ``train.log`` and ``tb/``), 0 prints nothing.
    :param eval_scenarios: a scenario file to evaluate the policy on every ``eval_every`` steps
        (as ``covrl eval`` does); the best model so far is saved as ``best_model.zip``.
    :param eval_every: steps between evaluations (default: ``save_every``).
    :param overlap: overlapped rollouts (:mod:`covrl.trainer.overlap`: the simulator steps one group of
        environments while the policy acts for another; the same training as SB3's loop); False:
        SB3's synchronous loop.
    :param lookahead: steps answered from the simulators' lookaheads while their requests are in
        flight (:mod:`covrl.protocol.lookahead`, protocol 1.4); the same training; takes the place of ``overlap``.
        ``None``: with one environment on simulators that offer it (:func:`default_lookahead`).
    :param compile_update: PPO's minibatch step or A2C's update compiled by ``torch.compile``
        (:mod:`covrl.trainer.compiled_update`, :mod:`covrl.trainer.compiled_a2c_update`: the same
        update, faster); False: SB3's ``train()``;
        ``None``: compile when at least 300k steps are left (compiling takes up to a minute).
    :param scenarios: a scenario file whose layouts (obstacles and start) the run trains on instead of
        random ones, dealt in turn and again from the first; not with ``obstacles``, ``width`` or
        ``height`` (the layouts set them). A resumed run keeps its own.
    :param max_steps: the training episodes' cap (default: the grid's,
        :func:`~covrl.rules.episode.episode_cap`: 500 on 9 x 9); a resumed run keeps its own.
    :return: where things went and the statistics of the last 100 episodes.
    :raises UsageError: invalid or contradictory arguments.
    :raises TrainingStopped: after Ctrl-C or a lost simulator (a checkpoint was saved; with
        ``reconnect``, when no simulator came back in time).
    :raises protocol.errors.SimulatorUnreachable: no simulator at ``connect``.
    :raises protocol.errors.ProtocolError: e.g. ``version_mismatch`` or ``invalid_settings``.
    """
    # 1. Settings of the run.
    if resume is not None:
        resume = Path(resume)
        if not resume.is_file():
            raise UsageError(f"--resume {resume}: no such checkpoint file")
        try:
            stored = read_settings(resume)
        except ValueError as exc:
            raise UsageError(f"--resume: {exc}") from None
        _check_matches(stored, algo=algo, obstacles=obstacles, observation=observation, width=width, height=height,
                       max_steps=max_steps)  # fmt: skip
        if config is not None or overrides:
            raise UsageError("--config/--set cannot change a resumed run: its hyperparameters come from the checkpoint")
        if scenarios is not None:
            raise UsageError("--scenarios cannot change a resumed run: it trains on the layouts it started with")
        if out is not None and Path(out).resolve() != run_dir_of(resume).resolve():
            raise UsageError(f"--out: a resumed run stays in its own directory ({run_dir_of(resume)})")
        algo, env_kwargs, hyperparams = stored["algo"], stored["env"], stored["hyperparams"]
        n_envs = n_envs or stored["n_envs"]
        seed = resumed_seed(stored, seed)
        steps = steps or stored["total_steps"]
        save_every = save_every or stored.get("save_every")
        run_dir = run_dir_of(resume)
    else:
        if algo is None:
            raise UsageError("--algo is required (ppo, a2c or maskable_ppo), unless you --resume a checkpoint")
        if scenarios is not None and (obstacles is not None or width is not None or height is not None):
            raise UsageError("--scenarios sets the layouts, obstacles and grid size: drop --obstacles, --width and --height")
        layouts = read_training_scenarios(scenarios) if scenarios is not None else None
        env_kwargs = env_settings(
            obstacles=obstacles or 0, seed=seed, observation=observation or "paper", width=width or 9,
            height=height or 9, scenarios=layouts, max_steps=max_steps,
        )  # fmt: skip
        check_not_env_settings(overrides)
        hyperparams = resolve_hyperparams(algo, config, overrides)
        steps = steps or default_steps(layout_obstacles(env_kwargs))
        run_dir = Path(out) if out is not None else default_run_dir(algo, layout_obstacles(env_kwargs))
        if (run_dir / "settings.json").exists():
            raise UsageError(f"--out {run_dir} already holds a run; resume it with --resume or choose another --out")
    sim_ids = [sim_id] if isinstance(sim_id, str) else list(sim_id or [])
    connect = endpoint_list(connect)
    local_sim = connect is None and zenoh_config is None
    if local_sim and len(sim_ids) > 1:
        raise UsageError("several --sim need --connect: without it one local simulator is started")
    if compile_update and algo not in ("ppo", "a2c"):
        raise UsageError(f"--compile: only PPO's and A2C's updates are compiled; {algo} trains with its own update (drop --compile)")
    if steps < 1 or (n_envs is not None and n_envs < 1) or (save_every is not None and save_every < 1):
        raise UsageError("--steps, --n-envs and --save-every must be positive")
    if max_steps is not None and max_steps < 1:
        raise UsageError(f"--max-steps {max_steps}: an episode cap must be at least 1 step")
    if reconnect_timeout <= 0:
        raise UsageError("--reconnect-timeout must be positive")
    save_every = save_every or default_save_every(steps)
    # Checked before any simulator starts; the callbacks reach the simulators and save() once training runs.
    evaluations = evaluation_callbacks(eval_scenarios, eval_every, save_every, env_kwargs,
                                       lambda: sims.clients[0], lambda: save("best_model", run_dir / "best_model.zip"))  # fmt: skip
    milestones = paper_milestones(layout_obstacles(env_kwargs)) if milestones is None else milestones
    settings: dict[str, Any] = {
        "algo": algo,
        "env": env_kwargs,
        "hyperparams": hyperparams,
        "seed": seed,
        "total_steps": steps,
        "save_every": save_every,
        "protocol": PROTOCOL_VERSION,
    }
    if resume is not None:  # what earlier phases recorded (covrl imitate's) stays with the run
        settings.update({key: stored[key] for key in _CARRIED_SETTINGS if key in stored})

    configure_torch()  # one thread (the simulator needs the other core), no distribution checks

    with contextlib.ExitStack() as stack:
        # 2. The simulators (a local child process unless one was named) and 3. the environments.
        def open_sims(timeout: float = 5.0) -> Simulators:
            # Layouts drawn afresh from where the run is (not the start's sequence again after a resume or reconnect).
            steps_done = model.num_timesteps if model is not None else int(stored["num_timesteps"]) if resume else 0
            layouts = {**env_kwargs, "seed": layout_seed(env_kwargs.get("seed"), steps_done)}
            return open_simulators(connect, sim_ids, all_sims, zenoh_config, n_envs, layouts, timeout, verbose, overlap, lookahead)

        model: Any = None
        sims = open_sims()
        stack.callback(lambda: sims.close())  # the current ones, after any reconnect
        n_envs = sims.env.num_envs
        settings["n_envs"] = n_envs
        settings["simulators"] = [client.hello.get("simulator", {}) for client in sims.clients]
        if len(sims.clients) > 1:
            _say(verbose, f"{n_envs} environments over simulators {', '.join(c.sim_id for c in sims.clients)}")

        # 3. The model.
        cls = overlapped_class(algorithm_class(algo))  # SB3's own loop on an ungrouped env (--no-overlap)
        if issubclass(cls, (PPO, A2C)):
            cls = compiled_update_class(cls)
        if resume is not None:
            model = load_on(cls, resume, sims.env, device)
            if seed is not None:
                model.set_random_seed(seed)
        else:
            # A copy: SB3 writes into policy_kwargs (A2C adds its optimizer class), settings stay JSON.
            model = cls("MlpPolicy", sims.env, seed=seed, device=device, verbose=0, **model_kwargs(hyperparams))
        make_run_dir(run_dir)
        if isinstance(model, CompiledUpdate):
            model.compile_update = worth_compiling(steps - model.num_timesteps) if compile_update is None else compile_update
        model.set_logger(training_logger(run_dir, verbose))
        write_atomic(run_dir / "settings.json", json.dumps(settings, indent=2, sort_keys=True).encode())

        seconds_before = float(stored.get("train_seconds", 0.0)) if resume is not None else 0.0
        learning_since = time.time()

        def save(name: str, path: Path | None = None) -> Path:
            # Wall time of the whole run, over every resumed part (RESULTS.md reports it).
            settings["train_seconds"] = round(seconds_before + time.time() - learning_since, 1)
            return save_checkpoint(model, path or run_dir / "checkpoints" / f"{name}.zip", settings)

        # 4. Learn; save whatever happens.
        stats = CoverageStatsCallback()
        checkpoints = MilestoneCheckpointCallback(save, milestones, save_every)
        progress = ProgressCallback(steps, stats, lines=10 if verbose else 0)
        started, steps_at_start = time.time(), model.num_timesteps
        way = " (steps answered from lookaheads)" if sims.lookahead else ""
        pool = env_kwargs.get("scenarios")
        layouts = f"{len(pool)} layout(s) from --scenarios" if pool else f"{env_kwargs['obstacles']} obstacles"
        if env_kwargs["max_steps"] != episode_cap(env_kwargs["width"], env_kwargs["height"]):
            layouts += f", episodes cut at {env_kwargs['max_steps']} steps"
        _say(verbose, f"training {algo} on {n_envs} env(s){way}, {layouts}, "
                      f"from {model.num_timesteps} to {steps} steps; run directory {run_dir}")  # fmt: skip
        reconnects = 0
        while model.num_timesteps < steps:
            try:
                model.learn(
                    total_timesteps=steps - model.num_timesteps,
                    callback=[StopRequestCallback(), stats, checkpoints, progress, *evaluations],
                    reset_num_timesteps=False,
                )
                break
            except (KeyboardInterrupt, ProtocolError) as exc:
                progress.on_training_end()
                saved = save(step_checkpoint_name(model.num_timesteps))
                command = resume_command(
                    saved, steps, n_envs, connect, sim_ids, all_sims, zenoh_config, device, save_every,
                    run_flags(reconnect, reconnect_timeout, overlap, lookahead, compile_update, eval_scenarios, eval_every),
                )
                names = sims.names
                stop = _stopped(exc, names, model.num_timesteps, saved, command)
                if not (reconnect and stop.reason == "lost"):
                    raise stop from None
                # --reconnect: wait for a simulator, then continue on a new environment.
                where = "a new local simulator" if sims.local else f"a simulator at {shown(sims.endpoint) or zenoh_config}"
                print(f"lost simulator {names} at {model.num_timesteps} steps; checkpoint saved at {saved}; "
                      f"waiting up to {reconnect_timeout:g} s for {where} ...", flush=True)  # fmt: skip
                lost_at = time.monotonic()
                sims.close()
                try:
                    found, last_error = wait_for_simulators(open_sims, reconnect_timeout)
                except KeyboardInterrupt:
                    raise _stopped(KeyboardInterrupt(), "", model.num_timesteps, saved, command) from None
                if found is None:
                    waited = f"no simulator came back within {reconnect_timeout:g} s: {last_error}"
                    raise _stopped(exc, names, model.num_timesteps, saved, command, waited) from None
                sims = found
                model.set_env(sims.env)  # SB3 resets the new environments on the next learn()
                settings["simulators"] = [client.hello.get("simulator", {}) for client in sims.clients]
                reconnects += 1
                model.logger.record("fault/reconnects", reconnects)
                print(f"reconnected to simulator {sims.names} at {shown(sims.endpoint)} after "
                      f"{time.monotonic() - lost_at:.1f} s (reconnect {reconnects}); "
                      f"continuing from {model.num_timesteps} steps", flush=True)  # fmt: skip
            except Exception:
                progress.on_training_end()
                print(f"unexpected error; checkpoint saved to {save(step_checkpoint_name(model.num_timesteps))}", flush=True)
                raise

        final = save(step_checkpoint_name(model.num_timesteps))
        model_path = save("model", run_dir / "model.zip")

    episodes = list(model.ep_info_buffer or [])
    result = TrainResult(
        run_dir=run_dir,
        model_path=model_path,
        checkpoints=list(dict.fromkeys([*checkpoints.saved, final])),  # a periodic one may be the final one
        num_timesteps=model.num_timesteps,
        wall_time=time.time() - started,
        ep_rew_mean=float(np.mean([e["r"] for e in episodes])) if episodes else float("nan"),
        ep_len_mean=float(np.mean([e["l"] for e in episodes])) if episodes else float("nan"),
        success_rate=stats.success_rate,
        coverage_rate=stats.coverage_rate,
    )
    rate = (result.num_timesteps - steps_at_start) / max(result.wall_time, 1e-9)
    _say(verbose, "\n".join([
        f"done: {result.num_timesteps} steps in {result.wall_time:.1f} s ({rate:.0f} steps/s); last "
        f"{len(episodes)} episodes: reward {result.ep_rew_mean:.2f}, length {result.ep_len_mean:.1f}, "
        f"success {result.success_rate:.2f}, coverage {result.coverage_rate:.3f}",
        f"  model:       {model_path}",
        f"  checkpoints: {run_dir / 'checkpoints'} ({', '.join(p.name for p in result.checkpoints)})",
        f"  tensorboard: tensorboard --logdir {run_dir / 'tb'}",
        f"  settings:    {run_dir / 'settings.json'}",
    ]))  # fmt: skip
    return result


def _stopped(
    exc: BaseException, names: str, num_timesteps: int, saved: Path, command: str, waited: str = ""
) -> TrainingStopped:
    """
    The :class:`TrainingStopped` for ``exc`` (Ctrl-C or a protocol error) raised while learning.

    :param names: the simulators concerned; :param waited: why a reconnect gave up, if one was tried.
    """
    at = f"at {num_timesteps} steps"
    if isinstance(exc, KeyboardInterrupt):
        reason, what = "interrupted", f"interrupted {at}"
    elif isinstance(exc, (SimulatorLost, RequestTimeout)):
        cause = "it stopped or crashed" if isinstance(exc, SimulatorLost) else "it stopped answering"
        reason, what = "lost", f"lost the simulator {names} {at} ({cause}{'; ' + waited if waited else ''})"
    else:
        reason, what = "error", f"the simulator {names} failed {at}: {exc}"
    return TrainingStopped(reason, f"{what}; checkpoint saved to {saved}; resume with: {command}", saved, command)


# Settings of the environment that have options of their own (not hyperparameters for --set).
_ENV_OPTIONS = {"width": "--width", "height": "--height", "obstacles": "--obstacles", "observation": "--observation",
                "seed": "--seed", "n_envs": "--n-envs"}  # fmt: skip


def check_not_env_settings(overrides: list[str] | tuple[str, ...]) -> None:
    """
    :raises UsageError: when a ``--set KEY=VALUE`` names a setting of the environment, saying which option sets it.
    """
    for pair in overrides:
        key, _, value = pair.partition("=")
        if key.strip() in _ENV_OPTIONS:
            raise UsageError(
                f"--set {pair}: {key.strip()} is not a hyperparameter; use {_ENV_OPTIONS[key.strip()]} {value.strip()}"
            )


def layout_seed(seed: int | None, steps_done: int) -> int | None:
    """
    The seed of the environments opened when a run has ``steps_done`` steps behind it.

    A run that starts uses its own seed; one resumed (or reconnected) at step ``n`` gets a seed
    derived from the run's seed and ``n``, so that it draws new layouts rather than the start's
    sequence once more, and a run resumed from the same checkpoint draws the same ones.

    :param seed: the run's seed (``None``: random layouts, then ``None``).
    :param steps_done: the model's step count when the environments open.
    """
    if seed is None or steps_done == 0:
        return seed
    return int(np.random.SeedSequence([seed, steps_done]).generate_state(1)[0] % 2**31)


def resumed_seed(stored: dict[str, Any], seed: int | None) -> int | None:
    """
    The seed a resumed run goes on with: ``seed`` when given, else the run's own.

    :param stored: the checkpoint's settings; checkpoints written before the seed was kept at
        their top level hold it only in ``stored["env"]``.
    """
    if seed is not None:
        return seed
    return stored["seed"] if stored.get("seed") is not None else stored["env"].get("seed")


def load_on(cls: type, checkpoint: str | Path, env: VecEnv, device: str = "auto") -> Any:
    """
    Load ``checkpoint`` with ``env`` attached (to train on).

    :raises UsageError: in one line, when the model's observation or action space is not the environment's.
    """
    try:
        return cls.load(checkpoint, env=env, device=device, custom_objects=renamed_objects(checkpoint))
    except ValueError as exc:
        if "spaces do not match" not in str(exc):
            raise
        stored = read_settings(checkpoint)["env"]
        raise UsageError(
            f"{checkpoint} was trained on the {stored.get('observation', 'paper')} observation of a "
            f"{stored.get('width', 9)}x{stored.get('height', 9)} grid and does not fit these environments "
            f"({str(exc).splitlines()[0]})"
        ) from None


def _check_matches(stored: dict[str, Any], **given: Any) -> None:
    """Refuse explicit options that contradict the checkpoint being resumed."""
    env = stored["env"]
    actual = {
        "algo": stored["algo"],
        "obstacles": env["obstacles"],
        "observation": env["observation"],
        "width": env.get("width", 9),
        "height": env.get("height", 9),
        "max_steps": env.get("max_steps"),
    }
    for key, value in given.items():
        if value is not None and value != actual[key]:
            flag = "--" + key.replace("_", "-")
            raise UsageError(
                f"{flag} {value} does not match the checkpoint being resumed ({actual[key]}); "
                f"leave {flag} out to continue with the checkpoint's settings"
            )


def _say(verbose: int, text: str) -> None:
    if verbose:
        print(text, flush=True)
