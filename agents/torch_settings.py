"""The process-wide torch settings of covrl's policies, in training and in evaluation: one
thread, no distribution checks.

- One thread: a 64-64 MLP is fastest on one thread, and the simulator process needs a core of
  its own (with torch's default, all cores, a 2-core machine trained about 4x slower, and
  ``covrl eval`` of the 256-256 ``local-planner`` on 32 layouts took 136 s against 58 s on one
  thread, with other work on the machine). Left alone when ``OMP_NUM_THREADS`` is set, so that
  a user's own choice wins.
- No argument checks in ``torch.distributions``: SB3 builds a ``Categorical`` for every policy
  pass, and checking its logits and each sampled action took 6-8% of a rollout step (py-spy)
  here. The checks only raise on invalid input; they draw no random numbers and change no value,
  so results are the same with or without them.
"""

from __future__ import annotations

import os

import torch


def configure_torch() -> None:
    """Set the settings above for this process (what ``covrl train``, ``covrl imitate``,
    ``covrl eval``, ``covrl results`` and the training benchmarks run with)."""
    if "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(1)
    torch.distributions.Distribution.set_default_validate_args(False)
