"""Settings of a session's coverage world (PROTOCOL.md section 4.2), validated."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from covrl.protocol.errors import ProtocolError
from covrl.rules.grid import MAX_SIZE, MIN_SIZE
from covrl.rules.reward import REWARDS
from covrl.rules.scenarios import Scenario
from covrl.sim_server.observations import OBSERVATIONS

INITIAL_COVERAGE = ("start", "window")
MAX_EPISODE_STEPS = 1_000_000
MAX_SEED = 2**63 - 1


@dataclass(frozen=True)
class WorldSettings:
    """Everything that defines a session's environments.

    :param width: grid cells along x (2..64).
    :param height: grid cells along y (2..64).
    :param obstacles: obstacles per random layout, or ``(low, high)``: each layout draws its count
        uniformly in ``low..high`` (one policy for several densities).
    :param scenarios: explicit layouts instead of random ones, dealt in order.
    :param num_envs: environments stepped together.
    :param seed: seed of the layout generator; None draws fresh entropy.
    :param max_steps: episode cap; reaching it truncates the episode.
    :param observation: observation preset name.
    :param reward: reward preset name.
    :param autoreset: environments reset themselves when an episode ends.
    :param completable: random layouts are redrawn until every free cell is coverable.
    :param initial_coverage: ``"start"`` covers the start cell at reset (the paper), ``"window"`` its 3x3 window.
    :param lookahead: every reset and step reply also carries what the next step would give for
        each action (PROTOCOL.md 4.7); needs ``autoreset``.
    """

    width: int = 9
    height: int = 9
    obstacles: int | tuple[int, int] = 0
    scenarios: tuple[Scenario, ...] | None = None
    num_envs: int = 1
    seed: int | None = None
    max_steps: int = 500
    observation: str = "paper"
    reward: str = "paper"
    autoreset: bool = True
    completable: bool = False
    initial_coverage: str = "start"
    lookahead: bool = False

    @classmethod
    def from_dict(cls, data: object, max_envs: int = 1024) -> "WorldSettings":
        """Validate a settings map from the wire; missing keys take their defaults.

        When ``scenarios`` is given and ``width``/``height`` are not, the grid size is taken from
        the scenarios (which must all share it).

        :param data: the ``settings`` map of a ``create`` request.
        :param max_envs: the simulator's limit on ``num_envs``.
        :raises ProtocolError: code ``invalid_settings``, with a message naming the setting.
        """
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise _invalid(f"settings must be a map, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        values = {key: value for key, value in data.items() if key in known}

        scenarios = values.get("scenarios")
        if scenarios is not None:
            if not isinstance(scenarios, (list, tuple)) or not scenarios:
                raise _invalid("scenarios must be a non-empty list of scenario maps")
            parsed = []
            for number, item in enumerate(scenarios):
                try:
                    parsed.append(Scenario.from_dict(item))
                except ValueError as exc:
                    raise _invalid(f"scenarios[{number}]: {exc}") from None
            values.setdefault("width", parsed[0].width)
            values.setdefault("height", parsed[0].height)
            values["scenarios"] = tuple(parsed)

        if isinstance(values.get("obstacles"), (list, tuple)):
            values["obstacles"] = tuple(values["obstacles"])
        settings = cls(**values)
        settings._check(max_envs, OBSERVATIONS, REWARDS)
        return settings

    def _check(self, max_envs: int, observations: dict, rewards: dict) -> None:
        _int_in("width", self.width, MIN_SIZE, MAX_SIZE)
        _int_in("height", self.height, MIN_SIZE, MAX_SIZE)
        most = self.width * self.height - 2
        if isinstance(self.obstacles, tuple):
            if len(self.obstacles) != 2:
                raise _invalid(f"obstacles must be an integer or [low, high], got {list(self.obstacles)!r:.60}")
            _int_in("obstacles low", self.obstacles[0], 0, most)
            _int_in("obstacles high", self.obstacles[1], self.obstacles[0], most)
        else:
            _int_in("obstacles", self.obstacles, 0, most)
        _int_in("num_envs", self.num_envs, 1, max_envs)
        _int_in("max_steps", self.max_steps, 1, MAX_EPISODE_STEPS)
        if self.seed is not None:
            _int_in("seed", self.seed, 0, MAX_SEED)
        for name in ("autoreset", "completable", "lookahead"):
            if not isinstance(getattr(self, name), bool):
                raise _invalid(f"{name} must be true or false, got {getattr(self, name)!r:.60}")
        if self.lookahead and not self.autoreset:
            raise _invalid("lookahead needs autoreset true (a reply's lookahead stops at the end of an episode); "
                           "leave autoreset at its default or lookahead false")
        # Names are checked to be strings before any lookup: a list or map from the wire is
        # unhashable (a dict lookup would raise TypeError), an Array has no truth value.
        if not isinstance(self.observation, str) or self.observation not in observations:
            raise _invalid(
                f"observation must be the name of an observation preset, one of {', '.join(observations)}; "
                f"got {_shown(self.observation)}"
            )
        if not isinstance(self.reward, str) or self.reward not in rewards:
            raise _invalid(
                f"reward must be the name of a reward preset, one of {', '.join(rewards)}; got {_shown(self.reward)}"
            )
        if not isinstance(self.initial_coverage, str) or self.initial_coverage not in INITIAL_COVERAGE:
            raise _invalid(
                f"initial_coverage must be one of {', '.join(INITIAL_COVERAGE)}, got {_shown(self.initial_coverage)}"
            )
        for number, scenario in enumerate(self.scenarios or ()):
            if (scenario.width, scenario.height) != (self.width, self.height):
                raise _invalid(
                    f"scenarios[{number}] is {scenario.width}x{scenario.height}, the session is {self.width}x{self.height}"
                )

    def obstacle_count(self, rng) -> int:
        """The number of obstacles of the next random layout (drawn from ``rng`` for a range)."""
        if isinstance(self.obstacles, tuple):
            low, high = self.obstacles
            return int(rng.integers(low, high + 1))
        return self.obstacles

    def to_dict(self) -> dict:
        """The settings as a plain map (the ``settings`` echoed by ``create``)."""
        data = asdict(self)
        if isinstance(self.obstacles, tuple):
            data["obstacles"] = list(self.obstacles)
        data["scenarios"] = None if self.scenarios is None else [s.to_dict() for s in self.scenarios]
        return data


def _invalid(message: str) -> ProtocolError:
    return ProtocolError("invalid_settings", message)


def _shown(value: object) -> str:
    """``value`` for an error message: a string quoted, anything else by type and (short) repr."""
    if isinstance(value, str):
        return repr(value)
    return f"{type(value).__name__} {value!r:.60}"


def _int_in(name: str, value: object, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise _invalid(f"{name} must be an integer in {low}..{high}, got {value!r:.60}")
