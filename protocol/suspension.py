"""Notice when this process was suspended (SIGSTOP, a debugger, a starved machine).

A process that is stopped for longer than Zenoh's lease loses its links: when it resumes, its
Zenoh session finds no message from its peers for longer than their lease and drops them, and
they drop it. To a ``SimClient`` that looks exactly like its simulator vanishing. The
:class:`SuspensionWatch` tells the two apart: a daemon thread wakes every ``TICK_SECONDS`` and
records a gap when it woke much later than asked, which only happens when the whole process
did not run.
"""

from __future__ import annotations

import threading
import time

TICK_SECONDS = 0.25
# A wake-up this much later than asked counts as a suspension.
SUSPENDED_GAP_SECONDS = 2.0


class SuspensionWatch:
    """Records the longest recent stretch during which this process did not run.

    :param clock: the time source (monotonic seconds: it keeps counting while the process is stopped)
    """

    def __init__(self, clock=time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._gaps: list[tuple[float, float]] = []  # (when it resumed, seconds it did not run)
        self._last_tick = clock()
        self._thread = threading.Thread(target=self._watch, name="covrl-suspension-watch", daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        while True:
            time.sleep(TICK_SECONDS)
            with self._lock:
                now = self._clock()
                gap = now - self._last_tick - TICK_SECONDS
                if gap >= SUSPENDED_GAP_SECONDS:
                    self._gaps = [g for g in self._gaps if now - g[0] < 600.0] + [(now, gap)]
                self._last_tick = now

    def suspended_within(self, seconds: float) -> float | None:
        """How long this process was suspended, if it resumed from a suspension in the last ``seconds``.

        A suspension that ended so recently that the watch's own thread has not woken since counts
        too: after SIGCONT the caller's thread may well run before the watch's.

        :return: the longest such suspension in seconds, or None
        """
        with self._lock:
            now = self._clock()
            recent = [gap for when, gap in self._gaps if now - when <= seconds]
            pending = now - self._last_tick - TICK_SECONDS
        if pending >= SUSPENDED_GAP_SECONDS:
            recent.append(pending)
        return max(recent) if recent else None


_watch: SuspensionWatch | None = None
_watch_lock = threading.Lock()


def watch() -> SuspensionWatch:
    """The process's :class:`SuspensionWatch`, started on first use."""
    global _watch
    with _watch_lock:
        if _watch is None:
            _watch = SuspensionWatch()
        return _watch
