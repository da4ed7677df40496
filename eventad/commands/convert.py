"""`eventad convert IN OUT`: any readable event file -> .npz or DSEC-layout .h5, streamed."""

from __future__ import annotations

import argparse
from typing import Any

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
        for ev in src.slices():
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


def format_human(result: dict[str, Any]) -> str:
    return (
        f"wrote {result['count']:,} events ({result['width']}x{result['height']}, "
        f"{result['input_format']} -> {result['output_format']}) to {result['output']}"
    )
