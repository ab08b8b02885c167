"""The paper's rules on hand-built layouts: rays, coverage, every reward term, episode ends."""

from __future__ import annotations

import numpy as np
import pytest

from covrl.protocol.errors import ProtocolError
from covrl.rules.episode import episode_cap
from covrl.rules.rays import RAY_NAMES
from covrl.sim_server.settings import WorldSettings
from covrl.sim_server.world import CoverageWorld

EAST, WEST, NORTH, SOUTH = 0, 1, 2, 3


def make_world(start, obstacles=(), width=9, height=9, **settings) -> CoverageWorld:
    """A one-environment world on one explicit layout, already reset."""
    scenario = {"width": width, "height": height, "start": list(start), "obstacles": [list(o) for o in obstacles]}
    world = CoverageWorld(WorldSettings.from_dict({"scenarios": [scenario], **settings}))
    world.reset()
    return world


def step(world: CoverageWorld, action: int) -> dict:
    return world.step(np.array([action] * world.num_envs))


@pytest.mark.parametrize("ray, offset", list(enumerate([(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)])))
def test_each_ray_reads_only_its_own_neighbour(ray, offset):
    world = make_world(start=(4, 4), obstacles=[(4 + offset[0], 4 + offset[1])])
    expected = np.zeros(8, dtype=np.int8)
    expected[ray] = 1
    assert world.sensors[0].tolist() == expected.tolist(), RAY_NAMES[ray]


def test_rays_do_not_reach_two_cells_away_and_read_zero_past_the_edge():
    world = make_world(start=(0, 0), obstacles=[(2, 0), (0, 2), (2, 2)])
    assert world.sensors[0].tolist() == [0] * 8


def test_paper_observation_is_scaled_position_rays_and_coverage():
    world = make_world(start=(8, 0), obstacles=[(7, 1)])
    obs = world.reset()["obs"][0]
    assert obs.dtype == np.float32 and obs.shape == (11,)
    assert obs[0] == 1.0 and obs[1] == 0.0
    assert obs[2:10].tolist() == [0, 0, 0, 1, 0, 0, 0, 0]  # NW of (8, 0) is (7, 1)
    assert obs[10] == pytest.approx(1 / 81)


def test_start_covers_only_the_start_cell_then_steps_cover_the_window():
    world = make_world(start=(4, 4))
    assert world.covered[0] == 1
    out = step(world, EAST)
    assert out["info"]["covered"][0] == 9  # 3x3 window around (5, 4)
    assert out["reward"][0] == pytest.approx(-0.1 + 0.1 * 8 + 0.01)
    out = step(world, EAST)
    assert out["info"]["covered"][0] == 12
    assert out["reward"][0] == pytest.approx(-0.1 + 0.1 * 3 + 0.01)


def test_window_initial_coverage_covers_the_start_window():
    world = make_world(start=(0, 0), obstacles=[(1, 1)], initial_coverage="window")
    assert world.covered[0] == 3  # (0,0), (1,0), (0,1); the obstacle never counts


def test_obstacle_cells_never_count_as_covered():
    world = make_world(start=(4, 4), obstacles=[(6, 5), (6, 3)])
    out = step(world, EAST)
    assert out["info"]["covered"][0] == 7


def test_wall_bump_stays_in_place_without_collision():
    world = make_world(start=(0, 4))
    out = step(world, WEST)
    assert out["info"]["position"][0].tolist() == [0, 4]
    assert not out["info"]["collided"][0] and not out["terminated"][0]
    assert out["reward"][0] == pytest.approx(-0.1 + 0.1 * 5 + 0.01)  # the first step senses the window
    out = step(world, WEST)
    assert out["reward"][0] == pytest.approx(-0.1 + 0.01)  # nothing new: r_step + r_mov only


def test_collision_terminates_with_minus_ten_and_the_robot_stays():
    world = make_world(start=(4, 4), obstacles=[(5, 4)], autoreset=False)
    out = step(world, EAST)
    assert out["terminated"][0] and not out["truncated"][0]
    assert out["reward"][0] == pytest.approx(-0.1 - 10.0)
    assert out["info"]["collided"][0]
    assert out["info"]["position"][0].tolist() == [4, 4]
    assert out["final"]["info"]["success"].tolist() == [False]
    with pytest.raises(ProtocolError) as err:
        step(world, WEST)
    assert err.value.code == "needs_reset"


def test_completion_pays_the_bonus_and_terminates():
    # 3x3 grid: one move into the centre covers everything.
    world = make_world(start=(0, 1), width=3, height=3, autoreset=False)
    out = step(world, EAST)
    assert out["terminated"][0]
    assert out["info"]["covered"][0] == 9 == world.coverable[0]
    assert out["reward"][0] == pytest.approx(-0.1 + 0.1 * 8 + 0.01 + 10.0)
    final = out["final"]["info"]
    assert final["success"].tolist() == [True] and final["length"].tolist() == [1]
    assert final["return"][0] == pytest.approx(out["reward"][0])


def test_truncation_at_the_episode_cap():
    world = make_world(start=(0, 0), max_steps=3, autoreset=False)
    outs = [step(world, WEST) for _ in range(3)]
    assert [o["truncated"][0] for o in outs] == [False, False, True]
    assert not outs[-1]["terminated"][0]


def test_uncoverable_cells_are_not_required_for_success():
    # The corner (0, 0) is walled in by (1, 0), (0, 1), (1, 1): never reachable; but it is
    # inside the window of (1, 2)? No: its 3x3 window holds only walled cells and itself.
    obstacles = [(1, 0), (0, 1), (1, 1), (2, 0), (2, 1), (0, 2), (1, 2)]
    world = make_world(start=(3, 3), obstacles=obstacles, width=4, height=4, autoreset=False)
    assert world.coverable[0] == 16 - 7 - 1


def test_autoreset_reports_final_and_new_episode():
    world = make_world(start=(4, 4), obstacles=[(5, 4)])
    out = step(world, EAST)
    assert out["final"]["index"].tolist() == [0]
    assert out["final"]["obs"][0][2] == 1  # the last observation still sees the obstacle east
    assert out["reset"]["scenario"][0]["start"] == [4, 4]
    assert out["info"]["position"][0].tolist() == [4, 4] and not out["info"]["collided"][0]
    assert out["info"]["covered"][0] == 1


def test_action_mask_forbids_moves_into_sensed_obstacles():
    world = make_world(start=(4, 4), obstacles=[(5, 4), (4, 3)])
    assert world.action_mask()[0].tolist() == [False, True, True, False]


def test_wrong_actions_are_rejected_without_changing_state():
    world = make_world(start=(4, 4), num_envs=2)
    before = world.position.copy()
    for actions, code in (([0], "wrong_action_count"), ([0, 4], "invalid_action"), ([0.5, 1.0], "invalid_action")):
        with pytest.raises(ProtocolError) as err:
            world.step(np.array(actions))
        assert err.value.code == code
    # Lists as they come off the wire: ragged ones and 2-D ones are refused, naming the field.
    for actions, code in (([[0], 1], "invalid_action"), ([[0], [0]], "wrong_action_count")):
        with pytest.raises(ProtocolError) as err:
            world.step(actions)
        assert err.value.code == code and "'actions'" in err.value.message
    assert np.array_equal(world.position, before)


def test_ragged_reset_index_is_bad_request():
    world = make_world(start=(4, 4), num_envs=2)
    for index in ([[0], 1], [0, [1, [0]]], [[0], [1]]):
        with pytest.raises(ProtocolError) as err:
            world.reset(index=index)
        assert err.value.code == "bad_request" and "'index'" in err.value.message


def test_step_before_reset_needs_reset():
    world = CoverageWorld(WorldSettings())
    with pytest.raises(ProtocolError) as err:
        world.step(np.array([0]))
    assert err.value.code == "needs_reset"


def test_same_seed_same_actions_same_trajectory():
    def run(seed):
        world = CoverageWorld(WorldSettings.from_dict({"num_envs": 8, "obstacles": 5, "seed": seed}))
        rng = np.random.default_rng(123)
        trace = [world.reset()["obs"]]
        for _ in range(300):
            out = world.step(rng.integers(0, 4, 8))
            trace += [out["obs"], out["reward"]]
        return trace

    a, b, c = run(7), run(7), run(8)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_scenarios_are_dealt_in_order_and_wrap():
    scenarios = [{"width": 5, "height": 5, "start": [i, 0], "obstacles": []} for i in range(3)]
    world = CoverageWorld(WorldSettings.from_dict({"scenarios": scenarios, "num_envs": 2}))
    starts = [s["start"] for s in world.reset()["info"]["scenario"]]
    assert starts == [[0, 0], [1, 0]]
    starts = [s["start"] for s in world.reset()["info"]["scenario"]]
    assert starts == [[2, 0], [0, 0]]
    assert world.settings.width == 5


@pytest.mark.parametrize(
    "settings, fragment",
    [
        ({"width": 1}, "width"),
        ({"obstacles": 80}, "obstacles"),
        ({"num_envs": 0}, "num_envs"),
        ({"observation": "nope"}, "observation"),
        ({"reward": "nope"}, "reward"),
        ({"seed": -1}, "seed"),
        ({"autoreset": "yes"}, "autoreset"),
        ({"scenarios": [{"width": 9, "height": 9, "start": [9, 0]}]}, "outside"),
        ({"scenarios": [{"width": 9, "height": 9, "start": [0, 0], "obstacles": [[0, 0]]}]}, "start"),
        ({"width": 5, "scenarios": [{"width": 9, "height": 9, "start": [0, 0]}]}, "session is 5x9"),
        # Values of the wrong kind: unhashable names, Arrays, a non-list obstacle list.
        ({"reward": [1]}, "reward"),
        ({"observation": {}}, "observation"),
        ({"observation": np.zeros(3, np.int32)}, "observation"),
        ({"initial_coverage": np.zeros(3, np.int32)}, "initial_coverage"),
        ({"initial_coverage": ["start"]}, "initial_coverage"),
        ({"completable": np.zeros(2, bool)}, "completable"),
        ({"scenarios": [{"width": 9, "height": 9, "start": [0, 0], "obstacles": 3}]}, "scenarios[0]: scenario obstacles"),
        ({"scenarios": [{"width": 9, "height": 9, "start": [0, 0]}, [1]]}, "scenarios[1]"),
        ({"obstacles": [[1], 2]}, "obstacles low"),
    ],
)
def test_invalid_settings_name_the_problem(settings, fragment):
    with pytest.raises(ProtocolError) as err:
        WorldSettings.from_dict(settings)
    assert err.value.code == "invalid_settings"
    assert fragment in err.value.message


def test_egocentric_observation_is_centred_on_the_robot():
    world = make_world(start=(0, 0), obstacles=[(1, 1)], observation="egocentric")
    obs = world.reset()["obs"][0].reshape(3, 17, 17)
    assert obs[0, 8, 8] == 1  # own cell covered, at the centre
    assert obs[1, 9, 9] == 1  # the sensed obstacle, one up and one right
    assert obs[2, 7, 8] == 1 and obs[2, 8, 7] == 1  # south and west of (0, 0) are outside
    assert obs[2, 8, 9] == 0


def test_pymunk_rays_and_sweeps_agree_with_the_layout_everywhere():
    """Every ray reading and every blocked move, on every cell of many random layouts, in one
    space whose discs each new layout moves (more obstacles than before, fewer, none)."""
    from covrl.rules.rays import RAY_DIRECTIONS
    from covrl.rules.scenarios import random_layout
    from covrl.sim_server.physics import CellPhysics

    rng = np.random.default_rng(5)
    physics = CellPhysics(9, 9)
    for count in (20, 30, 5, 0, 25, 12, 30, 1, 18, 20, 3, 28):
        s = random_layout(rng, 9, 9, count)
        grid = s.obstacle_grid()
        physics.load(s.obstacles, s.start)

        def truth(x, y):
            return int(0 <= x < 9 and 0 <= y < 9 and grid[y, x])

        for y in range(9):
            for x in range(9):
                if grid[y, x]:
                    continue  # the robot never stands on an obstacle
                physics.place_robot(x, y)
                assert physics.sense().tolist() == [truth(x + dx, y + dy) for dx, dy in RAY_DIRECTIONS]
                for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                    assert physics.move_blocked(x, y, dx, dy) == bool(truth(x + dx, y + dy))


def test_autoreset_keeps_the_ending_steps_reward_and_the_return():
    world = make_world(start=(4, 4), obstacles=[(5, 4)], num_envs=2)
    out = world.step(np.array([EAST, WEST]))
    assert out["reward"][0] == pytest.approx(-10.1)
    assert out["final"]["info"]["return"][0] == pytest.approx(-10.1)
    assert out["info"]["collided"][0] == False  # noqa: E712 - the new episode's first state
    assert out["final"]["info"]["collided"].tolist() == [True]


def test_an_obstacle_range_draws_every_count_in_it():
    world = CoverageWorld(WorldSettings.from_dict({"obstacles": [0, 3], "num_envs": 64, "seed": 0}))
    counts = {len(s["obstacles"]) for s in world.reset()["info"]["scenario"]}
    assert counts == {0, 1, 2, 3}
    assert world.settings.to_dict()["obstacles"] == [0, 3]
    with pytest.raises(ProtocolError, match="obstacles high"):
        WorldSettings.from_dict({"obstacles": [5, 2]})


def test_the_episode_cap_keeps_the_papers_steps_per_cell_on_every_grid():
    assert episode_cap(9, 9) == 500  # the paper's
    assert (episode_cap(16, 16), episode_cap(32, 32), episode_cap(12, 7)) == (1581, 6321, 519)
    assert all(episode_cap(w, h) * 81 >= 500 * w * h > (episode_cap(w, h) - 1) * 81 for w in range(2, 40) for h in (2, 9, 33))
    with pytest.raises(ValueError, match="positive"):
        episode_cap(0, 9)
