"""Layouts that look like floors: rooms joined by doorways, and aisles between rows of shelves.

The paper draws its obstacles uniformly over the grid (:func:`covrl.rules.scenarios.random_layout`);
real coverage (cleaning, inspection, warehouses, fields) meets walls and rows. Both generators here
return an ordinary :class:`~covrl.rules.scenarios.Scenario` (so files of them are read by every simulator
that reads scenario files) whose every free cell is coverable from the start, and take all their
randomness from the ``rng`` they are given: the same seed draws the same layouts.

- :func:`rooms_layout`: the grid is cut by one-cell walls, each with a doorway, into rooms no wider
  than ``room`` cells (recursive division: a wall across the longer side of a region, at a random
  place, then the same in both halves).
- :func:`aisles_layout`: rows of shelves one cell thick, ``pitch`` cells apart, across the grid
  (east-west or north-south at random), with a free aisle around them and ``cross_aisles`` gaps
  through every row.

:func:`training_floors` draws a varied mix of either kind for a learner (room sizes, shelf
pitches, cross aisles and furniture drawn per layout).

Both generators take the random generator ``rng`` (the only source of randomness), the grid's ``width`` and
``height`` in cells, ``furniture`` (that many more obstacle cells drawn uniformly among the free
ones) and ``max_tries`` (draws before giving up, with a ``ValueError`` that says what to change).
"""

from __future__ import annotations

import numpy as np

from covrl.rules.grid import MAX_SIZE, MIN_SIZE
from covrl.rules.scenarios import Scenario, has_free_neighbour, is_completable

LAYOUTS = ("rooms", "aisles")


def rooms_layout(
    rng: np.random.Generator, width: int, height: int, room: int = 6, door: int = 1, furniture: int = 0, max_tries: int = 10_000
) -> Scenario:
    """Draw a floor of rooms joined by doorways (``rng``, the grid size, ``furniture`` and
    ``max_tries``: see the module docstring).

    :param room: a region wider or taller than this many cells is cut by a wall (at least 3).
    :param door: doorway width in cells (at least 1).
    :raises ValueError: naming the parameter that makes no valid layout possible.
    """
    _check(width, height, room=(room, 3), door=(door, 1))

    def draw() -> np.ndarray:
        grid = np.zeros((height, width), dtype=bool)
        _divide(rng, grid, 0, 0, width, height, room, door)
        return grid

    return _finish(rng, draw, furniture, max_tries, f"{width}x{height} rooms of {room} cells")


def aisles_layout(
    rng: np.random.Generator, width: int, height: int, pitch: int = 3, cross_aisles: int = 1, furniture: int = 0, max_tries: int = 10_000
) -> Scenario:
    """Draw a floor of shelf rows with aisles between them (``rng``, the grid size, ``furniture``
    and ``max_tries``: see the module docstring).

    :param pitch: cells from one shelf row to the next (at least 2: a row and one aisle).
    :param cross_aisles: gaps through every row, at the same places in every row (at least 0).
    :raises ValueError: naming the parameter that makes no valid layout possible.
    """
    _check(width, height, pitch=(pitch, 2), cross_aisles=(cross_aisles, 0))

    def draw() -> np.ndarray:
        across = bool(rng.integers(2))  # rows run east-west (True) or north-south
        rows, length = (height, width) if across else (width, height)
        shelves = np.zeros((rows, length), dtype=bool)
        gaps = rng.choice(np.arange(2, length - 2), size=min(cross_aisles, length - 4), replace=False) if length > 4 else []
        if length >= 3:  # a shelf row leaves a free cell at both of its ends
            for row in range(1 + int(rng.integers(pitch)), rows - 1, pitch):
                shelves[row, 1 : length - 1] = True
                shelves[row, gaps] = False
        return shelves if across else shelves.T

    return _finish(rng, draw, furniture, max_tries, f"{width}x{height} aisles {pitch} cells apart")


def training_floors(rng: np.random.Generator, layout: str, size: int, count: int) -> list[Scenario]:
    """Draw ``count`` floors of kind ``layout`` on a ``size x size`` grid, each with its own options.

    Rooms: ``room`` 5-7 cells, 1-cell doors; aisles: ``pitch`` 3-4 cells, 1-2 cross aisles; both
    with 0 to ``size * size / 32`` furniture cells (the ``scenarios/`` floor sets use 6-cell rooms,
    pitch 3 or 4, and ``size * size / 32`` furniture on rooms: inside these ranges).

    :param layout: one of :data:`LAYOUTS`.
    :raises ValueError: an unknown ``layout``, a size outside the grid sizes, or ``count < 1``.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"unknown floor layout {layout!r}; choose one of {', '.join(LAYOUTS)}")
    _check(size, size, count=(count, 1))
    floors = []
    for _ in range(count):
        furniture = int(rng.integers(0, size * size // 32 + 1))
        if layout == "rooms":
            floors.append(rooms_layout(rng, size, size, room=int(rng.integers(5, 8)), furniture=furniture))
        else:
            floors.append(aisles_layout(rng, size, size, pitch=int(rng.integers(3, 5)),
                                        cross_aisles=int(rng.integers(1, 3)), furniture=furniture))  # fmt: skip
    return floors


def _check(width: int, height: int, **least: tuple[int, int]) -> None:
    """:raises ValueError: when a side is outside the grid sizes, or an option ``name=(value, lowest)`` below its lowest."""
    for name, value in (("width", width), ("height", height)):
        if not MIN_SIZE <= value <= MAX_SIZE:
            raise ValueError(f"{name} must be in {MIN_SIZE}..{MAX_SIZE}, got {value}")
    for name, (value, lowest) in least.items():
        if value < lowest:
            raise ValueError(f"{name} must be at least {lowest}, got {value}")


def _divide(rng: np.random.Generator, grid: np.ndarray, x0: int, y0: int, x1: int, y1: int, room: int, door: int) -> None:
    """Cut the region ``[x0, x1) x [y0, y1)`` of ``grid`` by walls until no side exceeds ``room``.

    A wall never ends in front of a doorway of the walls around the region (it would close it).
    """
    w, h = x1 - x0, y1 - y0
    if max(w, h) <= room or min(w, h) < 3:
        return
    vertical = w > h or (w == h and bool(rng.integers(2)))
    if vertical:  # a wall of column ``at`` from y0 to y1, two free cells at least on each side
        places = [at for at in range(x0 + 2, x1 - 2) if _closed(grid, y0 - 1, at) and _closed(grid, y1, at)]
    else:
        places = [at for at in range(y0 + 2, y1 - 2) if _closed(grid, at, x0 - 1) and _closed(grid, at, x1)]
    if not places:  # too narrow for a wall with two free cells on each side, or every place blocks a door
        return
    at = int(rng.choice(places))
    length = h if vertical else w
    opening = int(rng.integers(0, max(length - door, 0) + 1))
    if vertical:
        grid[y0:y1, at] = True
        grid[y0 + opening : y0 + opening + door, at] = False
        _divide(rng, grid, x0, y0, at, y1, room, door)
        _divide(rng, grid, at + 1, y0, x1, y1, room, door)
    else:
        grid[at, x0:x1] = True
        grid[at, x0 + opening : x0 + opening + door] = False
        _divide(rng, grid, x0, y0, x1, at, room, door)
        _divide(rng, grid, x0, at + 1, x1, y1, room, door)


def _closed(grid: np.ndarray, y: int, x: int) -> bool:
    """True when cell ``(x, y)`` is a wall or off the grid (not a doorway a new wall could close)."""
    return not (0 <= y < grid.shape[0] and 0 <= x < grid.shape[1]) or bool(grid[y, x])


def _finish(rng: np.random.Generator, draw, furniture: int, max_tries: int, what: str) -> Scenario:
    """Draw floors with ``draw()`` and add furniture and a start until the layout is completable."""
    if furniture < 0:
        raise ValueError(f"furniture must be at least 0, got {furniture}")
    for _ in range(max_tries):
        grid = draw()
        free = np.flatnonzero(~grid)
        if furniture > len(free) - 2:
            raise ValueError(f"furniture {furniture} leaves no room on a {what} floor ({len(free)} free cells)")
        grid.flat[rng.choice(free, size=furniture, replace=False)] = True
        free = np.flatnonzero(~grid)
        cell = int(rng.choice(free))
        start = (cell % grid.shape[1], cell // grid.shape[1])
        if has_free_neighbour(grid, start) and is_completable(grid, start):
            ys, xs = np.nonzero(grid)
            return Scenario(grid.shape[1], grid.shape[0], start, tuple((int(x), int(y)) for x, y in zip(xs, ys)))
    raise ValueError(f"no completable {what} with {furniture} furniture cells in {max_tries} draws; use less furniture")
