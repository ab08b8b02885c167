"""The agents: what chooses the robot's moves, the learned policies and the classical planners alike.

Every agent sees only what the protocol gives (the paper's observation and the ``info`` position)
and keeps the rest itself. Modules (one job each):

- :mod:`covrl.agents.batch`: the agents ``covrl eval`` drives over a batch of environments (random,
  the ``frontier`` and ``rollout`` planners, trained policies) and their registry;
- :mod:`covrl.agents.planners`, :mod:`covrl.agents.robot_map`: the classical planners and the
  robot's own map (cell sets as bit masks, :mod:`covrl.rules.bitgrid`);
- :mod:`covrl.agents.planner_pool`: the ``rollout`` planner's best moves for many robot maps, in
  worker processes (the labels of ``covrl imitate``);
- :mod:`covrl.agents.memory`: the robot's memory built from the paper's observation, and the
  observations computed from it (:mod:`covrl.agents.local_window`: the ``local`` one);
- :mod:`covrl.agents.checkpoints`: saving and loading trained policies with their settings;
- :mod:`covrl.agents.spaces`: the protocol's Space maps as gymnasium spaces.

Agents reach a simulator only through :mod:`covrl.protocol`; the shared rules are :mod:`covrl.rules`.
"""
