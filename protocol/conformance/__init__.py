"""Black-box conformance suite for covrl simulators (``covrl conformance``).

Modeled on dm_env_rpc's compliance tests: every check talks to a running simulator over raw
Zenoh queries, using only what ``PROTOCOL.md`` defines (this package never imports the
simulator's code), and yields a :class:`CheckResult` with a reason. Checks for optional
features (``autoreset``, ``seeding``, ``scenarios``, ``stream``) are skipped when the simulator
does not list the capability in ``hello``.

One module per operation or concern, each readable on its own:

- :mod:`~protocol.conformance.discovery`, :mod:`~protocol.conformance.hello`,
  :mod:`~protocol.conformance.create`, :mod:`~protocol.conformance.reset`,
  :mod:`~protocol.conformance.step`, :mod:`~protocol.conformance.close`,
  :mod:`~protocol.conformance.status`, :mod:`~protocol.conformance.stream`: the operations;
- :mod:`~protocol.conformance.world` (the rules of section 7), :mod:`~protocol.conformance.wire`
  (sections 1-2), :mod:`~protocol.conformance.errors` (section 5),
  :mod:`~protocol.conformance.liveliness` (section 8);
- the shared parts: :mod:`~protocol.conformance.checks` (results, :func:`expect`),
  :mod:`~protocol.conformance.rpc` (raw requests), :mod:`~protocol.conformance.harness` (the
  simulator under test and session helpers), :mod:`~protocol.conformance.replies` (reply
  formats), :mod:`~protocol.conformance.runner` (the order of the checks, running them).

Use it from Python::

    from protocol.conformance import run_conformance
    results = run_conformance("tcp/127.0.0.1:7447")
    assert all(r.passed for r in results)

or from the shell: ``covrl conformance --connect tcp/127.0.0.1:7447``.
"""

from protocol.conformance.checks import CheckFailed, CheckResult, CheckSkipped, expect
from protocol.conformance.harness import SessionInfo
from protocol.conformance.rpc import Reply, Rpc
from protocol.conformance.runner import CHECKS, ConformanceSuite, all_passed, format_results, run_conformance

__all__ = [
    "CHECKS", "CheckFailed", "CheckResult", "CheckSkipped", "ConformanceSuite", "Reply", "Rpc", "SessionInfo",
    "all_passed", "expect", "format_results", "run_conformance",
]
