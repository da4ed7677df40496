"""Run a subcommand in-process (`eventad demo`, `eventad report --capacity`): its module's own
arguments and the global flags, parsed as typed, with its JSON result returned.

The parser is built here from the one command module (``add_arguments`` + the global flags),
not from `eventad.cli`: commands sit below the CLI and never import it (import contract in
pyproject.toml)."""

from __future__ import annotations

import argparse
import importlib
from typing import Any

from eventad.commands.global_flags import add_global_flags


def invoke(argv: list[str], quiet: bool = False) -> dict[str, Any]:
    """``eventad ARGV --json`` in this process; returns the command's result (errors raise).
    ``argv[0]`` names the command (a module of eventad/commands). ``quiet``: pass ``--quiet``
    on (no progress lines on stderr)."""
    name, rest = argv[0], argv[1:]
    mod = importlib.import_module(f"eventad.commands.{name}")
    parser = argparse.ArgumentParser(prog=f"eventad {name}", description=mod.HELP)
    mod.add_arguments(parser)
    add_global_flags(parser, top_level=True)  # a stand-alone parser: both flags default False
    args = parser.parse_args([*rest, "--json", *(["--quiet"] if quiet else [])])
    args.command, args._module = name, mod
    return mod.run(args)
