"""Run a subcommand in-process through the CLI's own parser (`eventad demo`, `eventad report
--capacity`): the same code path as typing it, with its JSON result returned."""

from __future__ import annotations

from typing import Any


def invoke(argv: list[str]) -> dict[str, Any]:
    """``eventad ARGV --json`` in this process; returns the command's result (errors raise)."""
    from eventad.cli import build_parser

    args = build_parser().parse_args([*argv, "--json"])
    return args._module.run(args)
