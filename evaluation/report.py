"""Results output: the table in the paper's columns, and one CSV row per episode."""

from __future__ import annotations

import csv
import io
import os
from typing import Sequence

from covrl.evaluation.episodes import Episode
from covrl.rules.files import write_atomic
from covrl.evaluation.metrics import EpisodeMetrics, Summary

# (header, formatter) of each table column; the first five are the paper's (Tables 4, 6, 7).
TABLE_COLUMNS = (
    ("agent", lambda s: s.agent),
    ("episodes", lambda s: str(s.episodes)),
    ("success %", lambda s: f"{s.success:.1f}"),
    ("mean steps", lambda s: f"{s.mean_steps:.2f}"),
    ("coverage %", lambda s: f"{s.coverage:.2f}"),
    ("redundancy %", lambda s: f"{s.redundancy:.2f}"),
    ("best", lambda s: "-" if s.best is None else str(s.best)),
    ("mean LB", lambda s: f"{s.mean_lower_bound:.2f}"),
    ("steps/LB", lambda s: "-" if s.steps_over_bound is None else f"{s.steps_over_bound:.3f}"),
    ("paper redundancy %", lambda s: f"{s.paper_redundancy:.2f}"),
    ("collisions", lambda s: str(s.collisions)),
)

TABLE_NOTE = (
    "success: all coverable cells covered, no collision, within the cap. coverage: covered/coverable. "
    "redundancy: moves onto an already visited cell / distinct cells visited. best: fewest steps of a success. "
    "LB: lower bound on moves; steps/LB over successes. paper redundancy: the paper's (steps - free)/free."
)

CSV_FIELDS = (
    "agent", "scenario", "success", "collided", "truncated", "steps", "return", "covered_start", "covered",
    "coverable", "coverage_pct", "redundancy_pct", "paper_redundancy_pct", "lower_bound",
)  # fmt: skip


def format_table(summaries: Sequence[Summary], note: bool = True) -> str:
    """Render one row per agent as an aligned plain-text table.

    :param summaries: the rows.
    :param note: append the one-paragraph definition of the columns.
    """
    rows = [[header for header, _ in TABLE_COLUMNS]] + [[cell(s) for _, cell in TABLE_COLUMNS] for s in summaries]
    widths = [max(len(row[c]) for row in rows) for c in range(len(TABLE_COLUMNS))]
    lines = [
        "  ".join(value.ljust(w) if c == 0 else value.rjust(w) for c, (value, w) in enumerate(zip(row, widths)))
        for row in rows
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines + ([TABLE_NOTE] if note else []))


def format_markdown(summaries: Sequence[Summary]) -> str:
    """Render one row per agent as a Markdown table (the columns of :func:`format_table`)."""
    lines = ["| " + " | ".join(header for header, _ in TABLE_COLUMNS) + " |"]
    lines.append("|" + "---|" * len(TABLE_COLUMNS))
    lines += ["| " + " | ".join(cell(s) for _, cell in TABLE_COLUMNS) + " |" for s in summaries]
    return "\n".join(lines)


def csv_text(rows: Sequence[tuple[Episode, EpisodeMetrics]]) -> str:
    """The CSV (header + one row per episode) of ``(episode, metrics)`` pairs."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_FIELDS)
    for episode, m in rows:
        writer.writerow([
            episode.agent, episode.scenario, int(m.success), int(episode.collided), int(episode.truncated),
            episode.steps, f"{episode.ret:.4f}", episode.covered_start, episode.covered, episode.coverable,
            f"{m.coverage:.4f}", f"{m.redundancy:.4f}", f"{m.paper_redundancy:.4f}", m.lower_bound,
        ])  # fmt: skip
    return buffer.getvalue()


def write_csv(path: str | os.PathLike, rows: Sequence[tuple[Episode, EpisodeMetrics]]) -> None:
    """Write :func:`csv_text` to ``path`` atomically."""
    write_atomic(path, csv_text(rows))
