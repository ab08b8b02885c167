"""The paper's published numbers (its Tables 3 to 7), and the covrl model that answers each row.

Garrido-Castañeda, Vasquez, Antonio-Cruz, "Coverage Path Planning Using Actor-Critic Deep
Reinforcement Learning", Sensors 25(5):1592, 2025. Tables 3 and 5 are training indicators (mean
reward and mean episode length at a saved step count), Tables 4, 6 and 7 evaluations of the
saved models on fixed layouts (success %, mean steps, coverage %, redundancy %, best episode).

A covrl reproduction of a row is the model ``models/<model_name>.zip``
(:func:`model_name`): the same algorithm, the paper's observation, reward and hyperparameters,
trained for the same number of steps in the same setting.
"""

from __future__ import annotations

from dataclasses import dataclass


def steps_label(steps: int) -> str:
    """
    :return: ``steps`` written short: ``100000`` -> ``"100k"``, ``40000000`` -> ``"40M"``.
    """
    for unit, size in (("M", 1_000_000), ("k", 1_000)):
        if steps >= size and steps % size == 0:
            return f"{steps // size}{unit}"
    return str(steps)


@dataclass(frozen=True)
class PaperRow:
    """One row of one of the paper's tables.

    :param table: the table's number (3 to 7).
    :param algo: ``"ppo"``, ``"a2c"``, or ``None`` for the random-action baseline.
    :param obstacles: obstacles per layout in that experiment (0, 5; 10 for Exp 2b's layouts).
    :param steps: training steps of the model (``None`` for the baseline).
    :param numbers: Tables 3/5: (mean reward, mean length); Tables 4, 6, 7: (success %, mean
        steps, coverage %, redundancy %, best episode), ``None`` where the paper prints "-".
    :param trained_obstacles: the setting the model was trained in (Exp 2b evaluates the Exp 2
        model, trained with 5 obstacles, on 10).
    """

    table: int
    algo: str | None
    obstacles: int
    steps: int | None
    numbers: tuple[float | None, ...]
    trained_obstacles: int | None = None

    @property
    def label(self) -> str:
        """The row's name as the paper prints it, e.g. ``"PPO 10M"`` or ``"random actions"``."""
        if self.algo is None:
            return "random actions"
        return f"{self.algo.upper()} {steps_label(self.steps or 0)}"


def model_name(algo: str, trained_obstacles: int, steps: int) -> str:
    """The shipped model that reproduces a row: ``paper-ppo-500k`` (Exp 1), ``paper-ppo-5obs-10M`` (Exp 2)."""
    setting = "" if trained_obstacles == 0 else f"{trained_obstacles}obs-"
    return f"paper-{algo}-{setting}{steps_label(steps)}"


def row_model(row: PaperRow) -> str | None:
    """The name of the covrl model that answers ``row`` (``None`` for the random baseline)."""
    if row.algo is None or row.steps is None:
        return None
    trained = row.obstacles if row.trained_obstacles is None else row.trained_obstacles
    return model_name(row.algo, trained, row.steps)


_K, _M = 1_000, 1_000_000

# Tables 3 and 5: training indicators (mean reward, mean episode length).
TRAINING_ROWS: tuple[PaperRow, ...] = (
    PaperRow(3, "a2c", 0, 100 * _K, (-8.47, 159.78)),
    PaperRow(3, "a2c", 0, 300 * _K, (-7.83, 156.02)),
    PaperRow(3, "a2c", 0, 500 * _K, (-7.31, 149.37)),
    PaperRow(3, "ppo", 0, 100 * _K, (5.24, 96.30)),
    PaperRow(3, "ppo", 0, 300 * _K, (10.06, 70.22)),
    PaperRow(3, "ppo", 0, 500 * _K, (10.37, 67.49)),
    PaperRow(5, "a2c", 5, 10 * _M, (-13.55, 189.71)),
    PaperRow(5, "a2c", 5, 20 * _M, (-17.48, 181.17)),
    PaperRow(5, "a2c", 5, 40 * _M, (-2.02, 115.75)),
    PaperRow(5, "ppo", 5, 10 * _M, (-5.08, 134.56)),
    PaperRow(5, "ppo", 5, 20 * _M, (-7.90, 128.64)),
    PaperRow(5, "ppo", 5, 40 * _M, (0.87, 99.03)),
)

# Tables 4, 6 and 7: evaluations (success %, mean steps, coverage %, redundancy %, best).
EVALUATION_ROWS: tuple[PaperRow, ...] = (
    PaperRow(4, None, 0, None, (57, 407.99, 82.48, 1119.25, 155)),
    PaperRow(4, "a2c", 0, 100 * _K, (98, 188.31, 93.82, 370.77, 40)),
    PaperRow(4, "a2c", 0, 300 * _K, (99, 168.48, 97.53, 311.30, 36)),
    PaperRow(4, "a2c", 0, 500 * _K, (99, 157.84, 98.77, 284.97, 40)),
    PaperRow(4, "ppo", 0, 100 * _K, (100, 124.57, 100, 201.40, 36)),
    PaperRow(4, "ppo", 0, 300 * _K, (100, 85.05, 100, 104.65, 34)),
    PaperRow(4, "ppo", 0, 500 * _K, (100, 62.84, 100, 46.13, 28)),
    PaperRow(6, None, 5, None, (0, 500, None, None, None)),
    PaperRow(6, "a2c", 5, 10 * _M, (76, 330.39, 95.33, 334.72, 89)),
    PaperRow(6, "a2c", 5, 20 * _M, (78, 448.30, 95.81, 489.47, 75)),
    PaperRow(6, "a2c", 5, 40 * _M, (97, 162.55, 99.37, 113.88, 48)),
    PaperRow(6, "ppo", 5, 10 * _M, (95, 198.14, 99.26, 160.71, 47)),
    PaperRow(6, "ppo", 5, 20 * _M, (97, 167.66, 99.96, 120.60, 44)),
    PaperRow(6, "ppo", 5, 40 * _M, (99, 104.78, 99.99, 37.86, 39)),
    PaperRow(7, "ppo", 10, 40 * _M, (91.6, 234.63, 98.85, 169.68, 49), trained_obstacles=5),
)

# Where each evaluation table's layouts are (the repository's scenario sets) and its title.
TABLE_SETS: dict[int, tuple[str, str]] = {
    4: ("open-100.jsonl", "Table 4: Exp 1, open 9 x 9 grid, 100 layouts"),
    6: ("obstacles5-100.jsonl", "Table 6: Exp 2, 5 obstacles, 100 layouts"),
    7: ("obstacles10-500.jsonl", "Table 7: Exp 2b, 10 obstacles, 500 layouts"),
}
TRAINING_TITLES: dict[int, str] = {
    3: "Table 3: training, Exp 1 (open grid)",
    5: "Table 5: training, Exp 2 (5 obstacles)",
}
