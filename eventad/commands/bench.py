"""`eventad bench KIND`: benchmarks that print one JSON object (with --json) and a short table.

Each kind lives in its own module ``eventad/commands/bench_<kind>.py`` with ``HELP``,
``add_arguments(parser)``, ``run(args) -> dict`` and optional ``format_human``.
"""

from __future__ import annotations

import argparse
import importlib

from eventad.commands.global_flags import add_global_flags
from eventad.commands.providers import add_providers_argument, apply_providers

HELP = (
    "benchmarks: async (event-by-event runtime), budget (predicted vs measured events/s), "
    "quantize (fp32 vs int8 per component), eval (serial vs Ray workers)"
)
KINDS = ("async", "budget", "quantize", "eval")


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
        if not any(a.dest == "providers" for a in sp._actions):
            add_providers_argument(sp)
        add_global_flags(sp)


def run(args: argparse.Namespace) -> dict:
    """Resolve ``--providers`` (the default of every session the benchmark makes), then run."""
    providers = apply_providers(args)
    result = _module(args.kind).run(args)
    if isinstance(result, dict):
        result.setdefault("providers", providers)
    return result


def format_human(result: dict) -> str:
    mod = _module(result.get("kind", "async"))
    fmt = getattr(mod, "format_human", None)
    if fmt is None:
        return "\n".join(f"{k}: {v}" for k, v in result.items())
    return fmt(result)
