"""The flags every command has: ``--json`` and ``--quiet``, on either side of its name.

``eventad --json info F`` and ``eventad info F --json`` are the same command line (and so for
``--quiet``, and for ``eventad bench --json budget`` / ``eventad bench budget --json``). The
top-level parser holds the defaults (False); every (sub)command parser adds the same flags
with ``default=argparse.SUPPRESS``, so a subparser only sets a flag that was given after its
name and never resets one given before it.
"""

from __future__ import annotations

import argparse

GLOBAL_FLAGS: dict[str, str] = {
    "--json": 'print one JSON object on stdout (a failure too: {"error": {...}})',
    "--quiet": "no progress on stderr (warnings and errors still go there)",
}


def add_global_flags(p: argparse.ArgumentParser, *, top_level: bool = False) -> None:
    """Add every global flag to ``p``: with the default False on the top-level parser (or a
    stand-alone one), else with no default (see the module docstring)."""
    default = False if top_level else argparse.SUPPRESS
    for flag, help_text in GLOBAL_FLAGS.items():
        p.add_argument(flag, action="store_true", default=default, help=help_text)
