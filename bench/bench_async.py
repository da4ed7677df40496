"""Benchmark of the asynchronous runtime: writes bench/results/async.json and prints a table.

Thin wrapper over `eventad bench async` (eventad/commands/bench_async.py), which documents
every number. Usage: .venv/bin/python bench/bench_async.py [same options as the command]
"""

from __future__ import annotations

import sys
from pathlib import Path

from eventad.cli import build_parser
from eventad.commands import bench_async


def main(argv: list[str]) -> int:
    out = Path(__file__).resolve().parent / "results" / "async.json"
    args = build_parser().parse_args(["bench", "async", "--out", str(out), *argv])
    result = bench_async.run(args)
    print(bench_async.format_human(result))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
