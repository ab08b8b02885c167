"""The robot's memory on the agent's side is the simulator's, step by step.

covrl's simulator still offers the ``egocentric`` preset and the ``action_mask`` infos; the
trainer computes both itself from the ``paper`` observation (:mod:`covrl.agents.memory`). These tests
step covrl's simulator twice on the same layouts, once on each side, and require identical
planes and masks at every step, on many random layouts (0..10 obstacles), across autoresets,
for both coverage rules, on grids that are not square; in this process (many layouts, fast),
over Zenoh through the VecEnv wrapper and the gymnasium wrapper (the code paths of training).
"""

from __future__ import annotations

import numpy as np
import pytest

from covrl.rules.bitgrid import bit_grid
from covrl.agents.memory import RobotMemory
from covrl.agents.planners import FrontierPlanner
from covrl.agents.robot_map import RobotMap
from covrl.rules.observation import egocentric_memory
from covrl.rules.scenarios import random_layout
from covrl.sim_server.in_process import InProcessClient, InProcessSession
from covrl.trainer import RemoteCoverageEnv, RemoteVecEnv
from covrl.trainer.memory import RobotMemoryEnv, simulator_settings
from covrl.trainer.vec_env import RobotMemoryVecEnv


def _actions(rng: np.random.Generator, masks: np.ndarray, blind: float) -> np.ndarray:
    """A random safe move; with probability ``blind`` any move (collisions end episodes early)."""
    return np.array([
        int(rng.integers(4)) if rng.random() < blind or not row.any() else int(rng.choice(np.flatnonzero(row)))
        for row in masks
    ])  # fmt: skip


def _mixed_actions(rng: np.random.Generator, memory: RobotMemory, planner: FrontierPlanner) -> np.ndarray:
    """Every way an episode ends: in half the environments mostly the frontier planner's move on the
    memory's map (episodes that complete), in a quarter random safe moves (truncated episodes), in
    the last quarter any move now and then (collisions)."""
    n = memory.num_envs
    style = np.arange(n) % 4
    actions = _actions(rng, memory.action_mask(), blind=0.0)
    blind = (style == 3) & (rng.random(n) < 0.3)
    actions[blind] = rng.integers(4, size=int(blind.sum()))
    for i in np.flatnonzero((style < 2) & (rng.random(n) < 0.85)):
        robot = RobotMap.from_memory(planner.grid, memory.position[i], memory.covered_grid[i], memory.seen_obstacles[i])
        actions[i] = planner.act(robot)
    return actions


@pytest.mark.parametrize(
    "width, height, initial_coverage",
    [(9, 9, "start"), (9, 9, "window"), (7, 5, "start"), (4, 8, "window")],
)
def test_the_memory_builds_the_simulators_egocentric_planes_and_masks_at_every_step(width, height, initial_coverage):
    n, steps = 16, 200
    settings = dict(num_envs=n, width=width, height=height, obstacles=[0, 10], seed=7, autoreset=True,
                    initial_coverage=initial_coverage, max_steps=50)  # fmt: skip
    paper = InProcessSession(observation="paper", **settings)
    egocentric = InProcessSession(observation="egocentric", **settings)
    p, e = paper.reset(seed=7), egocentric.reset(seed=7)
    memory = RobotMemory(n, width, height, initial_coverage)
    memory.reset(p["obs"])
    assert np.array_equal(memory.egocentric(), e["obs"])
    rng = np.random.default_rng(width * height)
    planner = FrontierPlanner(bit_grid(width, height))
    ended = collisions = truncations = 0
    for t in range(steps):
        masks = memory.action_mask()
        assert np.array_equal(masks, e["info"]["action_mask"]), t
        assert np.array_equal(masks, p["info"]["action_mask"]), t
        actions = _mixed_actions(rng, memory, planner)
        p, e = paper.step(actions), egocentric.step(actions)
        last = np.array(p["obs"])  # the observation after the step, before any autoreset
        collided = np.array(p["info"]["collided"])
        if p["final"] is not None:
            last[p["final"]["index"]] = p["final"]["obs"]
            collided[p["final"]["index"]] = p["final"]["info"]["collided"]
        assert np.array_equal(memory.step(actions, last), collided), t
        if p["final"] is not None:
            done = p["final"]["index"]
            assert np.array_equal(memory.egocentric(done), e["final"]["obs"]), t  # the terminal observation
            assert np.array_equal(memory.covered_count(done), p["final"]["info"]["covered"]), t
            ended += len(done)
            collisions += int(p["final"]["info"]["collided"].sum())
            truncations += int(p["truncated"].sum())
            memory.reset(np.asarray(p["obs"])[p["reset"]["index"]], p["reset"]["index"])
        assert np.array_equal(memory.egocentric(), e["obs"]), t
        assert np.array_equal(memory.covered_count(), p["info"]["covered"]), t
    # Many layouts, every way an episode ends.
    successes = ended - collisions - truncations
    assert ended >= 60 and collisions >= 5 and truncations >= 5 and successes >= 30, (ended, collisions, truncations)


def test_the_memory_is_the_map_the_planners_build_and_read():
    # The planners' own map (RobotMap, built from positions and rays) and the one they read out of
    # the egocentric planes (egocentric_memory, used by covrl imitate's teacher) agree with the memory.
    width, height, n = 7, 6, 4
    session = InProcessSession(num_envs=n, width=width, height=height, obstacles=8, seed=2, autoreset=False)
    obs = session.reset(seed=2)["obs"]
    memory, grid = RobotMemory(n, width, height), bit_grid(width, height)
    memory.reset(obs)
    robots = [RobotMap(grid, memory.position[i], memory.rays[i]) for i in range(n)]
    rng = np.random.default_rng(0)
    for _ in range(15):
        actions = np.array([rng.choice(robot.safe_moves()) for robot in robots])
        obs = session.step(actions)["obs"]
        memory.step(actions, obs)
        position, covered, obstacles = egocentric_memory(memory.egocentric(), width, height)
        for i, robot in enumerate(robots):
            robot.moved(memory.position[i], memory.rays[i])
            read = RobotMap.from_memory(grid, position[i], covered[i], obstacles[i])
            assert (read.position, read.covered, read.obstacles) == (robot.position, robot.covered, robot.obstacles)


def test_a_collision_and_a_move_off_the_grid_both_stay_but_only_the_collision_covers_nothing():
    # The robot in the south-west corner, an obstacle north of it; only the start is covered at reset.
    boxed = {"width": 5, "height": 4, "start": [0, 0], "obstacles": [[0, 1]]}
    for action, collides in ((1, False), (3, False), (2, True)):  # west and south: off the grid; north: the obstacle
        session = InProcessSession(scenarios=[boxed], autoreset=False)
        memory = RobotMemory(1, 5, 4)
        memory.reset(session.reset()["obs"])
        assert memory.action_mask().tolist() == [[True, True, False, True]]
        reply = session.step(np.array([action]))
        assert memory.step([action], reply["obs"]).tolist() == [collides]
        assert memory.covered_count().tolist() == reply["info"]["covered"].tolist() == [1 if collides else 3]
        assert memory.seen_obstacles[0, 1, 0] and memory.seen_obstacles.sum() == 1


def test_move_outcomes_say_where_each_safe_move_lands_and_how_many_cells_are_covered_then():
    # Random safe moves (off the grid included) on random layouts whose obstacles the test knows:
    # the landing cell is always the robot's next cell, and the count is the simulator's but for
    # the obstacles of the landing's window that no ray had met before the move (counted as free).
    width, height, n = 12, 10, 8
    rng = np.random.default_rng(3)
    layouts = [random_layout(rng, width, height, 12, completable=True) for _ in range(n)]
    truth = np.zeros((n, height + 2, width + 2), dtype=bool)  # padded by one cell, as the windows are
    for i, layout in enumerate(layouts):
        for x, y in layout.obstacles:
            truth[i, y + 1, x + 1] = True
    session = InProcessSession(scenarios=[s.to_dict() for s in layouts], num_envs=n, autoreset=False, max_steps=100)
    memory = RobotMemory(n, width, height)
    memory.reset(session.reset()["obs"])
    k, hidden_seen = np.arange(n), 0
    for _ in range(30):
        landing, counts = memory.move_outcomes()
        actions = _actions(rng, memory.action_mask(), blind=0.0)
        unseen = truth.copy()
        unseen[:, 1:-1, 1:-1] &= ~memory.seen_obstacles
        x, y = landing[k, actions, 0], landing[k, actions, 1]
        hidden = np.array([unseen[i, y[i]:y[i] + 3, x[i]:x[i] + 3].sum() for i in range(n)])
        reply = session.step(actions)
        assert not memory.step(actions, reply["obs"]).any()
        assert (memory.position == landing[k, actions]).all()
        assert (counts[k, actions] - hidden == reply["info"]["covered"]).all()
        hidden_seen += int(hidden.sum())
    assert hidden_seen > 0  # the case of an obstacle met only on arrival did occur


def test_simulator_settings_ask_for_the_paper_observation_where_the_memory_builds_it():
    assert simulator_settings({"observation": "egocentric", "width": 7})["observation"] == "paper"
    assert simulator_settings({"observation": "paper"})["observation"] == "paper"
    assert simulator_settings({"observation": "lidar"})["observation"] == "lidar"  # a simulator's own preset


def test_the_memory_refuses_observations_that_are_not_the_papers():
    memory = RobotMemory(2, 9, 9)
    with pytest.raises(ValueError, match="2 paper observations of 11 values"):
        memory.reset(np.zeros((2, 867), np.float32))
    bad = np.zeros((2, 11), np.float32)
    bad[1, 0] = 1.5
    with pytest.raises(ValueError, match="off the 9x9 grid"):
        memory.reset(bad)
    env = RemoteVecEnv(2, client=InProcessClient(), observation="egocentric", obstacles=0)
    with pytest.raises(ValueError, match="not the paper observation"):
        RobotMemoryVecEnv(env)
    env.close()


def _compare_vec_envs(agent_side: RobotMemoryVecEnv, simulator_side: RemoteVecEnv, steps: int, seed: int) -> int:
    """Step both VecEnvs with the same actions; every observation, terminal observation, reward and mask equal."""
    a, b = agent_side.reset(), simulator_side.reset()
    assert a.shape == b.shape and np.array_equal(a, b)
    rng, ended = np.random.default_rng(seed), 0
    for t in range(steps):
        masks = agent_side.action_masks()
        assert np.array_equal(masks, simulator_side.action_masks()), t
        assert np.array_equal(np.stack(agent_side.env_method("action_masks")), masks)
        actions = _actions(rng, masks, blind=0.05)
        a, reward_a, done_a, infos_a = agent_side.step(actions)
        b, reward_b, done_b, infos_b = simulator_side.step(actions)
        assert np.array_equal(a, b) and np.array_equal(reward_a, reward_b) and np.array_equal(done_a, done_b), t
        for info_a, info_b in zip(infos_a, infos_b):
            assert ("terminal_observation" in info_a) == ("terminal_observation" in info_b)
            if "terminal_observation" in info_b:
                ended += 1
                assert np.array_equal(info_a["terminal_observation"], info_b["terminal_observation"]), t
                assert info_a["scenario"] == info_b["scenario"] and info_a["is_success"] == info_b["is_success"]
            else:
                assert np.array_equal(info_a["action_mask"], info_b["action_mask"]), t
    return ended


def test_the_vec_env_wrapper_gives_what_the_simulators_egocentric_sessions_give_in_this_process():
    settings = dict(obstacles=[0, 10], seed=11, max_steps=40, width=8, height=7, initial_coverage="window")
    agent_side = RobotMemoryVecEnv(RemoteVecEnv(16, client=InProcessClient(), observation="paper", **settings))
    simulator_side = RemoteVecEnv(16, client=InProcessClient(), observation="egocentric", **settings)
    assert agent_side.observation_space == simulator_side.observation_space
    assert agent_side.has_attr("action_masks")
    assert _compare_vec_envs(agent_side, simulator_side, 250, seed=1) >= 100
    assert agent_side.scenarios == simulator_side.scenarios  # attributes of the wrapped VecEnv show through
    agent_side.close()
    simulator_side.close()


def test_on_the_paper_observation_the_vec_env_wrapper_adds_only_the_masks():
    settings = dict(obstacles=[0, 10], seed=4, max_steps=30)
    wrapped = RobotMemoryVecEnv(RemoteVecEnv(8, client=InProcessClient(), observation="paper", **settings), "paper")
    plain = RemoteVecEnv(8, client=InProcessClient(), observation="paper", **settings)
    assert wrapped.observation_space == plain.observation_space
    assert _compare_vec_envs(wrapped, plain, 100, seed=5) >= 10
    wrapped.close()
    plain.close()


def test_over_zenoh_the_wrappers_match_the_simulators_egocentric_preset_step_by_step(sim_server):
    endpoint, sim_id = sim_server
    settings = dict(connect=endpoint, sim_id=sim_id, obstacles=[0, 10], seed=5, max_steps=30)
    agent_side = RobotMemoryVecEnv(RemoteVecEnv(8, observation="paper", **settings))
    simulator_side = RemoteVecEnv(8, observation="egocentric", **settings)
    try:
        assert _compare_vec_envs(agent_side, simulator_side, 120, seed=2) >= 20  # autoresets included
    finally:
        agent_side.close()
        simulator_side.close()

    # One environment, the gymnasium wrapper (autoreset off: gymnasium's reset after each episode).
    with RemoteCoverageEnv(observation="paper", **settings) as paper, RemoteCoverageEnv(observation="egocentric", **settings) as ego:
        single = RobotMemoryEnv(paper)
        assert single.observation_space == ego.observation_space
        rng = np.random.default_rng(3)
        a, info_a = single.reset(seed=5)
        b, info_b = ego.reset(seed=5)
        episodes = 0
        for t in range(150):
            assert np.array_equal(a, b) and np.array_equal(single.action_masks(), ego.action_masks()), t
            assert np.array_equal(info_a["action_mask"], single.action_masks())
            action = int(_actions(rng, single.action_masks()[None], blind=0.05)[0])
            a, reward_a, term_a, trunc_a, info_a = single.step(action)
            b, reward_b, term_b, trunc_b, info_b = ego.step(action)
            assert (reward_a, term_a, trunc_a) == (reward_b, term_b, trunc_b), t
            if term_a or trunc_a:
                assert np.array_equal(a, b), t  # the last observation of the episode
                episodes += 1
                (a, info_a), (b, info_b) = single.reset(), ego.reset()
        assert episodes >= 3
