"""`--providers`: the ordered onnxruntime execution providers of run, eval and bench.

Shared by those commands (like cadence.py): ``add_providers_argument`` adds the flag,
``apply_providers`` resolves it (runtime/onnx/sessions.py: exit 2 naming what onnxruntime reports
when none is available; a note on stderr when a later one is used) and makes it the process
default for every session the command creates.
"""

from __future__ import annotations

import argparse
import sys


def add_providers_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--providers",
        default="cpu",
        metavar="LIST",
        help="onnxruntime execution providers for the CNN and the head, in order of preference, "
        "e.g. tensorrt,cuda,cpu (default cpu); the first available one is used and the run says "
        "which when an earlier one is missing",
    )


def apply_providers(args: argparse.Namespace) -> dict:
    """Resolve ``args.providers``, set it as the default, return its JSON form (requested, used,
    available, note)."""
    from eventad.runtime.onnx.sessions import set_default_providers

    choice = set_default_providers(getattr(args, "providers", None) or "cpu")
    if choice.note and not getattr(args, "json", False):
        print(f"providers: {choice.note}", file=sys.stderr)
    return choice.as_dict()
