"""The asynchronous runtime's cadence options, shared by `run`, `profile` and `bench budget`."""

from __future__ import annotations

import argparse

from eventad.runtime.core.errors import InputError


def add_cadence_arguments(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """--micro-batch-ms (stream time per graph update) and --head-rate-ms (head between frames)."""
    p.add_argument(
        "--micro-batch-ms",
        type=float,
        default=5.0,
        help="async: stream time per graph update, ms (default 5)",
    )
    p.add_argument(
        "--head-rate-ms",
        type=float,
        default=5.0,
        help="async: anomaly head between frames every this many ms "
        "(0 = at frames only; default 5)",
    )


def cadence(args: argparse.Namespace) -> tuple[float, float | None]:
    """(micro_batch_ms > 0, head_rate_ms > 0 or None for frames only), checked."""
    if not args.micro_batch_ms > 0:
        raise InputError("--micro-batch-ms", "", expected="> 0", got=args.micro_batch_ms)
    if not args.head_rate_ms >= 0:
        raise InputError(
            "--head-rate-ms", "", expected=">= 0 (0: frames only)", got=args.head_rate_ms
        )
    return float(args.micro_batch_ms), float(args.head_rate_ms) or None
