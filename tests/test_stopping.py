"""The signal policy of ``covrl train`` and ``covrl imitate`` (``trainer.stopping``), in this process.

The end-to-end cases (a run stopped by SIGTERM, Ctrl-C pressed again and again) are in
``test_train_cli.py``; these check the rules themselves, including the one no run can be made to
show on demand: a first interrupt swallowed on its way up still stops the run.
"""

from __future__ import annotations

import os
import signal
import sys

import pytest

from covrl.trainer import stopping


@pytest.fixture
def stop_signals():
    """Install the policy for one test, then give SIGINT and SIGTERM back their handlers."""
    before = {signum: signal.getsignal(signum) for signum in (signal.SIGINT, signal.SIGTERM)}
    hook = sys.unraisablehook
    # As from a terminal: a suite started in a shell's background inherits SIGINT ignored.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    stopping.stop_on_signals()
    yield
    for signum, handler in before.items():
        signal.signal(signum, handler)
    sys.unraisablehook = hook


def test_the_first_signal_interrupts_and_the_next_ones_are_ignored_with_one_line(stop_signals, capfd):
    assert stopping.stop_requested() is None
    stopping.raise_if_stop_requested()  # nothing asked yet: no exception
    with pytest.raises(KeyboardInterrupt, match="SIGTERM"):
        os.kill(os.getpid(), signal.SIGTERM)
        signal.sigtimedwait([], 0)  # give the handler its turn (it runs between bytecodes)
    assert stopping.stop_requested() == "SIGTERM"
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGINT):
        os.kill(os.getpid(), signum)  # raises nothing now
    err = capfd.readouterr().err
    assert err.count("already stopping") == 1 and "SIGINT ignored" in err and f"kill -9 {os.getpid()}" in err


def test_a_swallowed_interrupt_stops_learning_at_the_next_step(stop_signals):
    try:
        os.kill(os.getpid(), signal.SIGINT)
        signal.sigtimedwait([], 0)
    except KeyboardInterrupt:
        pass  # what a finalizer or a careless `except BaseException` would do
    callback = stopping.StopRequestCallback()
    with pytest.raises(KeyboardInterrupt, match="SIGINT"):
        callback._on_step()  # what SB3 calls after each step


class _Finalizer:
    def __init__(self, error: BaseException) -> None:
        self.error = error

    def __del__(self) -> None:
        raise self.error  # Python drops it and reports it through sys.unraisablehook


def test_a_swallowed_interrupt_is_not_reported_as_a_traceback_but_other_dropped_errors_are(stop_signals, monkeypatch):
    reported = []
    monkeypatch.setattr(stopping, "_report_unraisable", lambda unraisable: reported.append(unraisable.exc_value))
    _Finalizer(KeyboardInterrupt("SIGINT"))  # before any signal: not the stop's, reported
    try:
        os.kill(os.getpid(), signal.SIGINT)
        signal.sigtimedwait([], 0)
    except KeyboardInterrupt:
        pass
    _Finalizer(KeyboardInterrupt("SIGINT"))  # the stop's own interrupt, dropped by a finalizer: quiet
    _Finalizer(ValueError("a real error"))  # still reported
    assert [type(error).__name__ for error in reported] == ["KeyboardInterrupt", "ValueError"]


def test_a_signal_ignored_at_the_start_stays_ignored():
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a shell's background job
        stopping.stop_on_signals()
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
    finally:
        signal.signal(signal.SIGINT, before[0])
        signal.signal(signal.SIGTERM, before[1])
