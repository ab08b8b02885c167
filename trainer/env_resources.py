"""What a gymnasium environment holds on a simulator, freed on ``close()`` or when it is collected.

An environment may start a local simulator process (no endpoint given, as ``covrl train``
does), open a :class:`~covrl.protocol.client.SimClient` and open sessions on it. They are kept in an
:class:`EnvResources` that is released once: by ``close()``, or by a ``weakref.finalize``
when the environment is garbage-collected without ``close()`` (a notebook that rebinds ``env``
sixty-five times would otherwise fill the simulator's session table). Whatever is still open
when the interpreter exits is released before Python waits for its threads: an open Zenoh
session keeps a non-daemon thread alive, and the process would never end.
"""

from __future__ import annotations

import contextlib
import threading
import weakref
from typing import Any, Callable

from covrl.protocol.client import SimClient
from covrl.protocol.errors import ProtocolError
from covrl.protocol.local import LocalSimulator


# The finalisers of the resources not released yet, run at interpreter exit.
_OPEN: set[weakref.finalize] = set()


def _release_all_at_exit() -> None:
    """Release every environment's resources still open (runs before Python joins its threads)."""
    for finaliser in list(_OPEN):
        finaliser()


# threading's exit hooks run before the interpreter waits for non-daemon threads (atexit's run after).
_register = getattr(threading, "_register_atexit", None)
if _register is not None:
    _register(_release_all_at_exit)
else:  # pragma: no cover - CPython has had threading._register_atexit since 3.9
    import atexit

    atexit.register(_release_all_at_exit)


class EnvResources:
    """
    The client (and local simulator) an environment uses, and what to free, in reverse order.

    :param connect: Zenoh endpoint(s) of the simulator; ``None`` (with no ``client``) starts a
        local simulator process on a free loopback port, stopped on release.
    :param sim_id: the simulator to use (default: the first one found, or a fresh local id).
    :param client: an open client to use instead; it is left open on release.
    """

    def __init__(self, connect: str | list[str] | None, sim_id: str | None, client: SimClient | None) -> None:
        self._stack = contextlib.ExitStack()
        self.local: LocalSimulator | None = None
        try:
            if client is None:
                if connect is None:
                    self.local = LocalSimulator(sim_id=sim_id).start()
                    self._stack.callback(self.local.stop)
                    connect, sim_id = self.local.endpoint, self.local.sim_id
                client = SimClient(connect, sim_id=sim_id)
                self._stack.callback(client.close)
        except BaseException:
            self._stack.close()
            raise
        self.client = client

    def on_release(self, release: Callable[[], Any]) -> None:
        """Run ``release()`` first when the resources are freed (e.g. a session's ``close``); protocol errors are ignored."""

        def quietly() -> None:
            try:
                release()
            except ProtocolError:
                pass  # the simulator is gone or already forgot the session: nothing left to free

        self._stack.callback(quietly)

    def release(self) -> None:
        """Close the sessions, the client opened here, then stop the local simulator. Safe to call twice."""
        self._stack.close()

    def bind(self, owner: object) -> weakref.finalize:
        """
        Release these resources when ``owner`` is garbage-collected.

        :return: the finaliser; calling it releases at once (and only once): ``owner.close()``
            should call it.
        """
        finaliser: weakref.finalize

        def release() -> None:
            _OPEN.discard(finaliser)
            self.release()

        finaliser = weakref.finalize(owner, release)
        finaliser.atexit = False  # _release_all_at_exit runs it earlier
        _OPEN.add(finaliser)
        return finaliser
