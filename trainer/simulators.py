"""The simulators a training run steps: finding them, connecting to them, and the environment over them.

:func:`open_simulators` is what ``covrl train`` and ``covrl imitate`` call at the start of a run and
again after a lost simulator comes back (:func:`wait_for_simulators`): it starts a
:class:`~covrl.protocol.local.LocalSimulator` unless told where simulators are, opens one
:class:`~covrl.protocol.client.SimClient` per simulator and the SB3 VecEnv over them (one
:class:`~covrl.trainer.vec_env.RemoteVecEnv`, the overlapped groups of
:mod:`covrl.trainer.overlap`, or steps answered from lookaheads), and returns all of it as one
:class:`Simulators` to close.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from stable_baselines3.common.vec_env import VecEnv

from covrl.agents.memory import AGENT_SIDE_OBSERVATIONS
from covrl.protocol.client import SimClient, discover_simulators
from covrl.protocol.errors import ProtocolError
from covrl.protocol.local import LocalSimulator, SimulatorStartError
from covrl.protocol.lookahead import offers_lookahead
from covrl.protocol.transport import open_zenoh
from covrl.trainer.eager_vec_env import EagerRemoteVecEnv
from covrl.trainer.errors import UsageError
from covrl.trainer.grouped_vec_env import split_groups
from covrl.trainer.memory import simulator_settings
from covrl.trainer.overlap import overlap_groups
from covrl.trainer.vec_env import RemoteVecEnv, RobotMemoryVecEnv

Endpoints = str | list[str] | None  # one Zenoh endpoint, several (one Zenoh session), or None


def endpoint_list(connect: Endpoints) -> list[str] | None:
    """
    :return: ``connect`` as a list of endpoints, or None when it names none.
    """
    if connect is None:
        return None
    endpoints = [connect] if isinstance(connect, str) else [str(endpoint) for endpoint in connect]
    return endpoints or None


def shown(endpoints: Endpoints) -> str:
    """:return: the endpoints, comma-separated, for messages."""
    return ", ".join(endpoint_list(endpoints) or [])


def find_simulators(endpoint: Endpoints, zenoh_config: str | None = None, timeout: float = 5.0) -> list[str]:
    """
    List the simulators alive at ``endpoint`` (a liveliness query), waiting up to ``timeout``
    seconds for the first one.

    :param endpoint: where to connect, one endpoint or several (``None``: as ``zenoh_config`` says).
    :param zenoh_config: optional Zenoh JSON5 configuration file.
    :return: their ids, sorted; empty when none answered.
    """
    zsession = open_zenoh(connect=endpoint_list(endpoint), config_file=zenoh_config)
    try:
        deadline = time.monotonic() + timeout
        while True:
            found = discover_simulators(zsession, timeout=1.0)
            if found or time.monotonic() > deadline:
                return found
            time.sleep(0.2)
    finally:
        zsession.close()


def open_clients(
    endpoint: Endpoints,
    sim_ids: list[str],
    all_sims: bool = False,
    zenoh_config: str | None = None,
    timeout: float = 5.0,
) -> list[SimClient]:
    """
    Connect to the simulators to train on: every one found (``all_sims``), those named in
    ``sim_ids``, or else the first one found.

    :param endpoint: where to connect, one endpoint or several in one Zenoh session (``None``: as
        ``zenoh_config`` says).
    :param zenoh_config: optional Zenoh JSON5 configuration file (TLS, client mode, ...).
    :param timeout: seconds to wait for each simulator to appear.
    :return: one open client per simulator (the caller closes them).
    :raises protocol.errors.SimulatorUnreachable: when a simulator is not found.
    """
    if all_sims:
        sim_ids = find_simulators(endpoint, zenoh_config, timeout) or sim_ids
    clients: list[SimClient] = []
    try:
        for sim_id in sim_ids or [None]:
            clients.append(SimClient(endpoint_list(endpoint), sim_id=sim_id, zenoh_config=zenoh_config, discover_timeout=timeout))
    except BaseException:
        for client in clients:
            client.close()
        raise
    return clients


@dataclass
class Simulators:
    """
    The simulators a run trains on and the environment over them, as :func:`open_simulators`
    opened them; :meth:`close` closes the environment, the clients and a local simulator.
    """

    endpoint: Endpoints
    clients: list[SimClient]
    env: VecEnv
    local: LocalSimulator | None
    closer: contextlib.ExitStack
    lookahead: bool = False  # the steps are answered from the simulators' lookaheads

    @property
    def names(self) -> str:
        """The ids of the simulators lost (all of them when none is known to be lost), comma-separated."""
        return ", ".join(c.sim_id for c in self.clients if c.lost) or ", ".join(c.sim_id for c in self.clients)

    def close(self) -> None:
        self.closer.close()


def open_simulators(
    connect: Endpoints,
    sim_ids: list[str],
    all_sims: bool,
    zenoh_config: str | None,
    n_envs: int | None,
    env_kwargs: dict[str, Any],
    timeout: float = 5.0,
    verbose: int = 1,
    overlap: bool = False,
    lookahead: bool | None = False,
) -> Simulators:
    """
    Start a local simulator (when neither ``connect`` nor ``zenoh_config`` says where simulators
    are), connect to the simulators (see :func:`open_clients`) and open a
    :class:`~covrl.trainer.vec_env.RemoteVecEnv` of ``n_envs`` environments (default: one per simulator)
    over them. Used at the start of a run and again after a reconnect.

    The simulators are asked for the ``paper`` observation whenever the run's observation is
    computed agent-side (``egocentric``, :mod:`covrl.agents.memory`), so that any simulator that
    implements the paper's sensors serves the run; the environment is then wrapped in a
    :class:`~covrl.trainer.vec_env.RobotMemoryVecEnv`, which also gives the action masks (for the
    ``paper`` observation too). Other presets are the simulator's own and pass through.

    :param timeout: seconds to wait for each simulator to appear.
    :param overlap: split the environments into groups (:func:`covrl.trainer.overlap.overlap_groups`,
        one session per group and simulator) for overlapped rollouts; False: one RemoteVecEnv.
    :param lookahead: one RemoteVecEnv whose steps are answered from the simulators' lookaheads
        (:mod:`covrl.protocol.lookahead`); takes the place of ``overlap``. ``None``: as
        :func:`default_lookahead` says.
    :return: everything opened (the caller closes it).
    :raises UsageError: ``n_envs`` is fewer than the simulators.
    :raises protocol.errors.SimulatorUnreachable: when a simulator is not found.
    :raises protocol.local.SimulatorStartError: the local simulator did not start.
    """
    with contextlib.ExitStack() as stack:
        endpoint, targets, local = connect, sim_ids, None
        if connect is None and zenoh_config is None:
            local = stack.enter_context(LocalSimulator(sim_id=sim_ids[0] if sim_ids else None))
            endpoint, targets = local.endpoint, [local.sim_id]
            if verbose:
                print(f"started local simulator {local.sim_id} on {local.endpoint}", flush=True)
        clients = open_clients(endpoint, targets, all_sims, zenoh_config, timeout)
        for client in clients:
            stack.callback(client.close)
        n_envs = n_envs or len(clients)
        if n_envs < len(clients):
            raise UsageError(f"--n-envs {n_envs} is fewer than the {len(clients)} simulators to use")
        settings, observation = simulator_settings(env_kwargs), env_kwargs.get("observation", "paper")

        if lookahead is None:
            lookahead = default_lookahead(n_envs, clients)
        overlap = overlap and not lookahead

        def make_env(share: int, offset: int) -> VecEnv:  # environments offset.. of the run
            seed = None if settings["seed"] is None else settings["seed"] + offset
            vec_class = EagerRemoteVecEnv if overlap else RemoteVecEnv
            remote = vec_class(share, clients=clients, **{**settings, "seed": seed}, lookahead=lookahead)
            return RobotMemoryVecEnv(remote, observation) if observation in ("paper", *AGENT_SIDE_OBSERVATIONS) else remote

        env = split_groups(n_envs, overlap_groups(n_envs, len(clients)), make_env) if overlap else make_env(n_envs, 0)
        stack.callback(env.close)
        return Simulators(endpoint, clients, env, local, stack.pop_all(), lookahead)


def default_lookahead(n_envs: int, clients: list[SimClient]) -> bool:
    """Whether a run answers its steps from lookaheads unless told: with one environment (where
    nothing can overlap) on a simulator that lists the ``lookahead`` capability (PROTOCOL.md 4.7).

    With one environment it is the fastest way through Zenoh (BENCHMARKS.md); with more, the
    overlapped collector is as fast or faster, and the lookahead adds work to the simulator.
    """
    return n_envs == 1 and all(offers_lookahead(client) for client in clients)


def wait_for_simulators(open_again: Callable[[float], Simulators], timeout: float) -> tuple[Simulators | None, str]:
    """
    Call ``open_again(attempt_timeout)`` (:func:`open_simulators` with the run's settings) until
    it succeeds or ``timeout`` seconds have passed.

    :return: the simulators opened, or ``None`` and the last error.
    """
    deadline = time.monotonic() + timeout
    while True:
        remaining = deadline - time.monotonic()
        try:
            return open_again(min(5.0, max(remaining, 1.0))), ""
        except (ProtocolError, ValueError, SimulatorStartError) as exc:
            last = getattr(exc, "message", None) or str(exc)
        if time.monotonic() >= deadline:
            return None, last
        time.sleep(min(0.5, max(deadline - time.monotonic(), 0.0)))
