"""The report's capacity section: the capacity figure and one verdict line per chip.

Used by `eventad report` (build.py) and the demo's report (demo_report.py). Figure and tables
read the same `capacity.capacity_rows` of the budget.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from eventad.reporting.capacity import (
    ChipCapacity,
    capacity_rows,
    cpu_scaling_lines,
    utilisation_limit,
    verdict_level,
    verdict_line,
)
from eventad.reporting.capacity_plot import plot_capacity, rate_text
from eventad.reporting.document import Block, Heading, Image, Para, Table

FIGURE = "capacity.png"
AGX_ORIN = "jetson-agx-orin"  # the rows the graph-engine comparison shows (name prefix)
ENGINE_LABELS = {
    "cpu": "cpu: numba graph stage on the CPU cores",
    "gpu": "gpu: structure on the CPU, features on the GPU (graph.onnx)",
}


def _table(rows: list[ChipCapacity], level: str, limit: float, caption: str) -> Table:
    return Table(
        ("chip", "max events/s", f"does it fit, and what binds (verdict on {level})"),
        tuple((c.key, rate_text(c.max_events_per_s), verdict_line(c, level, limit)) for c in rows),
        caption,
    )


def engine_table(engines: dict[str, dict[str, Any]], prefix: str = AGX_ORIN) -> Table | None:
    """Both graph-engine choices for the rows whose chip name starts with ``prefix``:
    ``engines`` maps "cpu" / "gpu" to an `eventad profile --json` dict (same stream and mode);
    None when neither has such a row."""
    rows = []
    for key, report in engines.items():
        level, limit = verdict_level(report), utilisation_limit(report)
        for c in capacity_rows(report, f"profile --graph-engine {key}"):
            if c.key.startswith(prefix):
                line = verdict_line(c, level, limit)
                rows.append(
                    (c.key, ENGINE_LABELS.get(key, key), rate_text(c.max_events_per_s), line)
                )
    if not rows:
        return None
    rows.sort(key=lambda r: (r[0], r[1]))
    return Table(
        ("chip", "graph engine", "max events/s", "does it fit, and what binds"),
        tuple(rows),
        "AGX Orin with the graph stage on either engine (batch runtime, structure measured on "
        "the clip's windows; GPU efficiencies are assumptions: docs/jetson.md)",
    )


def capacity_blocks(
    profile: dict[str, Any],
    origin: str,
    out: Path,
    source: str = "profile",
    engines: dict[str, dict[str, Any]] | None = None,
) -> tuple[list[Block], list[str]]:
    """(blocks, images written) of the section for ``profile`` (`eventad profile --json`'s
    dict); ``origin`` says where it came from (a file, a command line). ``engines``: the
    `engine_table` inputs (both graph-engine choices), appended when given."""
    rows = capacity_rows(profile, source)
    level, limit = verdict_level(profile), utilisation_limit(profile)
    blocks: list[Block] = [
        Heading(2, "Capacity per chip"),
        Para(
            f"From {origin} (the model and its assumptions: docs/budget.md). Each stage runs on "
            "its own engine (the graph on the CPU cores, the CNN and the head on the GPU, DLA "
            "or the module total) and DRAM bandwidth is shared; an engine's utilisation is "
            "what it must do at its sustained efficiency over what it has, and the largest one "
            "binds. Above 100 % the chip does not keep up with that load."
        ),
    ]
    plot_capacity(profile, out / FIGURE, source)
    blocks.append(
        Image(
            FIGURE,
            "capacity per chip and engine",
            "Left: utilisation per engine at the normal (dark), p99 (mid) and peak (light) load, "
            "log scale, the 100 % line dashed, the binding engine outlined and marked; each "
            "engine's efficiency factor is labelled measured or assumed. Right: the largest "
            "event rate each chip sustains against the stream's normal and p99 rates. The "
            "paper's own analysis rows are drawn apart.",
        )
    )
    chips = [c for c in rows if not c.paper]
    paper = [c for c in rows if c.paper]
    if chips:
        blocks.append(_table(chips, level, limit, "Chips and power modes"))
        blocks += [Para(line) for line in cpu_scaling_lines(profile)]
    if paper:
        blocks.append(
            _table(
                paper,
                level,
                limit,
                "The paper's own analysis rows (profiles/paper-*.toml): graph, CNN and head on "
                "one 'total' engine at the paper's table figure",
            )
        )
    table = engine_table(engines) if engines else None
    if table is not None:
        blocks.append(table)
    return blocks, [FIGURE]
