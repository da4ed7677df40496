"""`eventad report`: Markdown + HTML report with PNG plots from evaluation run folders.

    eventad report RUN_DIR --out DIR [--max-clips N] [--force]
                   [--profile PROFILE.json | --capacity BUNDLE [--chip all] [--events CLIP]]

RUN_DIR: a folder written by `eventad eval --out`, or a folder of several (fp32/, int8/),
optionally with profile.json (`eventad profile --json`) and train.json (`eventad train
--json`). `--profile` names the budget to use instead; `--capacity` computes one with
`eventad profile BUNDLE --chip CHIP [--events CLIP] --measure-async` when --events is given.
docs/report.md.
"""

from __future__ import annotations

import argparse
from typing import Any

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
    cap = p.add_argument_group("capacity (docs/report.md)")
    src = cap.add_mutually_exclusive_group()
    src.add_argument(
        "--profile",
        metavar="PROFILE.json",
        help="the capacity section from this `eventad profile --json` output (default: one "
        "found in RUN_DIR)",
    )
    src.add_argument(
        "--capacity",
        metavar="BUNDLE",
        help="compute the capacity section for this bundle (eventad profile BUNDLE --chip "
        "CHIP; with --events, rates and work measured on it)",
    )
    cap.add_argument(
        "--chip", help="with --capacity: profile name(s) or 'all' (default all), as in profile"
    )
    cap.add_argument(
        "--events",
        metavar="CLIP",
        help="with --capacity: clip folder or events file for the rates and the async "
        "runtime's work (default: the paper's loads, analytic work)",
    )


def _capacity(args: argparse.Namespace) -> tuple[dict[str, Any] | None, str | None]:
    """(budget, where it came from) for --profile / --capacity; (None, None) without them."""
    from eventad.runtime.core.errors import InputError

    for flag, v in (("--chip", args.chip), ("--events", args.events)):
        if v is not None and args.capacity is None:
            raise InputError(flag, "only valid together with --capacity")
    if args.profile:
        from eventad.reporting.runs import read_profile

        return read_profile(args.profile), f"`{args.profile}`"
    if args.capacity:
        from eventad.commands.invoke import invoke

        argv = ["profile", args.capacity, "--chip", args.chip or "all"]
        if args.events:
            argv += ["--events", args.events, "--measure-async"]
        return invoke(argv), "`eventad " + " ".join(argv) + "`"
    return None, None


def run(args: argparse.Namespace) -> dict:
    from eventad.runtime.core.errors import InputError, require_module

    if args.max_clips < 1:
        raise InputError("--max-clips", "", expected=">= 1", got=args.max_clips)
    require_module("matplotlib", "report")
    from eventad.reporting.build import write_report

    profile, origin = _capacity(args)
    return write_report(
        args.run_dir,
        args.out,
        max_clips=args.max_clips,
        overwrite=args.force,
        profile=profile,
        profile_origin=origin,
    )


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
