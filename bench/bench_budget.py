"""Validation of the budget model: writes bench/results/budget.json and prints a table.

Thin wrapper over `eventad bench budget` (eventad/commands/bench_budget.py), which documents
every number: per config and runtime (batch, async at max speed), the events/s the budget
predicts from a host calibration against the events/s the runtime achieves, in one process.
Usage: .venv/bin/python bench/bench_budget.py [same options as the command]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from eventad.cli import build_parser
from eventad.commands import bench_budget
from eventad.runtime.core.atomic import atomic_path


def main(argv: list[str]) -> int:
    out = Path(__file__).resolve().parent / "results" / "budget.json"
    args = build_parser().parse_args(["bench", "budget", *argv])
    result = bench_budget.run(args)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        Path(tmp).write_text(json.dumps(result, indent=2), encoding="utf-8")
    print(bench_budget.format_human(result))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
