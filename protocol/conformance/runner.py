"""Runs the checks in order against one simulator and reports each as PASS, FAIL or SKIP.

Whatever a check raises becomes its result: :class:`CheckFailed` a FAIL with its reason,
:class:`CheckSkipped` a SKIP, and any other exception (a reply so malformed that the check
tripped over it) a FAIL naming the exception and where it happened. The suite itself never
raises because of a simulator, and one check's failure never stops the others.
"""

from __future__ import annotations

import contextlib
import traceback
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import zenoh

from covrl.protocol.conformance import (
    close, create, discovery, errors, hello, liveliness, lookahead, reset, status, step, stream, wire, world,
)
from covrl.protocol.conformance.checks import CheckFailed, CheckResult, CheckSkipped
from covrl.protocol.conformance.harness import Harness
from covrl.protocol.keys import validate_id

Check = Callable[[Harness], str]

# Every check, in the order they run. The first two set up the rest: ``discovery`` finds the
# simulator, ``hello`` stores its capabilities and limits; without a hello the rest are skipped.
CHECKS: tuple[tuple[str, Check], ...] = (
    ("discovery", discovery.check_discovery),
    ("hello", hello.check_hello),
    ("hello_minor_version", hello.check_hello_minor_version),
    ("hello_capabilities_optional", hello.check_hello_capabilities_optional),
    ("version_mismatch", hello.check_version_mismatch),
    ("create", create.check_create),
    ("create_settings_echo", create.check_create_settings_echo),
    ("create_settings_types", create.check_create_settings_types),
    ("create_scenario_settings", create.check_create_scenario_settings),
    ("step_before_reset", step.check_step_before_reset),
    ("reset", reset.check_reset),
    ("reset_index", reset.check_reset_index),
    ("reset_request_forms", reset.check_reset_request_forms),
    ("random_layouts", world.check_random_layouts),
    ("step", step.check_step),
    ("integer_action_dtypes", step.check_integer_action_dtypes),
    ("step_action_forms", step.check_step_action_forms),
    ("step_error_order", step.check_step_error_order),
    ("world_rules", world.check_world_rules),
    ("complete_at_reset", world.check_complete_at_reset),
    ("autoreset", step.check_autoreset),
    ("no_autoreset", step.check_no_autoreset),
    ("seeding", world.check_seeding),
    ("rejected_step_changes_nothing", step.check_rejected_step_changes_nothing),
    ("scenarios", world.check_scenarios),
    ("lookahead", lookahead.check_lookahead),
    ("lookahead_needs_autoreset", lookahead.check_lookahead_needs_autoreset),
    ("unknown_fields_ignored", wire.check_unknown_fields_ignored),
    ("ok_reply_key", wire.check_ok_reply_key),
    ("status", status.check_status),
    ("status_request_and_load", status.check_status_request_and_load),
    ("stream", stream.check_stream),
    ("client_liveliness", liveliness.check_client_liveliness),
    ("error_unknown_op", errors.check_error_unknown_op),
    ("error_bad_request_msgpack", errors.check_error_bad_request_msgpack),
    ("error_bad_request_random_bytes", errors.check_error_bad_request_random_bytes),
    ("error_bad_request_not_map", errors.check_error_bad_request_not_map),
    ("error_bad_request_fields", errors.check_error_bad_request_fields),
    ("error_bad_request_nesting", errors.check_error_bad_request_nesting),
    ("error_too_large", errors.check_error_too_large),
    ("error_no_handshake", errors.check_error_no_handshake),
    ("error_invalid_settings", errors.check_error_invalid_settings),
    ("error_unknown_session", errors.check_error_unknown_session),
    ("error_other_client_session", errors.check_error_other_client_session),
    ("error_closed_session", close.check_error_closed_session),
    ("error_wrong_action_count", errors.check_error_wrong_action_count),
    ("error_invalid_action", errors.check_error_invalid_action),
    ("error_limit_reached", errors.check_error_limit_reached),
    ("alive_after_errors", liveliness.check_alive_after_errors),
)
# The checks that run before (and without) a hello reply.
_SETUP_CHECKS = ("discovery", "hello")
_PACKAGE_DIR = Path(__file__).resolve().parent
# Longest exception text put in a FAIL line.
_MAX_EXCEPTION_TEXT = 300


class ConformanceSuite(Harness):
    """Runs every check against one simulator.

    :param zsession: an open Zenoh session that can reach the simulator
    :param sim_id: the simulator to test; None: the first one discovered
    :param timeout: seconds to wait for each reply (and for discovery)
    """

    def checks(self) -> list[tuple[str, Callable[[], str]]]:
        """The checks in the order they run: ``(name, function)``; each returns its reason."""
        return [(name, lambda check=check: check(self)) for name, check in CHECKS]

    def run(self) -> list[CheckResult]:
        """Run every check and return the results (the suite never raises for a bad simulator)."""
        try:
            return [self.run_one(name, check) for name, check in self.checks()]
        finally:
            self.cleanup()

    def run_one(self, name: str, check: Callable[[], str]) -> CheckResult:
        """Run one check, turning its outcome (or any exception) into a result; close its sessions."""
        if name not in _SETUP_CHECKS and self.hello is None:
            return CheckResult(name, True, "not run: needs a simulator that answers hello", skipped=True)
        try:
            return CheckResult(name, True, check())
        except CheckSkipped as exc:
            return CheckResult(name, True, str(exc), skipped=True)
        except CheckFailed as exc:
            return CheckResult(name, False, str(exc))
        except Exception as exc:  # a reply so malformed that the check tripped over it
            return CheckResult(name, False, f"unexpected {type(exc).__name__} while checking ({_where(exc)}): {_text(exc)}")
        finally:
            self.close_sessions()


def _where(exc: BaseException) -> str:
    """``file.py:line`` of the innermost check frame ``exc`` went through (a frame of this package
    other than the runner, else the innermost frame of all)."""
    frames = traceback.extract_tb(exc.__traceback__)
    ours = [f for f in frames if Path(f.filename).resolve().parent == _PACKAGE_DIR and Path(f.filename).name != "runner.py"]
    frame = (ours or frames)[-1]
    return f"{Path(frame.filename).name}:{frame.lineno}"


def _text(exc: BaseException) -> str:
    """``str(exc)``, shortened, and never raising itself."""
    try:
        text = str(exc)
    except Exception:
        text = f"<{type(exc).__name__} whose message cannot be shown>"
    return text if len(text) <= _MAX_EXCEPTION_TEXT else text[:_MAX_EXCEPTION_TEXT] + "..."


@contextlib.contextmanager
def _zenoh_for(target: zenoh.Session | str | Sequence[str] | None, config_file: str | None) -> Iterator[zenoh.Session]:
    """Yield ``target`` if it is a Zenoh session, else a session connected to it (closed afterwards)."""
    if isinstance(target, zenoh.Session):
        yield target
        return
    from covrl.protocol.transport import open_zenoh

    zsession = open_zenoh(connect=target, config_file=config_file)
    try:
        yield zsession
    finally:
        zsession.close()


def run_conformance(
    zsession_or_endpoint: zenoh.Session | str | Sequence[str] | None,
    sim_id: str | None = None,
    timeout: float = 5.0,
    config_file: str | None = None,
) -> list[CheckResult]:
    """Run the conformance suite against one simulator.

    :param zsession_or_endpoint: an open Zenoh session, or endpoint(s) to connect to
        (e.g. ``"tcp/127.0.0.1:7447"``); None uses Zenoh's defaults (multicast scouting)
    :param sim_id: the simulator to test; None: the first simulator discovered
    :param timeout: seconds to wait for discovery and for each reply
    :param config_file: a Zenoh JSON5 configuration file (only when endpoints are given)
    :return: one :class:`CheckResult` per check, in order
    :raises ValueError: on a malformed endpoint or an unusable Zenoh configuration
    """
    if sim_id is not None:
        validate_id(sim_id, "simulator id")
    with _zenoh_for(zsession_or_endpoint, config_file) as zsession:
        return ConformanceSuite(zsession, sim_id, timeout).run()


def format_results(results: list[CheckResult]) -> str:
    """Render results as ``STATUS name: reason`` lines and a summary line.

    :param results: what :func:`run_conformance` returned
    :return: the text to print
    """
    lines = [f"{r.status} {r.name}: {r.reason}" for r in results]
    failed = sum(r.status == "FAIL" for r in results)
    skipped = sum(r.skipped for r in results)
    passed = len(results) - failed - skipped
    lines.append(f"{passed} passed, {failed} failed, {skipped} skipped")
    return "\n".join(lines)


def all_passed(results: list[CheckResult]) -> bool:
    """Whether no check failed (skipped checks do not fail the suite)."""
    return all(r.passed for r in results)
