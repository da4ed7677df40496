"""`eventad report`: Markdown + HTML report with PNG plots from evaluation run folders.

    eventad report RUN_DIR --out DIR [--max-clips N] [--force]

RUN_DIR: a folder written by `eventad eval --out`, or a folder of several (fp32/, int8/),
optionally with profile.json (`eventad profile --json`) and train.json (`eventad train
--json`). docs/report.md.
"""

from __future__ import annotations

import argparse

HELP = "write a Markdown + HTML report (risk over time, latency, capacity, fp32 vs int8)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN_DIR", help="evaluation run folder (eventad eval --out)")
    p.add_argument("--out", required=True, help="report folder to write")
    p.add_argument(
        "--max-clips",
        type=int,
        default=24,
        help="clips plotted per run (default 24; all are listed in the tables)",
    )
    p.add_argument("--force", action="store_true", help="replace an existing report folder")


def run(args: argparse.Namespace) -> dict:
    from eventad.runtime.core.errors import InputError, require_module

    if args.max_clips < 1:
        raise InputError("--max-clips", "", expected=">= 1", got=args.max_clips)
    require_module("matplotlib", "report")
    from eventad.reporting.build import write_report

    return write_report(args.run_dir, args.out, max_clips=args.max_clips, overwrite=args.force)


def format_human(r: dict) -> str:
    lines = [
        f"report: {r['report_html']}",
        f"        {r['report_md']}",
        f"runs: {', '.join(x['label'] for x in r['runs'])}",
        f"{len(r['images'])} figures: {', '.join(r['images'])}",
    ]
    if r.get("profile"):
        lines.append(f"profile: {r['profile']}")
    if r.get("training"):
        lines.append(f"training: {r['training']}")
    return "\n".join(lines)
