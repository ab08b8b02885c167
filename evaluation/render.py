"""Pictures of an episode: an animated GIF (one frame per step) or a PNG strip of snapshots.

Each frame shows the grid (north up), obstacles, the cells covered so far, the path so far,
the start (green ring) and the robot (red disc), with a caption line. Coverage is recomputed
by replaying the episode's actions (:mod:`covrl.evaluation.replay`).
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from covrl.evaluation.episodes import Episode, read_trajectories
from covrl.rules.files import write_atomic
from covrl.evaluation.replay import Replay, replay_episode
from covrl.rules.scenarios import Scenario, read_scenarios

if TYPE_CHECKING:
    from PIL import Image

COLOURS = {
    "background": (255, 255, 255),
    "free": (244, 244, 244),
    "covered": (183, 228, 199),
    "obstacle": (59, 59, 59),
    "line": (200, 200, 200),
    "path": (31, 119, 180),
    "start": (44, 160, 44),
    "robot": (214, 39, 40),
    "text": (20, 20, 20),
}
MARGIN = 4  # pixels around the grid
CAPTION = 16  # pixels of the caption line above the grid
GAP = 6  # pixels between the panels of a strip


def frame_size(scenario: Scenario, cell: int) -> tuple[int, int]:
    """``(width, height)`` in pixels of one frame."""
    return scenario.width * cell + 2 * MARGIN, scenario.height * cell + 2 * MARGIN + CAPTION


def draw_frame(scenario: Scenario, played: Replay, t: int, cell: int = 32, caption: str = "") -> "Image.Image":
    """Draw the state after step ``t`` (0: the start) of a replayed episode.

    :param scenario: the layout.
    :param played: the replay of the episode.
    :param t: the step to draw, 0 .. ``played.steps``.
    :param cell: pixels per cell.
    :param caption: start of the caption line (the step and covered counts are appended).
    """
    from PIL import Image, ImageDraw

    image = Image.new("RGB", frame_size(scenario, cell), COLOURS["background"])
    draw = ImageDraw.Draw(image)
    height = scenario.height
    obstacles = scenario.obstacle_grid()
    covered = played.covered[t]

    def box(x: int, y: int) -> tuple[int, int, int, int]:
        left, top = MARGIN + x * cell, CAPTION + MARGIN + (height - 1 - y) * cell
        return left, top, left + cell - 1, top + cell - 1

    def centre(x: int, y: int) -> tuple[float, float]:
        left, top, _, _ = box(x, y)
        return left + (cell - 1) / 2, top + (cell - 1) / 2

    for y in range(height):
        for x in range(scenario.width):
            colour = "obstacle" if obstacles[y, x] else "covered" if covered[y, x] else "free"
            draw.rectangle(box(x, y), fill=COLOURS[colour], outline=COLOURS["line"])
    path = [centre(x, y) for x, y in played.positions[: t + 1]]
    if len(path) > 1:
        draw.line(path, fill=COLOURS["path"], width=max(2, cell // 8), joint="curve")
    radius = max(3, cell // 3)
    sx, sy = centre(*played.positions[0])
    draw.ellipse((sx - radius, sy - radius, sx + radius, sy + radius), outline=COLOURS["start"], width=max(2, cell // 10))
    rx, ry = path[-1]
    small = max(2, cell // 4)
    draw.ellipse((rx - small, ry - small, rx + small, ry + small), fill=COLOURS["robot"])
    text = f"{caption}step {t}/{played.steps} | covered {int(covered.sum())}/{played.coverable}"
    draw.text((MARGIN, 2), text, fill=COLOURS["text"])
    return image


def snapshot_steps(steps: int, panels: int) -> list[int]:
    """Steps shown by a strip of ``panels`` snapshots: evenly spaced from the start to the end."""
    return sorted({int(round(t)) for t in np.linspace(0, steps, max(1, panels))})


def render_episode(
    episode: Episode, scenario: Scenario, out: str | Path, cell: int = 32, fps: float = 8.0, panels: int = 6
) -> Path:
    """Write a GIF (``.gif``: every step) or a PNG strip (``.png``: ``panels`` snapshots) of an episode.

    :param episode: the recorded episode.
    :param scenario: its layout.
    :param out: output path; the suffix picks the format. Written atomically.
    :param cell: pixels per cell.
    :param fps: GIF frames per second (the last frame is held for a second).
    :param panels: snapshots in a PNG strip.
    :return: the path written.
    :raises ValueError: on an unknown suffix or when the actions do not replay on the scenario.
    """
    from PIL import Image

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".png"):
        raise ValueError(f"cannot render to {out}: use a .gif (animation) or .png (strip) file name")
    hint = f"the episode does not replay on scenario {episode.scenario}; pass the scenario file it was evaluated on"
    try:
        played = replay_episode(episode, scenario)
    except ValueError as exc:
        raise ValueError(f"{hint} ({exc})") from None
    if played.positions != [tuple(p) for p in episode.positions]:
        raise ValueError(hint)
    caption = f"scenario {episode.scenario} | " + (f"{episode.agent} | " if episode.agent else "")
    buffer = io.BytesIO()
    if suffix == ".gif":
        frames = [draw_frame(scenario, played, t, cell, caption) for t in range(played.steps + 1)]
        durations = [int(1000 / fps)] * (len(frames) - 1) + [1000]
        frames[0].save(buffer, format="GIF", save_all=True, append_images=frames[1:], duration=durations, loop=0)
    else:
        shots = [draw_frame(scenario, played, t, cell, caption) for t in snapshot_steps(played.steps, panels)]
        width, height = shots[0].size
        strip = Image.new("RGB", (len(shots) * width + (len(shots) - 1) * GAP, height), COLOURS["background"])
        for k, shot in enumerate(shots):
            strip.paste(shot, (k * (width + GAP), 0))
        strip.save(buffer, format="PNG")
    return write_atomic(out, buffer.getvalue())


def add_render_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``render`` to the ``covrl`` subcommands."""
    parser = subparsers.add_parser(
        "render",
        help="draw an evaluated episode as a GIF or a PNG strip",
        description="Draw one episode of a trajectory file (covrl eval --trajectories) on its scenario: "
        "grid, obstacles, covered cells, path, start and end. A .gif gets one frame per step, a .png a strip of snapshots.",
    )
    parser.add_argument("--trajectories", required=True, metavar="FILE", help="trajectory file written by covrl eval --trajectories")
    parser.add_argument("--scenarios", required=True, metavar="FILE", help="the scenario file the episodes were played on")
    parser.add_argument("--episode", type=int, default=0, metavar="K", help="line of the trajectory file, from 0 (default %(default)s)")
    parser.add_argument("--out", required=True, metavar="X.gif|X.png", help="output image")
    parser.add_argument("--cell", type=int, default=32, metavar="PX", help="pixels per cell (default %(default)s)")
    parser.add_argument("--fps", type=float, default=8.0, help="GIF frames per second (default %(default)s)")
    parser.add_argument("--panels", type=int, default=6, metavar="N", help="snapshots in a PNG strip (default %(default)s)")
    parser.set_defaults(func=run_render)
    return parser


def run_render(args: argparse.Namespace) -> int:
    """``covrl render``: write the picture; 0 on success, 2 on bad arguments or files."""
    try:
        if args.cell < 4 or args.fps <= 0 or args.panels < 1:
            raise ValueError("--cell must be at least 4, --fps positive and --panels at least 1")
        episodes = read_trajectories(args.trajectories)
        scenarios = read_scenarios(args.scenarios)
        if not 0 <= args.episode < len(episodes):
            raise ValueError(f"--episode {args.episode}: {args.trajectories} holds episodes 0..{len(episodes) - 1}")
        episode = episodes[args.episode]
        if not 0 <= episode.scenario < len(scenarios):
            raise ValueError(f"episode {args.episode} played scenario {episode.scenario}, but {args.scenarios} has {len(scenarios)}; pass the file it was evaluated on")
        path = render_episode(episode, scenarios[episode.scenario], args.out, args.cell, args.fps, args.panels)
    except (OSError, ValueError) as exc:
        print(f"covrl render: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0
