"""The grid's eight symmetries (rotations and reflections) as they act on ``local`` observations and moves.

An imitation learner can see every labelled state in all eight orientations for the price of one
teacher call (``covrl imitate --symmetries``), and a trained policy can score its moves in all
eight at once (:func:`symmetric_log_probs`, ``covrl eval --average-symmetries``): the average of
eight slightly different opinions of the same state, the same whichever way the map is turned.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from covrl.agents.local_window import COARSE, COARSE_PLANES, FINE, FINE_PLANES


def local_symmetries() -> tuple[np.ndarray, np.ndarray]:
    """The eight rotations and reflections of the grid, as they act on ``local`` observations and on moves.

    Both crops are square and centred on the robot, and every plane is defined the same way in
    every direction, so turning or mirroring the robot's map turns or mirrors its observation:
    ``obs[:, index[g]]`` is the observation of the map transformed by ``g``, in which the move
    ``a`` is the move ``action[g, a]`` of the original map (a label or mask row ``row`` becomes
    ``row[:, action[g]]``). ``g = 0`` is the identity.

    :return: ``(index, action)``: ``(8, LOCAL_SIZE)`` and ``(8, 4)`` int64 permutations.
    """
    fine = np.arange(len(FINE_PLANES) * FINE * FINE).reshape(len(FINE_PLANES), FINE, FINE)
    coarse = np.arange(len(COARSE_PLANES) * COARSE * COARSE).reshape(len(COARSE_PLANES), COARSE, COARSE) + fine.size
    indices, actions = [], []
    for mirror_x in (False, True):
        for mirror_y in (False, True):
            for transpose in (False, True):
                f, c, a = fine, coarse, np.arange(4)  # moves: 0 east, 1 west, 2 north, 3 south
                if mirror_x:  # planes are [y, x]: x reversed, east and west swapped
                    f, c, a = f[..., ::-1], c[..., ::-1], a[[1, 0, 2, 3]]
                if mirror_y:
                    f, c, a = f[..., ::-1, :], c[..., ::-1, :], a[[0, 1, 3, 2]]
                if transpose:  # x and y swapped: east becomes north, west south
                    f, c, a = f.swapaxes(-1, -2), c.swapaxes(-1, -2), a[[2, 3, 0, 1]]
                indices.append(np.concatenate([f.reshape(-1), c.reshape(-1)]))
                actions.append(a)
    return np.stack(indices), np.stack(actions)


def symmetric_log_probs(log_probs: Callable[[np.ndarray], np.ndarray], obs: np.ndarray) -> np.ndarray:
    """A policy's log-probabilities of the 4 moves, averaged over the eight symmetries of each observation.

    Each ``local`` observation is turned and mirrored the eight ways of :func:`local_symmetries`, the
    policy scores all of them in one batch, and each move's score is the mean of the scores the
    eight views gave to it (the move ``action[g, a]`` of the original is the move ``a`` of view
    ``g``). The result is equivariant whatever the network: the averaged scores of a turned map are
    the turned averaged scores of the original.

    :param log_probs: the policy's ``(k, 4)`` log-probabilities of a ``(k, LOCAL_SIZE)`` batch.
    :param obs: ``(n, LOCAL_SIZE)`` observations.
    :return: ``(n, 4)`` float64 mean log-probabilities (not normalised).
    """
    index, action = _SYMMETRIES
    obs = np.asarray(obs)
    n = len(obs)
    scores = np.asarray(log_probs(np.concatenate([obs[:, index[g]] for g in range(len(index))])), dtype=np.float64)
    averaged = np.zeros((n, 4))
    for g in range(len(index)):
        averaged[:, action[g]] += scores[g * n : (g + 1) * n]
    return averaged / len(index)


_SYMMETRIES = local_symmetries()
