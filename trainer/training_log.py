"""Where ``covrl train`` writes SB3's statistics: TensorBoard and a log file, not the terminal.

SB3 prints its table of statistics after every rollout (49 tables in a 100k-step run of the
paper's PPO). ``covrl train`` shows progress with its own few figures instead
(:class:`covrl.trainer.callbacks.ProgressCallback`) and sends the tables to ``<run>/tb/`` (TensorBoard)
and ``<run>/train.log`` (the same tables as text); ``verbose=2`` prints them too.
"""

from __future__ import annotations

import sys
from pathlib import Path

from stable_baselines3.common.logger import HumanOutputFormat, Logger, TensorBoardOutputFormat

LOG_FILE = "train.log"


def training_logger(run_dir: str | Path, verbose: int = 1) -> Logger:
    """
    The SB3 logger of a run.

    :param run_dir: the run directory: TensorBoard files go to ``tb/``, the tables to ``train.log``.
    :param verbose: 2 also prints the tables on stdout (SB3's own output); 0 and 1 do not.
    :return: a logger to pass to ``model.set_logger``.
    """
    run_dir = Path(run_dir)
    (run_dir / "tb").mkdir(parents=True, exist_ok=True)
    tables = HumanOutputFormat(open(run_dir / LOG_FILE, "a"))  # a resumed run goes on in the same file
    tables.own_file = True  # closed with the logger
    formats = [TensorBoardOutputFormat(str(run_dir / "tb")), tables]
    if verbose >= 2:
        formats.append(HumanOutputFormat(sys.stdout))
    return Logger(str(run_dir / "tb"), formats)


def quiet_logger() -> Logger:
    """
    An SB3 logger that writes nothing, for runs that keep no statistics (benchmarks, studies).

    Without one, SB3's ``learn`` makes a logger of its own, and with it an empty ``SB3-<time>``
    folder in the system's temporary directory on every call.

    :return: a logger to pass to ``model.set_logger``.
    """
    return Logger(folder=None, output_formats=[])
