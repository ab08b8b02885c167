"""The grid and the robot's moves.

Coordinates are ``(x, y)`` with x growing east, y growing north and ``(0, 0)`` the south-west
cell; grids are NumPy arrays indexed ``[y, x]``.
"""

from __future__ import annotations

#: Smallest and largest grid side, in cells.
MIN_SIZE = 2
MAX_SIZE = 64

#: The four moves (east, west, north, south) as (dx, dy): the action order of the protocol.
MOVES = ((1, 0), (-1, 0), (0, 1), (0, -1))
