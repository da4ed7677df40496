"""`eventad bench KIND`: benchmarks that print one JSON object (with --json) and a short table.

Each kind lives in its own module ``eventad/commands/bench_<kind>.py`` with ``HELP``,
``add_arguments(parser)``, ``run(args) -> dict`` and optional ``format_human``.
"""

from __future__ import annotations

import argparse
import importlib

HELP = "benchmarks: async (event-by-event runtime), budget (predicted vs measured events/s)"
KINDS = ("async", "budget")


def _module(kind: str):
    return importlib.import_module(f"eventad.commands.bench_{kind}")


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="kind", metavar="KIND", required=True)
    for kind in KINDS:
        try:
            mod = _module(kind)
        except ModuleNotFoundError:
            continue
        sp = sub.add_parser(kind, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(sp)
        sp.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run(args: argparse.Namespace) -> dict:
    return _module(args.kind).run(args)


def format_human(result: dict) -> str:
    mod = _module(result.get("kind", "async"))
    fmt = getattr(mod, "format_human", None)
    if fmt is None:
        return "\n".join(f"{k}: {v}" for k, v in result.items())
    return fmt(result)
