"""Suite ``channel``: what Zenoh costs, from its floor (an echo) to real simulator steps.

For each environment count, three things are timed in interleaved loops (so that a burst of
load on the machine hits all three alike):

- ``echo``: a raw Zenoh query to :mod:`covrl.benchmarks.echo` in another process, whose payload is
  the bytes of a real step reply of that many environments, echoed back unchanged: the floor
  of any request/reply over Zenoh from Python with that much data;
- ``remote``: ``RemoteSession.step`` on a real ``python -m covrl.sim_server serve`` process through
  :class:`~covrl.protocol.client.SimClient` (encode, query, decode, simulate, encode, reply, decode);
- ``in_process``: ``CoverageWorld.step`` on the same settings, no transport;

and, beside them, the floors and what fewer wake-ups would buy (issue 15):

- ``socket``: a raw TCP socket ping-pong of the same bytes with another Python process
  (:mod:`covrl.benchmarks.socket_floor`): the floor of any two-process request/reply here;
- ``echo_low_latency``: the echo with Zenoh's low-latency transport and QoS off on both sides;
- ``remote_spin``: ``RemoteSession.step`` through a client that polls for its reply for
  :data:`SPIN` seconds before blocking.

Random actions, 9x9 grids, 5 obstacles, the paper's observation.
"""

from __future__ import annotations

from contextlib import ExitStack
from typing import Any

import numpy as np

from covrl.benchmarks.core import ENV_COUNTS, make_world, random_actions
from covrl.benchmarks.echo import EchoClient, EchoProcess
from covrl.benchmarks.socket_floor import SocketEchoClient, SocketEchoProcess
from covrl.benchmarks.timing import LoopStats, calibrate, summarise, time_calls
from covrl.protocol.client import SimClient
from covrl.protocol.codec import encode
from covrl.protocol.local import LocalSimulator

OBSTACLES = 5
KINDS = ("echo", "remote", "in_process", "socket", "echo_low_latency", "remote_spin")
SPIN = 200e-6  # seconds the remote_spin client polls before it blocks


def step_reply_size(num_envs: int, samples: int = 64) -> int:
    """Median size in bytes of an encoded step reply of ``num_envs`` environments (random actions)."""
    world = make_world(num_envs, OBSTACLES, seed=1)
    actions = random_actions(num_envs, samples, seed=1)
    return int(np.median([len(encode(world.step(a))) for a in actions]))


def bench_env_count(num_envs: int, peers: dict[str, Any], seconds: float, repeats: int) -> dict[str, Any]:
    """Time every kind of :data:`KINDS` on steps of ``num_envs`` environments.

    :param peers: ``{"client", "spin_client", "echo", "echo_low_latency", "socket"}``: a
        :class:`SimClient`, one with ``spin`` set, two :class:`EchoClient` and a :class:`SocketEchoClient`
    :return: ``{"num_envs", "payload_bytes", <each kind>, "ratios", "floors"}``, each kind a
        :func:`~covrl.benchmarks.timing.summarise` dict; ``ratios`` holds ``remote_p50_over_echo_p50``
        and ``remote_over_in_process_steps`` (steps/s); ``floors`` the p50 ratios of the new rows
    """
    actions = random_actions(num_envs, 4096)
    payload = b"\x00" * step_reply_size(num_envs)
    session = peers["client"].create(num_envs=num_envs, obstacles=OBSTACLES, seed=0)
    session.reset(seed=0)
    spin_session = peers["spin_client"].create(num_envs=num_envs, obstacles=OBSTACLES, seed=0)
    spin_session.reset(seed=0)
    world = make_world(num_envs, OBSTACLES)
    calls = {
        "echo": lambda i: peers["echo"].echo(payload),
        "remote": lambda i: session.step(actions[i % len(actions)]),
        "in_process": lambda i: world.step(actions[i % len(actions)]),
        "socket": lambda i: peers["socket"].echo(payload),
        "echo_low_latency": lambda i: peers["echo_low_latency"].echo(payload),
        "remote_spin": lambda i: spin_session.step(actions[i % len(actions)]),
    }
    try:
        counts = {kind: calibrate(call, seconds) for kind, call in calls.items()}
        loops: dict[str, list[LoopStats]] = {kind: [] for kind in KINDS}
        for _ in range(repeats):
            for kind in KINDS:
                loops[kind].append(time_calls(calls[kind], counts[kind]))
    finally:
        session.close()
        spin_session.close()
    result: dict[str, Any] = {"num_envs": num_envs, "payload_bytes": len(payload)}
    result.update({kind: summarise(loops[kind], num_envs) for kind in KINDS})
    result["ratios"] = {
        "remote_p50_over_echo_p50": result["remote"]["p50_us"] / result["echo"]["p50_us"],
        "remote_over_in_process_steps": result["remote"]["steps_per_s"] / result["in_process"]["steps_per_s"],
    }
    p50 = {kind: result[kind]["p50_us"] for kind in KINDS}
    result["floors"] = {
        "echo_over_socket": p50["echo"] / p50["socket"],
        "remote_over_socket": p50["remote"] / p50["socket"],
        "echo_low_latency_over_echo": p50["echo_low_latency"] / p50["echo"],
        "remote_spin_over_echo": p50["remote_spin"] / p50["echo"],
    }
    return result


def run(quick: bool = False) -> list[dict[str, Any]]:
    """Run the ``channel`` suite: start an echo and a simulator process, time every env count.

    :param quick: short loops and fewer repeats (a smoke run, not for the report)
    :return: one result per environment count
    """
    seconds, repeats = (0.05, 2) if quick else (0.4, 7)
    with ExitStack() as stack:
        echo_process = stack.enter_context(EchoProcess())
        fast_echo_process = stack.enter_context(EchoProcess(low_latency=True))
        socket_process = stack.enter_context(SocketEchoProcess())
        # 256 environments in one request are above the default work budget of a request.
        budget = ("--max-request-work", str(4 * 131072))
        simulator = stack.enter_context(LocalSimulator(extra_args=("--log-level", "warning", *budget)))
        peers: dict[str, Any] = {
            "echo": EchoClient(echo_process.endpoint, echo_process.sim_id),
            "echo_low_latency": EchoClient(fast_echo_process.endpoint, fast_echo_process.sim_id, low_latency=True),
            "socket": SocketEchoClient(socket_process.port),
        }
        for peer in peers.values():
            stack.callback(peer.close)
        peers["client"] = stack.enter_context(SimClient(simulator.endpoint, sim_id=simulator.sim_id))
        peers["spin_client"] = stack.enter_context(SimClient(simulator.endpoint, sim_id=simulator.sim_id, spin=SPIN))
        return [bench_env_count(n, peers, seconds, repeats) for n in ENV_COUNTS]
