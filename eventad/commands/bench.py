"""`eventad bench KIND`: benchmarks that print one JSON object (with --json) and a short table.

Each kind lives in its own module ``eventad/commands/bench_<kind>.py`` with ``HELP``,
``add_arguments(parser)``, ``run(args) -> dict`` and optional ``format_human``. Every kind takes
``--out FILE.json``: the JSON result is also written there (atomically). This is the one entry
point of these benchmarks; ``make bench`` runs each into bench/results/ (bench/README.md).
"""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path

from eventad.commands.global_flags import add_global_flags
from eventad.commands.providers import add_providers_argument, apply_providers

HELP = (
    "benchmarks: async (event-by-event runtime), budget (predicted vs measured events/s), "
    "quantize (fp32 vs int8 per component), eval (serial vs Ray workers), graph-cost (graph.onnx "
    "vs numba CSR MACs and bytes per event)"
)
KINDS = ("async", "budget", "quantize", "eval", "graph-cost")


def _module(kind: str):
    return importlib.import_module(f"eventad.commands.bench_{kind.replace('-', '_')}")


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
        if not any(a.dest == "out" for a in sp._actions):
            sp.add_argument("--out", metavar="FILE.json", help="also write the JSON result here")
        add_global_flags(sp)


def run(args: argparse.Namespace) -> dict:
    """Resolve ``--providers`` (the default of every session the benchmark makes), then run."""
    providers = apply_providers(args)
    result = _module(args.kind).run(args)
    if isinstance(result, dict):
        result.setdefault("providers", providers)
        if getattr(args, "out", None):
            _write_json(Path(args.out), result)
    return result


def _write_json(path: Path, result: dict) -> None:
    """The result as indented JSON at ``path`` (temporary file, then rename)."""
    from eventad.runtime.core.atomic import atomic_path

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(json.dumps(result, indent=1, default=str) + "\n")


def format_human(result: dict) -> str:
    mod = _module(result.get("kind", "async"))
    fmt = getattr(mod, "format_human", None)
    if fmt is None:
        return "\n".join(f"{k}: {v}" for k, v in result.items())
    return fmt(result)
