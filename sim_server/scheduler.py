"""Heavy requests of a simulator, served one at a time, clients in turn.

The simulator answers light requests (``hello``, ``status``, and the ``reset``/``step``/``close``
of light sessions) at once on Zenoh's threads. Requests that may take long (every ``create``,
and every request on a session whose full reset is heavy, see :mod:`covrl.sim_server.budget`) go to
a :class:`FairScheduler` instead: one worker thread runs them, taking the clients with waiting
requests in turn (round robin), so that a client queueing many heavy requests delays another
client's by at most one of its own, and the light requests of everybody never wait for them.
Each client may have a few requests waiting; more are refused with ``limit_reached``.
The worker also rests after each task as long as the task ran (a duty cycle of one half), so
heavy requests never take more than half of a core from the light ones, even back to back.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict, deque
from typing import Callable

from covrl.protocol.errors import ProtocolError

logger = logging.getLogger("covrl.sim")

DEFAULT_MAX_WAITING_PER_CLIENT = 4
DEFAULT_MAX_WAITING = 256
# The worker's share of time spent running tasks when they come back to back.
DEFAULT_DUTY_CYCLE = 0.5


class Task:
    """One request waiting for the worker.

    :param run: answers the request (must not raise; the server's answer function never does)
    :param refuse: answers it with an error instead (when the scheduler closes first)
    """

    __slots__ = ("run", "refuse")

    def __init__(self, run: Callable[[], None], refuse: Callable[[ProtocolError], None]) -> None:
        self.run = run
        self.refuse = refuse


class FairScheduler:
    """Runs submitted tasks on one worker thread, one client's task after another's.

    :param max_waiting_per_client: tasks one client may have waiting (``limit_reached`` beyond)
    :param max_waiting: tasks all clients together may have waiting
    :param duty_cycle: after a task that ran ``t`` seconds the worker rests
        ``t * (1 / duty_cycle - 1)`` seconds (1.0: never rests)
    """

    def __init__(self, max_waiting_per_client: int = DEFAULT_MAX_WAITING_PER_CLIENT,
                 max_waiting: int = DEFAULT_MAX_WAITING, duty_cycle: float = DEFAULT_DUTY_CYCLE) -> None:
        if not 0.0 < duty_cycle <= 1.0:
            raise ValueError(f"duty_cycle must be in (0, 1], got {duty_cycle!r}")
        self.max_waiting_per_client = max_waiting_per_client
        self.max_waiting = max_waiting
        self.duty_cycle = duty_cycle
        self._queues: OrderedDict[str, deque[Task]] = OrderedDict()
        self._waiting = 0
        self._changed = threading.Condition()
        self._closed = False
        self._worker = threading.Thread(target=self._work, name="covrl-heavy-requests", daemon=True)
        self._worker.start()

    def submit(self, client: str, task: Task) -> None:
        """Queue ``task`` of ``client``.

        :raises ProtocolError: ``limit_reached`` when the client (or everybody) has too many
            requests waiting, ``internal`` when the scheduler is closed
        """
        with self._changed:
            if self._closed:
                raise ProtocolError("internal", "the simulator is shutting down; use another simulator")
            queue = self._queues.get(client)
            if queue is not None and len(queue) >= self.max_waiting_per_client:
                raise ProtocolError(
                    "limit_reached",
                    f"client {client!r} already has {len(queue)} heavy requests waiting on this simulator "
                    f"(at most {self.max_waiting_per_client}); wait for their replies before sending more",
                )
            if self._waiting >= self.max_waiting:
                raise ProtocolError(
                    "limit_reached",
                    f"this simulator has {self._waiting} heavy requests waiting from its clients; "
                    "retry later or use another simulator",
                )
            if queue is None:
                queue = self._queues[client] = deque()
            queue.append(task)
            self._waiting += 1
            self._changed.notify()

    def waiting(self) -> int:
        """The number of tasks waiting (not counting the one running)."""
        with self._changed:
            return self._waiting

    def close(self) -> None:
        """Stop the worker after its current task; refuse every task still waiting."""
        with self._changed:
            self._closed = True
            left = [task for queue in self._queues.values() for task in queue]
            self._queues.clear()
            self._waiting = 0
            self._changed.notify_all()
        for task in left:
            task.refuse(ProtocolError("internal", "the simulator shut down before serving this request"))
        if threading.current_thread() is not self._worker:
            self._worker.join(timeout=10.0)

    def _next(self) -> Task | None:
        """The next task, clients in turn; None once closed."""
        with self._changed:
            while not self._queues and not self._closed:
                self._changed.wait()
            if self._closed:
                return None
            client, queue = next(iter(self._queues.items()))
            task = queue.popleft()
            self._waiting -= 1
            del self._queues[client]
            if queue:  # its other tasks wait for every other client's turn
                self._queues[client] = queue
            return task

    def _work(self) -> None:
        while (task := self._next()) is not None:
            started = time.monotonic()
            try:
                task.run()
            except Exception:  # run never raises by contract; never let the worker die
                logger.exception("a heavy request failed outside its answer")
            rest = (time.monotonic() - started) * (1.0 / self.duty_cycle - 1.0)
            with self._changed:  # woken early only by close()
                self._changed.wait_for(lambda: self._closed, timeout=rest)
