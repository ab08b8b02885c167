"""How a signal stops a run: Ctrl-C (SIGINT) and ``kill`` / ``docker stop`` (SIGTERM).

The first signal raises :class:`KeyboardInterrupt` in the main thread; the training loop
(:func:`covrl.trainer.train.run_training`, :func:`covrl.trainer.imitation.run_imitation`)
turns it into a checkpoint and a resume command. The signals after it are ignored, with one
line on stderr, so that a second Ctrl-C cannot cut short the checkpoint being written or the
simulator being stopped. Should the first :class:`KeyboardInterrupt` ever be swallowed on its
way up (raised inside code that drops exceptions, such as a finalizer or a weak reference's
callback), :class:`StopRequestCallback` raises it again at the next step, so a run that was asked
to stop does; Python's "Exception ignored in ..." report of the swallowed one, a traceback the
user did nothing to earn, is left out (:func:`_quiet_swallowed_stop`).
"""

from __future__ import annotations

import os
import signal
import sys

from stable_baselines3.common.callbacks import BaseCallback

_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

#: The name of the signal that asked the run to stop, once one did.
_requested: str | None = None
_said_already_stopping = False
#: The unraisable hook in place before :func:`stop_on_signals`: every other dropped error goes to it.
_report_unraisable = sys.__unraisablehook__


def stop_on_signals() -> None:
    """Make SIGINT and SIGTERM stop the run (call it once, from the main thread, before training).

    A signal ignored when the command started (SIGINT in a shell's background job) stays ignored.
    """
    global _requested, _said_already_stopping, _report_unraisable
    _requested, _said_already_stopping = None, False
    if sys.unraisablehook is not _quiet_swallowed_stop:
        _report_unraisable = sys.unraisablehook
        sys.unraisablehook = _quiet_swallowed_stop
    for signum in _STOP_SIGNALS:
        if signal.getsignal(signum) is not signal.SIG_IGN:
            signal.signal(signum, _interrupt)


def stop_requested() -> str | None:
    """:return: the name of the signal that asked the run to stop (``"SIGTERM"``), or ``None``."""
    return _requested


def raise_if_stop_requested() -> None:
    """Raise :class:`KeyboardInterrupt` when a signal has asked the run to stop.

    :raises KeyboardInterrupt: named after the signal.
    """
    if _requested is not None:
        raise KeyboardInterrupt(_requested)


class StopRequestCallback(BaseCallback):
    """Stop learning at the next step once a signal has asked to (see the module's docstring)."""

    def _on_step(self) -> bool:
        raise_if_stop_requested()
        return True


def _interrupt(signum: int, frame: object) -> None:
    global _requested
    _requested = signal.Signals(signum).name
    for other in _STOP_SIGNALS:
        if signal.getsignal(other) is _interrupt:
            signal.signal(other, _already_stopping)
    raise KeyboardInterrupt(_requested)


def _quiet_swallowed_stop(unraisable: "sys.UnraisableHookArgs") -> None:
    # The stop's own KeyboardInterrupt, dropped by a finalizer: raised again at the next step.
    if isinstance(unraisable.exc_value, KeyboardInterrupt) and _requested is not None:
        return
    _report_unraisable(unraisable)


def _already_stopping(signum: int, frame: object) -> None:
    global _said_already_stopping
    if not _said_already_stopping:
        _said_already_stopping = True
        # os.write, not print: the main thread may be inside a write to stderr right now.
        os.write(2, f"covrl: already stopping (writing the checkpoint, stopping the simulator); "
                    f"{signal.Signals(signum).name} ignored; kill -9 {os.getpid()} quits at once\n".encode())  # fmt: skip
