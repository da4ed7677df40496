"""`--sort-events`: accept an events file whose timestamps go backwards by sorting it.

Shared by the commands that read event files (run, eval, profile, info, convert). Without the
flag such a file is an error (exit 2) naming the file, the first event earlier than the one
before it and both timestamps; with it the events are sorted stably by t (ties keep file
order) after reading the whole file into memory. docs/readers.md "Time order".
"""

from __future__ import annotations

import argparse

SORT_EVENTS_HELP = (
    "sort events whose timestamps go backwards (stably by t) instead of refusing the file "
    "(exit 2); reads the whole file into memory"
)


def add_sort_events_argument(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """Add ``--sort-events`` (``args.sort_events``, default False)."""
    p.add_argument("--sort-events", action="store_true", help=SORT_EVENTS_HELP)
