"""What a mean return and a mean episode length, under the paper's reward, allow the success rate to be.

SB3's training indicators (``rollout/ep_rew_mean`` and ``rollout/ep_len_mean``, the paper's
Tables 3 and 5) are means over the same last episodes. Under the paper's reward
(:mod:`covrl.rules.reward`) every step that moves or stays without a collision earns
``r_step + 0.01 = -0.09`` plus ``0.1`` per newly covered cell, so an episode of length ``L``
has ``R + 0.09 L`` equal to:

- a success: ``10 + 0.1 G``, where ``G`` is the cells left to cover at the start (80 on the open
  9 x 9 grid; 75 with 5 obstacles in 99.8% of the paper's random layouts), with ``L`` at least
  the move bound of :mod:`covrl.rules.bounds` and at most the cap;
- a collision on step ``L`` (``1 <= L < cap``): ``-10.01 + 0.1 g`` with ``0 <= g < G`` cells
  gained before it;
- a truncation (``L = cap``): ``0.1 g`` with ``0 <= g < G``.

A set of episodes with mean return ``R`` and mean length ``L`` is a mix of these; the success
rates of the mixes that match both means form an interval, which :func:`success_bounds` finds
(or reports that no mix matches, when the two means cannot come from this reward, grid and cap).
The bounds treat the gains and lengths of each kind as free within their ranges, so they are wide
(never wrong) where these are coupled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from covrl.rules.bounds import fewest_moves
from covrl.rules.episode import PAPER_MAX_STEPS
from covrl.rules.reward import COLLISION_PENALTY, COMPLETION_BONUS, COVER_REWARD, SAFE_MOVE_REWARD, STEP_PENALTY

#: Cells a success covers after the start on the paper's 9 x 9 grid, by obstacle count: 80 on the
#: open grid; with 5 random obstacles 75 on 99.8% of the paper's layouts (20,000 drawn; fewer, down
#: to 11, where obstacles wall cells off: one such episode among the 100 of a mean would move a
#: bound by less than 0.3 points).
PAPER_TO_COVER = {0: 80, 5: 75}


@dataclass(frozen=True)
class SuccessBounds:
    """The success rates that a mean return and length allow.

    :param low: the lowest success rate of a matching mix of episodes, ``None`` when none matches.
    :param high: the highest, ``None`` when none matches.
    """

    low: float | None
    high: float | None

    @property
    def feasible(self) -> bool:
        """Whether some mix of episodes has both means."""
        return self.low is not None

    def describe(self) -> str:
        """The range in percent, ``"62.0-95.5%"``, or ``"none (impossible)"``."""
        if self.low is None or self.high is None:
            return "none (impossible)"
        return f"{100 * self.low:.1f}-{100 * self.high:.1f}%"


def success_bounds(
    mean_return: float,
    mean_length: float,
    to_cover: int | tuple[int, int],
    shortest_success: int,
    max_steps: int = 500,
    collisions: bool = True,
    rounding: float = 0.005,
    resolution: int = 20_000,
) -> SuccessBounds:
    """
    The range of success rates consistent with ``mean_return`` and ``mean_length`` (see the module docstring).

    :param mean_return: the episodes' mean return (``ep_rew_mean``).
    :param mean_length: their mean length in steps (``ep_len_mean``).
    :param to_cover: ``G``, the cells a success covers after the start (80 on the open 9 x 9 grid),
        or the ``(least, most)`` over the episodes' layouts.
    :param shortest_success: the fewest steps of a success (e.g. :func:`covrl.rules.bounds.lower_bound`, 25
        on the open 9 x 9 grid from an inner start; smaller is safe).
    :param max_steps: the episode cap (the paper's 500).
    :param collisions: whether episodes can end on a collision (not on a grid without obstacles).
    :param rounding: how far each mean may be from the true one (0.005: printed with two decimals,
        as the paper's are; it also covers the float32 sums of the rewards).
    :param resolution: success rates tried, evenly spaced over 0..1 (the bounds are exact to 1 / resolution).
    :return: the lowest and highest matching success rates, or both ``None``.
    :raises ValueError: on a non-finite mean, a mean length not above 0, or settings that describe no episode.
    """
    if rounding < 0:
        raise ValueError(f"rounding must be at least 0; got {rounding}")
    if not (np.isfinite(mean_return) and np.isfinite(mean_length)) or mean_length <= 0:
        raise ValueError(f"mean_return and mean_length must be finite, mean_length positive; got {mean_return}, {mean_length}")
    least_cover, most_cover = (to_cover, to_cover) if np.ndim(to_cover) == 0 else to_cover
    if not 1 <= least_cover <= most_cover or max_steps < 2 or not 1 <= shortest_success <= max_steps or resolution < 1:
        raise ValueError(
            f"need 1 <= to_cover (least <= most), max_steps >= 2 and 1 <= shortest_success <= max_steps; "
            f"got {to_cover}, {max_steps}, {shortest_success}"
        )
    per_step = STEP_PENALTY + SAFE_MOVE_REWARD
    k = mean_return - per_step * mean_length  # R + 0.09 L, averaged
    success_k = COMPLETION_BONUS + COVER_REWARD * np.array([least_cover, most_cover])  # least, most
    gain_k = COVER_REWARD * (most_cover - 1)  # the most a failure gains
    crash_k = COLLISION_PENALTY - SAFE_MOVE_REWARD  # a collision's step against a safe one

    s = np.linspace(0.0, 1.0, resolution + 1)
    rest = 1.0 - s
    # For each success rate s: the collision rates c in [0, 1 - s] (0 without obstacles; the rest,
    # 1 - s - c, truncations) for which some mix meets both means. Each mean must lie between the
    # least and the most that the kinds of episode give, both linear in c: (a + b c).
    c_low, c_high = np.zeros_like(s), (rest if collisions else np.zeros_like(s))
    constraints = (  # (mean, how far it may be off, least, most)
        # R + 0.09 L: successes success_k, truncations 0 .. gain_k, collisions crash_k .. crash_k + gain_k.
        (k, rounding - per_step * rounding, (s * success_k[0], crash_k), (s * success_k[1] + rest * gain_k, crash_k)),
        # L: successes shortest_success .. max_steps, truncations max_steps, collisions 1 .. max_steps - 1.
        (mean_length, rounding, (s * shortest_success + rest * max_steps, 1.0 - max_steps), (np.full_like(s, max_steps), -1.0)),
    )
    for target, tol, (least_a, least_b), (most_a, most_b) in constraints:
        c_low, c_high = _at_least(c_low, c_high, least_a, least_b, target + tol)  # least <= target
        c_low, c_high = _at_least(c_low, c_high, -most_a, -most_b, -(target - tol))  # most >= target
    ok = c_low <= c_high + 1e-12
    if not ok.any():
        return SuccessBounds(None, None)
    return SuccessBounds(float(s[ok].min()), float(s[ok].max()))


def _at_least(
    c_low: np.ndarray, c_high: np.ndarray, a: np.ndarray, b: float, target: float
) -> tuple[np.ndarray, np.ndarray]:
    """Narrow ``[c_low, c_high]`` to the ``c`` with ``a + b c <= target`` (``b`` not 0)."""
    bound = (target - a) / b
    return (c_low, np.minimum(c_high, bound)) if b > 0 else (np.maximum(c_low, bound), c_high)


def paper_success_bounds(mean_return: float, mean_length: float, obstacles: int, max_steps: int = 500) -> SuccessBounds:
    """:func:`success_bounds` on the paper's 9 x 9 grid with ``obstacles`` random obstacles (0 or 5).

    :raises ValueError: for an obstacle count other than those of :data:`PAPER_TO_COVER`.
    """
    if obstacles not in PAPER_TO_COVER:
        raise ValueError(f"the paper's grid has {sorted(PAPER_TO_COVER)} obstacles in training; got {obstacles}")
    to_cover = PAPER_TO_COVER[obstacles]
    return success_bounds(mean_return, mean_length, to_cover, fewest_moves(to_cover), max_steps=max_steps,
                          collisions=obstacles > 0)  # fmt: skip


def checkpoint_success_bounds(settings: dict) -> SuccessBounds | None:
    """:func:`paper_success_bounds` of a checkpoint's own training indicators, under its own episode cap.

    ``settings`` is what :func:`covrl.agents.checkpoints.read_settings` returns. ``None`` when the
    bounds do not apply: the checkpoint recorded no training means, or it was not trained on the
    paper's 9 x 9 grid with random obstacles in a count of :data:`PAPER_TO_COVER` (a scenario set,
    another size or another obstacle count).
    """
    env, training = settings.get("env") or {}, settings.get("training") or {}
    obstacles = env.get("obstacles")
    if "ep_rew_mean" not in training or env.get("width", 9) != 9 or env.get("height", 9) != 9 or env.get("scenarios"):
        return None
    if not isinstance(obstacles, int) or obstacles not in PAPER_TO_COVER:
        return None
    return paper_success_bounds(training["ep_rew_mean"], training["ep_len_mean"], obstacles, env.get("max_steps") or PAPER_MAX_STEPS)
