"""The two ways a training run ends early: bad arguments, and a stop that saved a checkpoint."""

from __future__ import annotations

from pathlib import Path


class UsageError(ValueError):
    """The arguments of a training run are invalid or contradict the checkpoint being resumed."""


class TrainingStopped(Exception):
    """
    Training stopped before the requested number of steps; a checkpoint was saved first.

    :param reason: ``"interrupted"`` (Ctrl-C), ``"lost"`` (the simulator died or stopped answering)
        or ``"error"`` (the simulator refused a request).
    :param message: one line for the user, ending with the resume command.
    :param checkpoint: the checkpoint saved.
    :param resume_command: the exact ``covrl train`` command that continues the run.
    """

    def __init__(self, reason: str, message: str, checkpoint: Path, resume_command: str) -> None:
        super().__init__(message)
        self.reason = reason
        self.checkpoint = checkpoint
        self.resume_command = resume_command
