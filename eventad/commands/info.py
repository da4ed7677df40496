"""`eventad info FILE|BUNDLE`: summary of an event file (streamed) or of a bundle.

An event file: count, time range, x/y extents, polarity balance, event rates, whether its
timestamps are in time order (else the first event earlier than the one before it); the sensor
size when the file stores it (or ``--width/--height`` give it), else the summary says it is not
stored. A file out of time order has no p99 rate unless ``--sort-events`` (the statistics are
then those of the events sorted by t). A bundle folder (one with ``manifest.json``): verified
first (every file's sha256), then config, precision and size per file, parity figures, MACs
and provenance.
"""

from __future__ import annotations

import argparse
from typing import Any

from eventad.commands.events_arg import add_sort_events_argument

HELP = "summarise an event file (count, time range, bounds, rates) or a bundle (verified)"

UNORDERED_NOTE = (
    "timestamps go backwards: the p99 rate needs time order, and run/eval/profile refuse this "
    "file; pass --sort-events to summarise (and run) the events sorted by t"
)
NOT_STORED_NOTE = (
    "the sensor size is not stored in this file; x/y ranges are the events' extents "
    "(give --width W --height H to check them against a sensor)"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "file",
        help="event file, clip/sequence folder (any readable format) or bundle folder",
    )
    parser.add_argument(
        "--width",
        type=int,
        default=None,
        help="sensor width in pixels (when the file does not store it; optional)",
    )
    parser.add_argument(
        "--height",
        type=int,
        default=None,
        help="sensor height in pixels (when the file does not store it; optional)",
    )
    parser.add_argument(
        "--window-us",
        type=int,
        default=10_000,
        help="window for the event-rate statistics in microseconds (10 ms)",
    )
    add_sort_events_argument(parser)


def run(args: argparse.Namespace) -> dict[str, Any]:
    from eventad.runtime.core.errors import InputError
    from eventad.runtime.io.readers import open_events
    from eventad.runtime.model.bundle import is_bundle, load_bundle

    if is_bundle(args.file):
        for flag, v in (
            ("--width", args.width),
            ("--height", args.height),
            ("--sort-events", args.sort_events or None),
        ):
            if v is not None:
                raise InputError(flag, "only applies to event files, not to a bundle")
        return load_bundle(args.file).summary()
    if args.window_us < 1:
        raise InputError("--window-us", "", expected=">= 1", got=args.window_us)
    # header only: does the file (or its clip.json) store the size?
    src = open_events(args.file, size_optional=True)
    stored = src.size_known
    if args.width is not None or args.height is not None:
        src = open_events(args.file, args.width, args.height)  # checks agreement / asks for both
    out: dict[str, Any] = {"kind": "events"}
    out.update(src.info(window_us=args.window_us, sort_events=args.sort_events))
    out["size_source"] = "stored" if stored else ("given" if src.size_known else "not stored")
    notes = []
    if not src.size_known:
        notes.append(NOT_STORED_NOTE)
    if not out["time_ordered"] and not args.sort_events:
        notes.append(UNORDERED_NOTE)
    if notes:
        out["note"] = "; ".join(notes)
    return out


def format_human(result: dict[str, Any]) -> str:
    if result.get("kind") == "bundle":
        return format_bundle(result)
    return format_events(result)


def _num(v: Any, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def format_events(result: dict[str, Any]) -> str:
    """Human summary of an event file's `info`."""
    dur = None
    if result["t_first_us"] is not None:
        dur = (result["t_last_us"] - result["t_first_us"]) / 1e6
    if result["width"] is None:
        size = "sensor size not stored"
    else:
        size = f"{result['width']}x{result['height']}"
        if result.get("size_source") == "given":
            size += " given"
    lines = [
        f"{result['path']} ({result['format']}, {size})",
        f"  events        {result['count']:,}",
        f"  time          {result['t_first_us']} .. {result['t_last_us']} us "
        f"({_num(dur, '.3f')} s)",
        f"  x, y range    {result['x_min']}..{result['x_max']}, "
        f"{result['y_min']}..{result['y_max']}",
        f"  rate mean     {_num(result['rate_mean_ev_per_s'], ',.0f')} ev/s",
        f"  rate p99      {_num(result['rate_p99_ev_per_s'], ',.0f')} ev/s "
        f"({result['rate_window_us'] / 1000:g} ms windows)",
        f"  ON fraction   {_num(result['on_fraction'], '.4f')}",
        f"  time order    {_order_line(result)}",
    ]
    if result.get("note"):
        lines.append(f"  note: {result['note']}")
    return "\n".join(lines)


def _order_line(result: dict[str, Any]) -> str:
    """``ordered`` or where the timestamps first go backwards (and how often)."""
    step = result.get("first_backwards")
    if step is None:
        return "ordered (non-decreasing timestamps)"
    i = step["index"]
    line = (
        f"NOT ordered: goes backwards at index {i} (t[{i - 1}] = {step['t_previous_us']} us "
        f"> t[{i}] = {step['t_us']} us), {result['backward_steps']:,} backward step(s)"
    )
    if result.get("sorted"):
        line += "; statistics of the events sorted by t (--sort-events)"
    return line


def format_bundle(r: dict[str, Any]) -> str:
    """Human summary of `Bundle.summary()`."""
    c = r["config"]
    sensor, image, graph = c.get("sensor", {}), c.get("image", {}), c.get("graph", {})
    lines = [
        f"{r['path']} (bundle v{r['format_version']}, verified: {len(r['files'])} files, "
        f"sha256 ok)",
        f"  config        {c.get('name')}: sensor {sensor.get('width')}x{sensor.get('height')}, "
        f"image {image.get('arch')} {image.get('input_width')}x{image.get('input_height')}, "
        f"graph widths {graph.get('widths')}",
    ]
    for name, f in r["files"].items():
        lines.append(
            f"  {name:13s} {f['precision'] or '-':5s} {f['size_bytes'] / 1e6:8.2f} MB  "
            f"sha256 {f['sha256'][:16]}"
        )
    lines.append(f"  total         {r['size_bytes'] / 1e6:.2f} MB")
    parity = r.get("parity") or {}
    if parity:
        lines.append(
            "  parity        "
            + ", ".join(f"{k} {_num(v, '.2e')}" for k, v in parity.items())
            + " (max abs error at export)"
        )
    macs = r.get("macs") or {}
    if macs:
        lines.append("  MACs          " + ", ".join(f"{k} {_num(v, ',')}" for k, v in macs.items()))
    prov = r["provenance"]
    src = prov.get("source") or {}
    what = ", ".join(f"{k} {v}" for k, v in src.items() if not isinstance(v, dict | list))
    lines.append(f"  provenance    created {prov.get('created') or '-'}; {what or 'source -'}")
    if isinstance(src.get("quantized_from"), dict):
        lines.append(f"  quantized     from {src['quantized_from'].get('bundle')}")
    tools = prov.get("tools") or {}
    if tools:
        lines.append("  tools         " + ", ".join(f"{k} {v}" for k, v in tools.items()))
    return "\n".join(lines)
