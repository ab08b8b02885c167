"""Pictures: ``covrl render`` (GIF and PNG strip of an episode) and ``covrl plot`` (training curves)."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from covrl.agents.batch import make_agent
from covrl.cli import main
from covrl.evaluation.episodes import write_trajectories
from covrl.evaluation.render import COLOURS, GAP, frame_size, snapshot_steps
from covrl.evaluation.runner import evaluate
from covrl.rules.scenarios import Scenario, write_scenarios
from covrl.sim_server.in_process import InProcessSession

CELL = 20


@pytest.fixture
def episode_files(tmp_path):
    """A scenario file and the trajectory of the rollout planner on its one layout."""
    scenario = Scenario(9, 7, (1, 1), ((4, 3), (6, 5)))
    scenarios_path = tmp_path / "s.jsonl"
    write_scenarios(scenarios_path, [scenario])
    (episode,) = evaluate(lambda s: InProcessSession(**s), make_agent("rollout"), [scenario]).episodes
    trajectories_path = tmp_path / "t.jsonl"
    write_trajectories(trajectories_path, [episode])
    return scenario, episode, scenarios_path, trajectories_path


def test_render_gif_has_one_frame_per_step_of_the_expected_size(episode_files, tmp_path):
    scenario, episode, scenarios_path, trajectories_path = episode_files
    out = tmp_path / "episode.gif"
    assert main(["render", "--trajectories", str(trajectories_path), "--scenarios", str(scenarios_path), "--out", str(out), "--cell", str(CELL)]) == 0
    with Image.open(out) as image:
        assert image.format == "GIF"
        assert image.size == frame_size(scenario, CELL) == (9 * CELL + 8, 7 * CELL + 8 + 16)
        assert image.n_frames == episode.steps + 1


def test_render_png_strip_shows_obstacles_covered_cells_and_the_end(episode_files, tmp_path):
    scenario, episode, scenarios_path, trajectories_path = episode_files
    out = tmp_path / "episode.png"
    assert main(["render", "--trajectories", str(trajectories_path), "--scenarios", str(scenarios_path), "--out", str(out), "--cell", str(CELL), "--panels", "3"]) == 0
    width, height = frame_size(scenario, CELL)
    with Image.open(out) as image:
        assert image.format == "PNG" and image.size == (3 * width + 2 * GAP, height)
        last = np.asarray(image.convert("RGB"))[:, 2 * (width + GAP) :]

    def pixel(x: int, y: int, dx: int = 3, dy: int = 3) -> tuple[int, ...]:
        """Colour near the top-left corner of cell (x, y) of the last panel (north up)."""
        return tuple(last[16 + 4 + (scenario.height - 1 - y) * CELL + dy, 4 + x * CELL + dx])

    assert pixel(4, 3) == COLOURS["obstacle"]
    assert pixel(8, 6) == COLOURS["covered"]  # a successful episode covered the far corner
    end_x, end_y = episode.positions[-1]
    assert pixel(end_x, end_y, CELL // 2, CELL // 2) == COLOURS["robot"]


def test_snapshot_steps_span_the_episode():
    assert snapshot_steps(30, 4) == [0, 10, 20, 30]
    assert snapshot_steps(2, 6) == [0, 1, 2]


def test_render_refuses_an_unknown_format_and_the_wrong_scenario_file(episode_files, tmp_path, capsys):
    _, _, scenarios_path, trajectories_path = episode_files
    assert main(["render", "--trajectories", str(trajectories_path), "--scenarios", str(scenarios_path), "--out", str(tmp_path / "x.bmp")]) == 2
    assert ".gif" in capsys.readouterr().err
    other = tmp_path / "other.jsonl"
    write_scenarios(other, [Scenario(9, 7, (1, 1), ((2, 1), (1, 2)))])
    assert main(["render", "--trajectories", str(trajectories_path), "--scenarios", str(other), "--out", str(tmp_path / "x.gif")]) == 2
    assert "scenario file it was evaluated on" in capsys.readouterr().err


def test_plot_draws_the_training_curves_from_tensorboard_logs(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    run = tmp_path / "run"
    writer = SummaryWriter(str(run / "tb" / "PPO_1"))
    for step in range(0, 5000, 500):
        writer.add_scalar("rollout/ep_rew_mean", -20 + step / 250, step)
        writer.add_scalar("rollout/ep_len_mean", 500 - step / 20, step)
        writer.add_scalar("coverage/success_rate", step / 5000, step)
    writer.close()
    out = tmp_path / "curves.png"
    assert main(["plot", "--run", str(run), "--out", str(out)]) == 0
    with Image.open(out) as image:
        assert image.format == "PNG" and image.size[0] > 2 * image.size[1]  # three panels side by side
    # A milestone's curves while the run goes on: the points up to its step only.
    from covrl.evaluation.plot import load_scalars

    (steps, _), = load_scalars(run, until=2000)["rollout/ep_len_mean"].values()
    assert steps.tolist() == [0, 500, 1000, 1500, 2000]
    assert main(["plot", "--run", str(run), "--out", str(tmp_path / "early.png"), "--until", "2000"]) == 0
    assert main(["plot", "--run", str(run), "--out", str(tmp_path / "none.png"), "--until", "-1"]) == 2


def test_plot_labels_step_counts_short_enough_not_to_overlap():
    from covrl.evaluation.plot import axis_steps_label

    assert [axis_steps_label(v) for v in (0, 500, 200_000, 1_500_000, 40_000_000, 2_048)] == ["0", "500", "200k", "1.5M", "40M", "2.048k"]


def test_plot_without_logs_says_how_to_make_them(tmp_path, capsys):
    assert main(["plot", "--run", str(tmp_path / "nothing"), "--out", str(tmp_path / "c.png")]) == 2
    assert "covrl train --out" in capsys.readouterr().err
