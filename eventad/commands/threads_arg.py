"""`--threads`: CPU threads of run and eval (graph kernels and onnxruntime sessions).

Shared by those commands (like providers.py): ``add_threads_argument`` adds the flag,
``apply_threads`` checks it, sets the graph kernels' count (runtime/core/threads.py) and returns the
onnxruntime intra-op count to give each session (None: onnxruntime's default, every core).
Results do not depend on the count (docs/threads.md).
"""

from __future__ import annotations

import argparse


def add_threads_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--threads",
        type=int,
        default=0,
        help="CPU threads of the graph kernels and of each onnxruntime session "
        "(default 0 = every core); results are identical for any count",
    )


def apply_threads(args: argparse.Namespace) -> int | None:
    """Validate ``args.threads``, set the graph kernels' count; the onnxruntime count or None."""
    from eventad.runtime.core.errors import InputError
    from eventad.runtime.core.threads import graph_threads

    n = getattr(args, "threads", 0) or 0
    if n < 0:
        raise InputError("--threads", "", expected=">= 0 (0 = every core)", got=n)
    graph_threads(n or None)
    return n or None
