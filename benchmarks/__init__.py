"""Benchmarks of covrl: the simulator core, the Zenoh channel and PPO training (``covrl bench``).

Each suite returns plain dicts (JSON-ready); :mod:`covrl.benchmarks.report` renders them as the
tables of ``BENCHMARKS.md``. Benchmarks measure, they never assert: the targets are printed
beside the numbers.
"""
