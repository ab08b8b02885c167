"""Black-box conformance suite for covrl simulators (``covrl conformance``).

Modeled on dm_env_rpc's compliance tests: every check talks to a running simulator over raw
Zenoh queries, using only what ``PROTOCOL.md`` defines (this package never imports the
simulator's code), and yields a :class:`CheckResult` with a reason. Checks for optional
features (``autoreset``, ``seeding``, ``scenarios``, ``stream``) are skipped when the simulator
does not list the capability in ``hello``.

One module per operation or concern, each readable on its own:

- :mod:`~covrl.protocol.conformance.discovery`, :mod:`~covrl.protocol.conformance.hello`,
  :mod:`~covrl.protocol.conformance.create`, :mod:`~covrl.protocol.conformance.reset`,
  :mod:`~covrl.protocol.conformance.step`, :mod:`~covrl.protocol.conformance.close`,
  :mod:`~covrl.protocol.conformance.status`, :mod:`~covrl.protocol.conformance.stream`: the operations;
- :mod:`~covrl.protocol.conformance.world` (the rules of section 7), :mod:`~covrl.protocol.conformance.wire`
  (sections 1-2), :mod:`~covrl.protocol.conformance.errors` (section 5),
  :mod:`~covrl.protocol.conformance.liveliness` (section 8);
- the shared parts: :mod:`~covrl.protocol.conformance.checks` (results, :func:`expect`),
  :mod:`~covrl.protocol.conformance.rpc` (raw requests), :mod:`~covrl.protocol.conformance.harness` (the
  simulator under test and session helpers), :mod:`~covrl.protocol.conformance.replies` (reply
  formats), :mod:`~covrl.protocol.conformance.runner` (the order of the checks, running them).

Use it from Python::

    from covrl.protocol.conformance import run_conformance
    results = run_conformance("tcp/127.0.0.1:7447")
    assert all(r.passed for r in results)

or from the shell: ``covrl conformance --connect tcp/127.0.0.1:7447``.
"""

from covrl.protocol.conformance.checks import CheckFailed, CheckResult, CheckSkipped, expect
from covrl.protocol.conformance.harness import SessionInfo
from covrl.protocol.conformance.rpc import Reply, Rpc
from covrl.protocol.conformance.runner import CHECKS, ConformanceSuite, all_passed, format_results, run_conformance

__all__ = [
    "CHECKS", "CheckFailed", "CheckResult", "CheckSkipped", "ConformanceSuite", "Reply", "Rpc", "SessionInfo",
    "all_passed", "expect", "format_results", "run_conformance",
]
