"""The coverage world's shared rules, used by the simulator, the agents and the evaluation.

Plain Python and NumPy only (no physics engine, no transport, no learning library), so that
every side of the system reads the same definitions:

- :mod:`covrl.rules.grid`: grid sizes, the four moves and their action order;
- :mod:`covrl.rules.rays`: the eight ray directions and the ray that looks along each move;
- :mod:`covrl.rules.observation`: the layout of the ``paper`` observation and the ``egocentric`` window;
- :mod:`covrl.rules.scenarios`: layouts (:class:`~covrl.rules.scenarios.Scenario`), the paper's random
  generator, reachable and coverable cells, scenario files;
- :mod:`covrl.rules.bitgrid`: sets of cells as bit masks (Python integers), for fast searches in
  pure Python (reachable cells here, the classical planners in :mod:`covrl.agents`);
- :mod:`covrl.rules.floors`: floor-like layouts (rooms with doorways, shelf aisles);
- :mod:`covrl.rules.reward`: the paper's reward;
- :mod:`covrl.rules.episode`: the episode cap of a grid;
- :mod:`covrl.rules.bounds`: the lower bound on the steps of an episode;
- :mod:`covrl.rules.files`: atomic file output.
"""
