"""The dataset evaluation on the serial engine vs Ray workers (speedup, identical, projection).

    .venv/bin/python bench/bench_eval.py [--clips 8] [--workers 2] [--frames 30] [--work DIR]
                                         [--out bench/results/eval.json]

The benchmark is `eventad bench eval` (eventad/commands/bench_eval.py, whose docstring says
what is timed and what each key means); this script runs it and also writes the JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    from eventad.commands import bench_eval
    from eventad.commands.global_flags import add_global_flags
    from eventad.runtime.core.atomic import atomic_path

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    bench_eval.add_arguments(p)
    add_global_flags(p, top_level=True)  # --quiet (and --json, which changes nothing here)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "eval.json")
    args = p.parse_args(argv)
    results = bench_eval.run(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out) as tmp:
        tmp.write_text(json.dumps(results, indent=1) + "\n")
    print(bench_eval.format_human(results))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
