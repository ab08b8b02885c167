"""The ``rollout`` planner's best moves for many robot maps at once, in worker processes.

The planner is plain Python on one core, and rating every move of a state means simulating
whole coverages: on 24 x 24 grids about 13 ms per state (a two-move lookahead, 3.5x that). Where
many states wait for their best moves (the labels of ``covrl imitate``), a :class:`PlannerPool`
rates them in ``processes`` workers. Robot ``i`` of a batch always goes to worker
``i % processes``, so that each worker's planner memo (which remembers the simulations along one
robot's path) keeps serving that robot's next state, and :meth:`PlannerPool.submit` returns at
once: the caller goes on (steps its environments) while the workers plan. The answers are those
of :meth:`RolloutPlanner.best_moves <covrl.agents.planners.RolloutPlanner.best_moves>` in this
process: the planner is deterministic and its memo only remembers exact costs.
"""

from __future__ import annotations

import multiprocessing
import signal
import traceback
from typing import Any, Callable

from covrl.agents.planners import RolloutPlanner
from covrl.agents.robot_map import RobotMap
from covrl.rules.bitgrid import bit_grid

#: A robot map as bit masks of its grid: ``(cell of the robot, covered cells, known obstacles)``.
Masks = tuple[int, int, int]


class PlannerPoolError(RuntimeError):
    """A worker failed on a request (the message holds its traceback) or ended."""


class PlannerPool:
    """``processes`` worker processes, each holding a :class:`RolloutPlanner` per grid size and lookahead.

    Use it as a context manager, or call :meth:`close`; the workers also end when this process
    does. One submission is answered at a time: :meth:`submit` refuses a second one before the
    first is collected.

    :param processes: worker processes (at least 1).
    """

    def __init__(self, processes: int) -> None:
        if isinstance(processes, bool) or not isinstance(processes, int) or processes < 1:
            raise ValueError(f"processes must be a positive whole number, got {processes!r}")
        context = multiprocessing.get_context("spawn")  # no copy of this process's threads (Zenoh, torch)
        self._pipes = []
        self._workers = []
        for _ in range(processes):
            mine, theirs = context.Pipe()
            worker = context.Process(target=_serve, args=(theirs,), daemon=True, name="covrl-planner")
            worker.start()
            theirs.close()
            self._pipes.append(mine)
            self._workers.append(worker)
        self._pending = False

    @property
    def processes(self) -> int:
        """The number of worker processes."""
        return len(self._workers)

    def submit(self, width: int, height: int, lookahead: int, robots: list[Masks]) -> Callable[[], list[list[int]]]:
        """Start rating the safe moves of ``robots`` on a ``width`` x ``height`` grid.

        :param lookahead: the planner's lookahead (:class:`~covrl.agents.planners.RolloutPlanner`).
        :param robots: robot maps as :data:`Masks`.
        :return: a function that waits for the answers and returns, per robot, the moves
            :meth:`RolloutPlanner.best_moves <covrl.agents.planners.RolloutPlanner.best_moves>` gives.
        :raises RuntimeError: a submission is still waiting to be collected, or the pool is closed.
        :raises PlannerPoolError: a worker has ended (the returned function raises it too when a
            worker fails on the request or ends before answering); a pool that lost a worker is closed.
        """
        if self._pending:
            raise RuntimeError("collect the previous submission's moves before submitting more")
        if not self._pipes:
            raise RuntimeError("the planner pool is closed")
        n = len(self._pipes)
        for k, pipe in enumerate(self._pipes):
            try:
                pipe.send((width, height, lookahead, robots[k::n]))
            except (BrokenPipeError, OSError):
                error = self._ended(k)
                self.close()  # a worker is gone: the pool cannot answer whole batches any more
                raise error from None
        self._pending = True

        def collect() -> list[list[int]]:
            try:
                answers = [self._receive(k) for k in range(n)]  # every worker's, so that no answer is left behind
            except PlannerPoolError:
                self.close()  # a worker is gone: the others' answers could not be matched to batches any more
                raise
            finally:
                self._pending = False
            for k, (kind, payload) in enumerate(answers):
                if kind == "error":
                    raise PlannerPoolError(f"planner worker {k} failed:\n{payload}")
            moves: list[list[int]] = [[] for _ in robots]
            for k, (_, share) in enumerate(answers):
                moves[k::n] = share
            return moves

        return collect

    def _receive(self, k: int) -> tuple[str, Any]:
        try:
            return self._pipes[k].recv()
        except (EOFError, OSError):
            raise self._ended(k) from None

    def _ended(self, k: int) -> PlannerPoolError:
        self._workers[k].join(1)
        return PlannerPoolError(f"planner worker {k} ended unexpectedly (exit code {self._workers[k].exitcode})")

    def close(self) -> None:
        """Stop the workers (waits up to 5 s each, then terminates them)."""
        for pipe in self._pipes:
            try:
                pipe.send(None)
            except (BrokenPipeError, OSError):
                pass
        for worker in self._workers:
            worker.join(5)
            if worker.is_alive():
                worker.terminate()
                worker.join(5)
        for pipe in self._pipes:
            pipe.close()
        self._pipes, self._workers = [], []

    def __enter__(self) -> "PlannerPool":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _serve(pipe: Any) -> None:
    """A worker's loop: answer ``(width, height, lookahead, robots)`` until ``None`` or the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle; it closes the pool
    planners: dict[tuple[int, int, int], RolloutPlanner] = {}
    while True:
        try:
            request = pipe.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        try:
            width, height, lookahead, robots = request
            key = (width, height, lookahead)
            if key not in planners:
                planners[key] = RolloutPlanner(bit_grid(width, height), lookahead=lookahead)
            planner = planners[key]
            answer: tuple[str, Any] = ("moves", [planner.best_moves(RobotMap.from_masks(planner.grid, *robot)) for robot in robots])
        except Exception:  # noqa: BLE001 - sent back to the parent, which raises it
            answer = ("error", traceback.format_exc())
        pipe.send(answer)
