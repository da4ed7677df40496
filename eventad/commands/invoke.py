"""Run a subcommand in-process through the CLI's own parser (`eventad demo`, `eventad report
--capacity`): the same code path as typing it, with its JSON result returned."""

from __future__ import annotations

from typing import Any


def invoke(argv: list[str], quiet: bool = False) -> dict[str, Any]:
    """``eventad ARGV --json`` in this process; returns the command's result (errors raise).
    ``quiet``: pass ``--quiet`` on (no progress lines on stderr)."""
    from eventad.cli import build_parser

    args = build_parser().parse_args([*argv, "--json", *(["--quiet"] if quiet else [])])
    return args._module.run(args)
