"""The latency options of issue 15 and the floors the channel benchmark measures them against.

Real processes on loopback: a simulator, the Zenoh echo (default and low-latency transport) and
the raw socket echo. No timing is asserted; each option must give the same answers as the default.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from covrl.benchmarks.echo import EchoClient, EchoProcess
from covrl.benchmarks.socket_floor import SocketEchoClient, SocketEchoProcess
from covrl.protocol.client import SimClient
from covrl.protocol.transport import make_config


def test_a_spinning_client_gets_the_same_replies_as_a_blocking_one(sim_server):
    endpoint, sim_id = sim_server
    actions = np.random.default_rng(0).integers(0, 4, size=(40, 3))
    observations = []
    for spin in (0.0, 0.0005):
        with SimClient(endpoint, sim_id=sim_id, spin=spin) as client:
            assert client.spin == spin
            session = client.create(num_envs=3, obstacles=5, seed=7, autoreset=True)
            session.reset(seed=7)
            observations.append(np.stack([np.asarray(session.step(a)["obs"]) for a in actions]))
    assert observations[0].shape == (40, 3, 11)
    assert np.array_equal(observations[0], observations[1])


@pytest.mark.parametrize("spin", [-0.1, 2.0, "fast", True])
def test_a_bad_spin_is_refused_before_connecting(spin):
    with pytest.raises(ValueError, match=r"spin must be a number of seconds in \[0, 1\)"):
        SimClient("tcp/127.0.0.1:1", spin=spin)


def test_low_latency_config_turns_qos_off():
    config = make_config(connect=["tcp/127.0.0.1:7447"], low_latency=True)
    assert json.loads(config.get_json("transport/unicast/lowlatency")) is True
    assert json.loads(config.get_json("transport/unicast/qos/enabled")) is False
    default = make_config(connect=["tcp/127.0.0.1:7447"])
    assert json.loads(default.get_json("transport/unicast/lowlatency")) is False


def test_the_low_latency_echo_and_the_socket_floor_echo_the_bytes():
    payload = bytes(range(256)) * 8
    with EchoProcess(low_latency=True) as process:
        echo = EchoClient(process.endpoint, process.sim_id, low_latency=True)
        try:
            assert echo.echo(payload) == payload
        finally:
            echo.close()
    with SocketEchoProcess() as process:
        floor = SocketEchoClient(process.port)
        try:
            assert floor.echo(payload) == payload
            assert floor.echo(b"") == b""
        finally:
            floor.close()
