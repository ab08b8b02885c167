"""Sets of grid cells as Python integers, for searches that run fast in pure Python (the
classical planners, the reachable cells of a layout).

Cell ``(x, y)`` is bit ``y * width + x`` of a mask, so a set operation on cells is one integer
operation, and growing a set by one move (or by a 3x3 window) is a handful of shifts.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Iterator

import numpy as np

from covrl.rules.grid import MOVES


class BitGrid:
    """Geometry of a ``width`` x ``height`` grid with cell sets as bit masks.

    :param width: cells along x.
    :param height: cells along y.
    """

    def __init__(self, width: int, height: int) -> None:
        self.width, self.height = width, height
        self.size = width * height
        self.full = (1 << self.size) - 1
        west_column = sum(1 << (y * width) for y in range(height))
        east_column = west_column << (width - 1)
        # Masks that drop cells a shift east (resp. west) would wrap onto the next row.
        self.not_west_column = self.full & ~west_column
        self.not_east_column = self.full & ~east_column
        # 3x3 window (the cells one sensing step covers) of every cell.
        self.window: tuple[int, ...] = tuple(self.dilate8(1 << cell) for cell in range(self.size))
        # Cell each action leads to from each cell, in action order; None when it leaves the grid.
        self.neighbour: tuple[tuple[int | None, ...], ...] = tuple(
            tuple(self._step(cell, dx, dy) for dx, dy in MOVES) for cell in range(self.size)
        )

    def _step(self, cell: int, dx: int, dy: int) -> int | None:
        x, y = self.xy(cell)
        if 0 <= x + dx < self.width and 0 <= y + dy < self.height:
            return self.cell(x + dx, y + dy)
        return None

    def cell(self, x: int, y: int) -> int:
        """Bit index of cell ``(x, y)``."""
        return y * self.width + x

    def xy(self, cell: int) -> tuple[int, int]:
        """Cell ``(x, y)`` of bit index ``cell``."""
        return cell % self.width, cell // self.width

    def dilate4(self, mask: int) -> int:
        """``mask`` plus every cell one move (east, west, north, south) away from it."""
        return (
            mask
            | ((mask << 1) & self.not_west_column)
            | ((mask >> 1) & self.not_east_column)
            | ((mask << self.width) & self.full)
            | (mask >> self.width)
        )

    def dilate8(self, mask: int) -> int:
        """``mask`` plus its 8-neighbours: the union of the 3x3 windows of its cells."""
        mask |= ((mask << 1) & self.not_west_column) | ((mask >> 1) & self.not_east_column)
        return mask | ((mask << self.width) & self.full) | (mask >> self.width)

    @staticmethod
    def mask_of(cells: np.ndarray) -> int:
        """Bit mask of a boolean grid ``[y, x]`` (bit ``y * width + x``)."""
        flat = np.asarray(cells, dtype=bool).reshape(-1)
        return int.from_bytes(np.packbits(flat, bitorder="little").tobytes(), "little")

    def grid_of(self, mask: int) -> np.ndarray:
        """The boolean grid ``(height, width)``, indexed ``[y, x]``, of ``mask`` (the inverse of :meth:`mask_of`)."""
        packed = np.frombuffer(mask.to_bytes((self.size + 7) // 8, "little"), dtype=np.uint8)
        return np.unpackbits(packed, count=self.size, bitorder="little").astype(bool).reshape(self.height, self.width)

    @staticmethod
    def cells(mask: int) -> Iterator[int]:
        """Bit indices of the cells in ``mask``, lowest first."""
        while mask:
            low = mask & -mask
            yield low.bit_length() - 1
            mask ^= low


@lru_cache(maxsize=64)
def bit_grid(width: int, height: int) -> BitGrid:
    """The (shared, cached) :class:`BitGrid` of a ``width`` x ``height`` grid."""
    return BitGrid(width, height)
