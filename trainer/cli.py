"""``covrl train``: the command line of :func:`covrl.trainer.train.run_training`.

Errors a user can act on (no simulator, protocol version mismatch, simulator lost mid-run,
invalid arguments) are printed as one line without a traceback, with exit code 2; Ctrl-C
(or SIGTERM) saves a checkpoint, prints the resume command and exits with 130, and the Ctrl-Cs
after the first are ignored until it has.
"""

from __future__ import annotations

import argparse
import faulthandler
import signal
import sys
from typing import Callable


def _positive_int(text: str) -> int:
    """A positive integer, also written ``100_000`` or ``1e5`` (as ``--set`` takes ``3e-4``)."""
    try:
        number = float(text.replace("_", ""))
        value = int(number) if number.is_integer() else 0
    except (ValueError, OverflowError):
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _non_negative_int(text: str) -> int:
    """0 or a positive integer (see :func:`_positive_int`)."""
    if text.strip() == "0":
        return 0
    try:
        return _positive_int(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected 0 or a positive integer, got {text!r}") from None


def _grid_size(text: str) -> int:
    """A grid side in cells, 2..64 (PROTOCOL.md 4.2)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if not 2 <= value <= 64:
        raise argparse.ArgumentTypeError(f"expected a grid size in cells, 2..64, got {text!r}")
    return value


def _obstacles(text: str) -> int | list[int]:
    """``K`` or ``LOW-HIGH`` (a count drawn per layout, protocol 1.1)."""
    try:
        values = [int(part) for part in text.split("-")]
    except ValueError:
        values = []
    if len(values) not in (1, 2) or min(values) < 0 or values != sorted(values):
        raise argparse.ArgumentTypeError(f"expected a count K or a range LOW-HIGH, got {text!r}")
    return values[0] if len(values) == 1 else values


def register(subparsers: argparse._SubParsersAction) -> None:
    """
    Add the ``train`` subcommand to the ``covrl`` command.

    :param subparsers: the ``covrl`` command's subparsers.
    """
    parser = subparsers.add_parser(
        "train",
        help="train PPO or A2C on a coverage simulator",
        description="Train PPO or A2C on the coverage task with the paper's settings (override with "
        "--config/--set). Without --connect a local simulator process is started and stopped.",
    )
    parser.add_argument(
        "--algo",
        choices=["ppo", "a2c", "maskable_ppo"],
        help="the paper's ppo or a2c, or maskable_ppo (PPO that never picks a move its rays show "
        "blocked); required unless --resume",
    )
    parser.add_argument("--obstacles", type=_obstacles, metavar="K",
                        help="obstacles per layout (default 0), or LOW-HIGH to draw the count per layout")
    parser.add_argument("--steps", type=_positive_int, metavar="N",
                        help="total environment steps (default: 500000 without obstacles, 40000000 with)")
    parser.add_argument("--n-envs", type=_positive_int, metavar="N",
                        help="environments stepped together (default: one per simulator)")
    parser.add_argument("--connect", metavar="ENDPOINT", action="append",
                        help="Zenoh endpoint of a running simulator, e.g. tcp/127.0.0.1:7447 (default: start one); "
                        "repeat it to reach several endpoints in one Zenoh session")
    parser.add_argument("--max-steps", type=_positive_int, metavar="N",
                        help="episode cap in training (default: the grid's, 500 steps per 81 cells rounded up: "
                        "the paper's 500 on 9 x 9)")
    parser.add_argument("--scenarios", metavar="FILE",
                        help="train on the layouts (obstacles and start) of this scenario file, dealt in turn and "
                        "again from the first, instead of random ones; they set the grid size (not with --obstacles, "
                        "--width, --height)")
    parser.add_argument("--width", type=_grid_size, metavar="W", help="grid width in cells (default 9, the paper's)")
    parser.add_argument("--height", type=_grid_size, metavar="H", help="grid height in cells (default 9)")
    parser.add_argument("--sim", metavar="ID", action="append",
                        help="id of the simulator to use (default: the first one found); repeat it to "
                        "split the environments over several")
    parser.add_argument("--all-sims", action="store_true",
                        help="split the environments over every simulator found at --connect")
    parser.add_argument("--zenoh-config", metavar="FILE",
                        help="Zenoh JSON5 configuration (TLS, authentication, client mode) to reach --connect")
    parser.add_argument("--seed", type=int, metavar="S", help="seed of the model and the layouts (default: random)")
    parser.add_argument("--out", metavar="DIR", help="run directory (default runs/<algo>-<K>obs-<timestamp>)")
    parser.add_argument("--resume", metavar="CHECKPOINT", help="continue a run from one of its checkpoints")
    parser.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto", help="torch device (default auto)")
    parser.add_argument("--config", metavar="FILE", help="YAML file of hyperparameter overrides")
    parser.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                        help="hyperparameter override, e.g. --set n_steps=256 ent_coef=0.01")
    parser.add_argument("--save-every", type=_positive_int, metavar="N",
                        help="steps between periodic checkpoints (default: a twentieth of --steps)")
    parser.add_argument("--observation", metavar="NAME",
                        help="observation: paper (the default) or egocentric (computed by the trainer from the "
                        "simulator's paper observation, so any simulator serves it), or another preset of the simulator")
    parser.add_argument("--reconnect", action="store_true",
                        help="when the simulator is lost, save a checkpoint, wait for one at the same endpoint "
                        "(same --sim; a new local one without --connect) and continue training")
    parser.add_argument("--reconnect-timeout", type=float, default=120.0, metavar="S",
                        help="seconds to wait for a simulator with --reconnect before stopping (default 120)")
    parser.add_argument("--overlap", action=argparse.BooleanOptionalAction, default=True,
                        help="overlapped rollouts: the simulator steps one group of environments while the policy "
                        "acts for another, the same training as the synchronous loop (default: on; --no-overlap: off)")
    parser.add_argument("--lookahead", action=argparse.BooleanOptionalAction, default=None,
                        help="answer each step from the simulator's previous reply, which predicts the next step "
                        "for every action (protocol 1.4), and send it without waiting: the simulator steps while "
                        "the policy runs, for one environment too; the same training; replaces --overlap "
                        "(default: on for one environment on a simulator that offers it; --no-lookahead: off)")
    parser.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                        help="PPO and A2C: compile each minibatch step or update (loss, gradient, clipping, Adam or "
                        "RMSprop) with torch.compile, the same update about 3.5x faster with the paper's batch of 64 "
                        "(PPO) or 5 (A2C), after up to a minute of "
                        "compiling (needs a C++ compiler; without one SB3's update runs after a warning) (default: "
                        "when 300k steps or more are left; --no-compile: SB3's own update)")
    parser.add_argument("--eval-scenarios", metavar="FILE",
                        help="evaluate the policy on these layouts every --eval-every steps, as covrl eval does "
                        "(eval/* in TensorBoard), and keep the best model as best_model.zip")
    parser.add_argument("--eval-every", type=_positive_int, metavar="N",
                        help="steps between evaluations on --eval-scenarios (default: --save-every's period)")
    parser.set_defaults(func=main)  # fmt: skip
    _register_imitate(subparsers)


def _register_imitate(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "imitate",
        help="train a MaskablePPO policy by imitating the rollout planner (DAgger)",
        description="DAgger on the rollout planner: the planner reads its map out of the egocentric "
        "observation the policy sees, labels every visited state with its best moves, and the policy "
        "is fitted to them after each round. Writes a checkpoint that covrl eval evaluates and "
        "covrl train --resume fine-tunes with MaskablePPO. Without --connect a local simulator is started.",
    )
    parser.add_argument("--steps", type=_positive_int, default=400_000, metavar="N",
                        help="environment steps over all rounds (default %(default)s)")
    parser.add_argument("--rounds", type=_positive_int, default=4, metavar="N",
                        help="DAgger rounds; the planner plays the first, the policy the rest (default %(default)s)")
    parser.add_argument("--n-envs", type=_positive_int, default=64, metavar="N",
                        help="environments stepped together (default %(default)s)")
    parser.add_argument("--obstacles", type=_obstacles, default=[0, 10], metavar="K",
                        help="obstacles per layout, or LOW-HIGH drawn per layout (default 0-10)")
    parser.add_argument("--epochs", type=_positive_int, default=8, metavar="N",
                        help="passes over all kept states after each round (default %(default)s)")
    parser.add_argument("--teacher", choices=["rollout", "privileged"], default="rollout",
                        help="rollout: the planner on the robot's own map (default); privileged: the planner on "
                        "the true layout, which the policy never sees")
    parser.add_argument("--noise", type=float, default=0.2, metavar="P",
                        help="chance of a random safe move instead of the planner's in the first round (default %(default)s)")
    parser.add_argument("--batch-size", type=_positive_int, default=512, metavar="N",
                        help="states per gradient step (default %(default)s)")
    parser.add_argument("--lr", type=float, default=1e-3, metavar="RATE", help="Adam step size (default %(default)s)")
    parser.add_argument("--config", metavar="FILE",
                        help="YAML MaskablePPO hyperparameters: the network, and the PPO phase of a later --resume")
    parser.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                        help="hyperparameter override, e.g. --set policy_kwargs.net_arch=[512,512]")
    parser.add_argument("--connect", metavar="ENDPOINT", action="append",
                        help="Zenoh endpoint of a running simulator (default: start one); repeatable")
    parser.add_argument("--width", type=_grid_size, default=9, metavar="W", help="grid width in cells (default %(default)s)")
    parser.add_argument("--height", type=_grid_size, default=9, metavar="H", help="grid height in cells (default %(default)s)")
    parser.add_argument("--sim", metavar="ID", action="append", help="id of the simulator to use (repeatable)")
    parser.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration to reach --connect")
    parser.add_argument("--seed", type=int, metavar="S", help="seed of the layouts and the network (default: random)")
    parser.add_argument("--out", metavar="DIR", help="run directory (default runs/imitation-<K>obs-<timestamp>)")
    parser.add_argument("--sample", action="store_true",
                        help="the policy plays moves drawn from it (as covrl eval does) instead of its most likely ones")
    parser.add_argument("--init", metavar="CHECKPOINT",
                        help="go on from an earlier covrl imitate checkpoint: its policy and hyperparameters, "
                        "every round played by the policy")
    parser.add_argument("--observation", choices=["egocentric", "local"], default="egocentric",
                        help="the policy's observation: egocentric (the grid's size) or local (the same size on every "
                        "grid, agents/local_window.py) (default %(default)s)")
    parser.add_argument("--sizes", type=_sizes, default=[], metavar="S,S,...",
                        help="with --observation local: square grid sides to train on together, e.g. 9,12,16 "
                        "(--width/--height are then ignored)")
    parser.add_argument("--density", type=_density, metavar="LOW-HIGH",
                        help="with --sizes: obstacle fraction of the grid's cells, drawn per layout, e.g. 0-0.12")
    parser.add_argument("--floors", type=_floors, default=[], metavar="KIND,...",
                        help="with --sizes: train on generated floors too (rooms, aisles, or both: rooms,aisles), "
                        "one more session per size and kind")
    parser.add_argument("--symmetries", action="store_true",
                        help="with --observation local: fit every state turned or mirrored by one of the grid's eight "
                        "symmetries, drawn at random per minibatch")
    parser.add_argument("--teacher-lookahead", type=int, choices=[1, 2, 3], default=1, metavar="MOVES",
                        help="moves the teacher's rollout simulates before its base policy: 1 is the rollout planner "
                        "(default); 2 plans a little shorter coverage on larger grids at several times the labelling time")
    parser.add_argument("--floor-teacher-lookahead", type=int, choices=[1, 2, 3], metavar="MOVES",
                        help="with --floors: the teacher's lookahead on the floor sessions only (default: "
                        "--teacher-lookahead's), e.g. 1 with --teacher-lookahead 2, which plans no shorter in rooms")
    parser.add_argument("--teacher-processes", type=_non_negative_int, default=0, metavar="N",
                        help="worker processes the teacher plans in while the environments step (default 0: in this "
                        "process); the labels are the same, labelling is most of a round's time")
    parser.set_defaults(func=imitate_main)  # fmt: skip


def _sizes(text: str) -> list[int]:
    """``9,12,16`` -> ``[9, 12, 16]`` (grid sides)."""
    return [_grid_size(part) for part in text.split(",") if part.strip()]


def _floors(text: str) -> list[str]:
    """``rooms,aisles`` -> ``["rooms", "aisles"]`` (floor kinds; checked by ``run_imitation``)."""
    return [part.strip() for part in text.split(",") if part.strip()]


def _density(text: str) -> tuple[float, float]:
    """``0-0.12`` -> ``(0.0, 0.12)``; ``0.1`` -> ``(0.1, 0.1)``."""
    try:
        low, _, high = text.partition("-")
        return float(low), float(high or low)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LOW-HIGH fractions such as 0-0.12, got {text!r}") from None


def imitate_main(args: argparse.Namespace) -> int:
    """
    Run ``covrl imitate`` with parsed arguments.

    :return: the exit code: 0 done, 2 an error the user can act on, 130 interrupted (the policy
        fitted so far is saved).
    """
    from covrl.trainer.imitation import run_imitation
    from covrl.trainer.stopping import stop_on_signals

    stop_on_signals()  # the first Ctrl-C or SIGTERM stops; the ones after it are ignored
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    return _exit_code(
        "imitate",
        lambda: run_imitation(
            steps=args.steps,
            rounds=args.rounds,
            n_envs=args.n_envs,
            obstacles=args.obstacles,
            epochs=args.epochs,
            noise=args.noise,
            teacher_name=args.teacher,
            batch_size=args.batch_size,
            learning_rate=args.lr,
            config=args.config,
            overrides=args.overrides,
            connect=args.connect,
            sim_id=args.sim,
            zenoh_config=args.zenoh_config,
            seed=args.seed,
            out=args.out,
            init=args.init,
            width=args.width,
            height=args.height,
            sample=args.sample,
            observation=args.observation,
            sizes=args.sizes,
            density=args.density,
            floors=args.floors,
            symmetries=args.symmetries,
            teacher_lookahead=args.teacher_lookahead,
            teacher_processes=args.teacher_processes,
            floor_teacher_lookahead=args.floor_teacher_lookahead,
        ),
    )


def _exit_code(command: str, run: Callable[[], object]) -> int:
    """Run ``run()`` and turn the errors a user can act on into one line on stderr and an exit code.

    :return: 0 done, 2 an error the user can act on, 130 interrupted.
    """
    from covrl.agents.planner_pool import PlannerPoolError
    from covrl.protocol.errors import ProtocolError
    from covrl.trainer.hyperparams import HyperparamError
    from covrl.protocol.local import SimulatorStartError
    from covrl.trainer.errors import TrainingStopped, UsageError

    try:
        run()
    except TrainingStopped as exc:
        print(f"covrl {command}: {'' if exc.reason == 'interrupted' else 'error: '}{exc}", file=sys.stderr)
        return 130 if exc.reason == "interrupted" else 2
    except ProtocolError as exc:  # unreachable, version_mismatch, invalid_settings, ...
        print(f"covrl {command}: error: {exc.message}", file=sys.stderr)
        return 2
    except (UsageError, HyperparamError, SimulatorStartError, PlannerPoolError, ValueError) as exc:
        print(f"covrl {command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"covrl {command}: interrupted before training started; nothing to save", file=sys.stderr)
        return 130
    return 0


def main(args: argparse.Namespace) -> int:
    """
    Run ``covrl train`` with parsed arguments.

    :param args: the namespace built by the parser of :func:`register`.
    :return: the exit code: 0 done, 2 an error the user can act on, 130 interrupted.
    """
    # Imported here so that `covrl --help` and the simulator commands do not load torch.
    from covrl.trainer.stopping import stop_on_signals
    from covrl.trainer.train import run_training

    # Ctrl-C, `kill` and `docker stop` (SIGTERM) stop training: checkpoint, resume command.
    stop_on_signals()
    # `kill -USR1 <pid>` prints every thread's stack to stderr: to see where a stuck run waits.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    return _exit_code(
        "train",
        lambda: run_training(
            algo=args.algo,
            obstacles=args.obstacles,
            steps=args.steps,
            n_envs=args.n_envs,
            connect=args.connect,
            sim_id=args.sim,
            all_sims=args.all_sims,
            zenoh_config=args.zenoh_config,
            seed=args.seed,
            out=args.out,
            resume=args.resume,
            device=args.device,
            config=args.config,
            overrides=args.overrides,
            save_every=args.save_every,
            observation=args.observation,
            width=args.width,
            height=args.height,
            reconnect=args.reconnect,
            reconnect_timeout=args.reconnect_timeout,
            eval_scenarios=args.eval_scenarios,
            eval_every=args.eval_every,
            overlap=args.overlap,
            lookahead=args.lookahead,
            compile_update=args.compile,
            scenarios=args.scenarios,
            max_steps=args.max_steps,
        ),
    )
