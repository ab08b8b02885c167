"""Feature extractors for the ``egocentric`` observation, chosen by name in the hyperparameters.

``policy_kwargs: {features_extractor_class: frontier_distance}`` in a ``--config`` file puts
one in front of SB3's MLP (:func:`covrl.trainer.hyperparams.model_kwargs` turns the name into the
class, so the run's settings stay plain JSON).

:class:`FrontierDistance` is a planning layer with no weights, in the spirit of value iteration
networks (Tamar et al., 2016): it computes, on the robot's own map, how many moves every cell
is from the nearest cell whose 3x3 window still holds uncovered cells, by a breadth-first
search written as repeated min-plus steps over the window. An MLP has a hard time learning such
a search from pixels; given the distance field it only has to learn when to follow it.
"""

from __future__ import annotations

import gymnasium as gym
import torch
import torch.nn.functional as F
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

# Distances are capped here (and scaled by it): longer than any shortest path on a 9 x 9 grid.
_MAX_DISTANCE = 48


class FrontierDistance(BaseFeaturesExtractor):
    """The egocentric planes, plus the distance field to the frontier and the frontier itself.

    Input: the ``egocentric`` observation, ``3 * rows * cols`` values (covered cells, seen
    obstacles, outside the grid; the robot at the centre). Output: those three planes and two
    more, flattened: the moves from each cell to the nearest *useful* cell (a cell not known to
    hold an obstacle whose window holds an uncovered one), divided by 48 and 1 where none can be
    reached; and the useful cells. Cells not known to hold an obstacle count as free, as the
    robot's planners assume.

    :param observation_space: the ``egocentric`` Box.
    :param width: grid width in cells (default: the grid is square, read off the Box's size).
    :param height: grid height in cells (with ``width``).
    """

    def __init__(self, observation_space: gym.spaces.Box, width: int | None = None, height: int | None = None) -> None:
        size = int(observation_space.shape[0])
        rows, cols = _window_shape(size) if width is None or height is None else (2 * height - 1, 2 * width - 1)
        if 3 * rows * cols != size:
            raise ValueError(f"an egocentric observation of a {width}x{height} grid has {3 * rows * cols} values, not {size}")
        super().__init__(observation_space, features_dim=5 * rows * cols)
        self.rows, self.cols = rows, cols

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        """Features ``(batch, 5 * rows * cols)``."""
        planes = observations.reshape(-1, 3, self.rows, self.cols)
        covered, obstacles, outside = planes[:, 0], planes[:, 1], planes[:, 2]
        passable = (1 - outside) * (1 - obstacles)
        uncovered = passable * (1 - covered)
        useful = (F.max_pool2d(uncovered[:, None], 3, stride=1, padding=1)[:, 0] > 0.5).to(planes.dtype) * passable
        blocked = passable < 0.5
        far = float(_MAX_DISTANCE)
        distance = torch.where(useful > 0.5, torch.zeros_like(useful), torch.full_like(useful, far))
        for _ in range(_MAX_DISTANCE):
            padded = F.pad(distance, (1, 1, 1, 1), value=far)
            step = torch.minimum(
                torch.minimum(padded[:, :-2, 1:-1], padded[:, 2:, 1:-1]),
                torch.minimum(padded[:, 1:-1, :-2], padded[:, 1:-1, 2:]),
            )
            relaxed = torch.minimum(distance, step + 1).masked_fill(blocked, far)
            if torch.equal(relaxed, distance):  # every distance is final (the search has spread)
                break
            distance = relaxed
        distance = distance.clamp(max=far) / far
        return torch.cat([planes, distance[:, None], useful[:, None]], dim=1).flatten(1)


def _window_shape(size: int) -> tuple[int, int]:
    """``(rows, cols)`` of the egocentric window with ``size = 3 * rows * cols``, for square grids."""
    side = round((size / 3) ** 0.5)
    if 3 * side * side != size:
        raise ValueError(
            f"{size} values are not the egocentric observation of a square grid; give "
            "features_extractor_kwargs: {width: W, height: H}"
        )
    return side, side


FEATURES_EXTRACTORS: dict[str, type[BaseFeaturesExtractor]] = {"frontier_distance": FrontierDistance}
