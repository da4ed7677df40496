"""`eventad convert IN OUT`: any readable event file -> .npz or DSEC-layout .h5, streamed.

With ``--sort-events`` an input whose timestamps go backwards is read whole, sorted stably by
t and written in time order (without it, such an input is an error naming the first event).
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from typing import Any

from eventad.commands.events_arg import add_sort_events_argument

HELP = "convert an event file to .npz or DSEC-layout .h5 (by OUT's suffix), streamed"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", help="event file or clip/sequence folder (any readable format)")
    parser.add_argument("output", help="output file: .npz or .h5/.hdf5 (DSEC layout)")
    parser.add_argument(
        "--width",
        type=int,
        default=None,
        help="sensor width in pixels (when the input does not store it)",
    )
    parser.add_argument(
        "--height",
        type=int,
        default=None,
        help="sensor height in pixels (when the input does not store it)",
    )
    parser.add_argument("--force", action="store_true", help="replace an existing output file")
    add_sort_events_argument(parser)


def run(args: argparse.Namespace) -> dict[str, Any]:
    from pathlib import Path

    from eventad.runtime.core.errors import InputError
    from eventad.runtime.io.readers import open_events, open_writer

    out = Path(args.output)
    if out.exists() and not args.force:
        raise InputError(out, "already exists (use --force to replace it)")
    if out.is_dir():
        raise InputError(out, "is a folder", expected="an output file path")
    src = open_events(args.input, args.width, args.height)
    t_first = t_last = None
    with open_writer(out, src.width, src.height) as w:
        for ev in _slices(src, args.sort_events):
            if t_first is None and len(ev):
                t_first = int(ev["t"][0])
            w.write(ev)
            if len(ev):
                t_last = int(ev["t"][-1])
        count = w.count
    return {
        "input": str(args.input),
        "output": str(out),
        "input_format": src.format,
        "output_format": "npz" if out.suffix.lower() == ".npz" else "dsec",
        "count": count,
        "width": src.width,
        "height": src.height,
        "t_first_us": t_first,
        "t_last_us": t_last,
    }


def _slices(src: Any, sort_events: bool) -> Iterator[Any]:
    """The source's events in time order: streamed, or (``--sort-events``) read whole,
    sorted and cut into the reader's chunk size."""
    if not sort_events:
        yield from src.slices()
        return
    ev = src.read_all(sort_events=True)
    for i in range(0, len(ev), src.chunk_events):
        yield ev[i : i + src.chunk_events]


def format_human(result: dict[str, Any]) -> str:
    return (
        f"wrote {result['count']:,} events ({result['width']}x{result['height']}, "
        f"{result['input_format']} -> {result['output_format']}) to {result['output']}"
    )
