"""What a session may cost its simulator, estimated from its settings before it is built.

A simulator serves many clients from one process, so no request may hold it for long and no
sequence of requests may exhaust its memory. Both are bounded up front, at ``create``, from the
settings alone (PROTOCOL.md section 8, docs/deployment.md section 8):

- **Work** of resetting every environment of the session once, in *work units* (one unit is
  about one grid cell handled by a reset, about 4 microseconds here): per environment,
  ``ENV_RESET_WORK``, plus ``OBSTACLE_WORK`` per obstacle (each is a pymunk body to build),
  plus its cells and ``DRAW_WORK`` for each layout drawn (``completable`` random layouts are
  redrawn: their expected number of draws counts). A session whose
  full reset would exceed the request budget (``max_request_work``) is refused with
  ``invalid_settings``: no reset or step of an accepted session (a step resets at most every
  environment) can cost more. ``create`` itself costs ``ENV_CREATE_WORK`` per environment.
- **Memory** of the session, in bytes, with the obstacles of its layouts counted: sessions are
  admitted while the sum over open sessions stays within the simulator's memory budget
  (``limit_reached`` beyond).
- ``completable`` settings are tried first: layouts are drawn with a private generator (the
  session's own layouts are not affected) until a few completable ones are found or the trial's
  draw count runs out; none found means such layouts are too rare, refused with
  ``invalid_settings``; otherwise their measured rarity enters the work estimate.

The coefficients were measured on the project's development machine (2 shared cores); the
budgets are generous for every current use (9 x 9 grids with up to 1024 environments).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from covrl.protocol.errors import ProtocolError
from covrl.rules.scenarios import random_layout
from covrl.sim_server.settings import WorldSettings

# Work units (about 4 microseconds each here).
ENV_RESET_WORK = 200  # resetting one environment, besides its layout: ~0.8 ms
OBSTACLE_WORK = 50  # building one obstacle's pymunk body: ~200 us
DRAW_WORK = 25  # drawing one random layout, besides its cells
ENV_CREATE_WORK = 75  # building one environment's pymunk space at create: ~0.3 ms
# ~0.5 s on an idle machine here (2-3 times that with the machine loaded). Fits e.g. 428
# environments of 9 x 9 without obstacles, 162 with 10 obstacles, 30 of 64 x 64, or 1 of
# 64 x 64 with 2,000 obstacles.
DEFAULT_MAX_REQUEST_WORK = 131_072
# Sessions whose full reset costs at most this are served inline (e.g. 64 environments of
# 9 x 9 with 10 obstacles: 51,584); heavier ones in turn.
LIGHT_SESSION_WORK = 65_536

# Memory, in bytes.
ENV_BYTES = 110_000  # an environment's pymunk space and bookkeeping (measured: 70-105 KB)
CELL_BYTES = 48  # the per-cell grids of an environment and a reset's temporaries (16 B kept)
OBSTACLE_BYTES = 4_500  # one obstacle's pymunk body and shape (measured: ~4 KB)
DEFAULT_MAX_MEMORY_BYTES = 1024 * 1024 * 1024

# The completable trial: at most this many draws, stopping after COMPLETABLE_TRIAL_HITS hits.
COMPLETABLE_TRIAL_DRAWS = 64
COMPLETABLE_TRIAL_HITS = 8
_TRIAL_SEED = 0


@dataclass(frozen=True)
class SessionCost:
    """The estimated cost of one session.

    :param num_envs: environments in the session
    :param reset_work_per_env: work units to reset one environment
    :param bytes_per_env: bytes one environment holds, its layout's obstacles included
    :param expected_draws: layout draws expected per reset (more than 1 for rare completable layouts)
    """

    num_envs: int
    reset_work_per_env: int
    bytes_per_env: int
    expected_draws: float = 1.0

    @property
    def reset_work(self) -> int:
        """Work units to reset every environment once (the most a reset or step can cost)."""
        return self.num_envs * self.reset_work_per_env

    @property
    def create_work(self) -> int:
        """Work units of the ``create`` that builds the session."""
        return self.num_envs * ENV_CREATE_WORK

    @property
    def bytes(self) -> int:
        """Bytes the session holds at most."""
        return self.num_envs * self.bytes_per_env

    @property
    def heavy(self) -> bool:
        """Whether the session's requests are served in turn rather than inline."""
        return max(self.reset_work, self.create_work) > LIGHT_SESSION_WORK


def most_obstacles(settings: WorldSettings) -> int:
    """The largest obstacle count any layout of the session can have."""
    if settings.scenarios is not None:
        return max(len(scenario.obstacles) for scenario in settings.scenarios)
    if isinstance(settings.obstacles, tuple):
        return settings.obstacles[1]
    return settings.obstacles


def estimate(settings: WorldSettings) -> SessionCost:
    """Estimate what a session with ``settings`` costs (runs the completable trial if needed).

    :param settings: validated settings
    :return: the cost
    :raises ProtocolError: ``invalid_settings`` when completable layouts are too rare to draw
    """
    cells = settings.width * settings.height
    obstacles = most_obstacles(settings)
    draws = 1.0
    if settings.scenarios is None and settings.completable:
        draws = _expected_completable_draws(settings, obstacles)
    reset_work = ENV_RESET_WORK + int(draws * (cells + DRAW_WORK)) + OBSTACLE_WORK * obstacles
    return SessionCost(
        num_envs=settings.num_envs,
        reset_work_per_env=reset_work,
        bytes_per_env=ENV_BYTES + CELL_BYTES * cells + OBSTACLE_BYTES * obstacles,
        expected_draws=draws,
    )


def _expected_completable_draws(settings: WorldSettings, obstacles: int) -> float:
    """Draws per completable layout, from a bounded trial at the densest setting."""
    rng = np.random.default_rng(_TRIAL_SEED)
    hits = draws = 0
    while draws < COMPLETABLE_TRIAL_DRAWS and hits < COMPLETABLE_TRIAL_HITS:
        draws += 1
        try:
            random_layout(rng, settings.width, settings.height, obstacles, completable=True, max_tries=1)
            hits += 1
        except ValueError:
            pass
    if hits == 0:
        raise ProtocolError(
            "invalid_settings",
            f"completable {settings.width}x{settings.height} layouts with {obstacles} obstacles are too rare: "
            f"none in {draws} trial draws, so a reset could take for ever; use fewer obstacles, "
            "completable=false, or explicit scenarios",
        )
    return draws / hits


class Budget:
    """The simulator's budgets: work per request and memory of all open sessions together.

    Not thread-safe by itself: :class:`~covrl.sim_server.session.SessionTable` calls it under its lock.

    :param max_request_work: most work units one request may cost
    :param max_memory_bytes: most bytes all open sessions may hold together
    """

    def __init__(self, max_request_work: int = DEFAULT_MAX_REQUEST_WORK,
                 max_memory_bytes: int = DEFAULT_MAX_MEMORY_BYTES) -> None:
        self.max_request_work = max_request_work
        self.max_memory_bytes = max_memory_bytes
        self.reserved_bytes = 0

    def check_work(self, cost: SessionCost) -> None:
        """Refuse a session whose reset (or create) would exceed the request budget.

        :raises ProtocolError: ``invalid_settings`` naming the budget and the estimate
        """
        work = max(cost.reset_work, cost.create_work)
        if work > self.max_request_work:
            per_env = max(cost.reset_work_per_env, ENV_CREATE_WORK)
            fits = max(self.max_request_work // per_env, 0)
            raise ProtocolError(
                "invalid_settings",
                f"resetting this session would cost {work} work units ({cost.num_envs} environments x "
                f"{per_env}: {ENV_RESET_WORK} + {OBSTACLE_WORK} per obstacle + cells and {DRAW_WORK} per layout drawn), above this simulator's "
                f"budget of {self.max_request_work} per request (limits.max_request_work, --max-request-work); "
                + (f"use at most {fits} environment(s) per session, or a smaller grid or fewer obstacles"
                   if fits else "use a smaller grid or fewer obstacles"),
            )

    def reserve(self, cost: SessionCost) -> None:
        """Reserve the memory of a new session.

        :raises ProtocolError: ``limit_reached`` when the memory budget cannot hold it
        """
        left = self.max_memory_bytes - self.reserved_bytes
        if cost.bytes > left:
            raise ProtocolError(
                "limit_reached",
                f"this session needs about {_mb(cost.bytes)} MB and the simulator's memory budget "
                f"(limits.max_memory_mb, --max-memory-mb {_mb(self.max_memory_bytes)}) has {_mb(max(left, 0))} MB "
                "left; use fewer or smaller environments, close unused sessions, or use another simulator",
            )
        self.reserved_bytes += cost.bytes

    def release(self, cost: SessionCost) -> None:
        """Give back the memory of a closed session."""
        self.reserved_bytes -= cost.bytes


def _mb(count: int) -> int:
    return -(-count // (1024 * 1024))
