"""Progress of long commands: tqdm bars and log lines on stderr, and wall time per stage.

Every long command (simulate, train, eval, quantize) reports through one `Progress`:

- ``bar(total, desc, unit)``: a tqdm bar on stderr (counts, rate, ETA), or a no-op bar when
  disabled (``--quiet``). stdout is never touched, so ``--json`` output stays one object.
- ``callback(desc, unit)``: the same bar behind the ``progress(done, total[, label])``
  callbacks of `evaluate_bundle`, `write_dataset` and `run_clip` (created at the first call,
  closed when ``done == total``).
- ``write(msg)``: a log line on stderr that does not break a running bar (``tqdm.write``).
- ``stage(name)``: a context manager adding the wall seconds of its body to ``elapsed[name]``.

On a terminal a bar redraws at most every 0.1 s and is cleared when done; redirected to a file
(no tty) at most every ``file_interval_s`` seconds (default 5), so logs stay short, and its
final line (count, elapsed time) is kept.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, TextIO

from tqdm import tqdm


class _NullBar:
    """What `Progress.bar` returns when progress is off: accepts tqdm's calls, prints nothing."""

    n = 0
    total = None

    def update(self, n: int = 1) -> None:
        self.n += n

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self) -> _NullBar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class Progress:
    """Progress on stderr (or ``stream``); ``enabled=False`` prints nothing (``--quiet``).

    ``elapsed``: stage name -> wall seconds, filled by `stage`.
    """

    enabled: bool = True
    stream: TextIO | None = None  # None: sys.stderr at the time of each call
    file_interval_s: float = 5.0
    elapsed: dict[str, float] = field(default_factory=dict)

    @classmethod
    def off(cls) -> Progress:
        """A Progress that prints nothing but still times stages."""
        return cls(enabled=False)

    @property
    def _out(self) -> TextIO:
        return self.stream if self.stream is not None else sys.stderr

    def bar(
        self, total: int | None, desc: str, unit: str = "it", *, leave: bool | None = None
    ) -> Any:
        """A tqdm bar of ``total`` steps on stderr (a silent stand-in when disabled).

        ``leave`` (default: not a terminal): keep the final line, so a log file shows every
        bar's final count and time; on a terminal finished bars are cleared.
        """
        if not self.enabled:
            return _NullBar()
        out = self._out
        tty = bool(getattr(out, "isatty", lambda: False)())
        return tqdm(
            total=total,
            desc=desc,
            unit=unit,
            file=out,
            leave=(not tty) if leave is None else leave,
            dynamic_ncols=tty,
            mininterval=0.1 if tty else self.file_interval_s,
        )

    def callback(self, desc: str, unit: str = "it") -> Callable[..., None]:
        """A ``progress(done, total, *label)`` callback driving one bar (see the module doc)."""
        state: dict[str, Any] = {"bar": None}

        def update(done: int, total: int, *label: object) -> None:
            b = state["bar"]
            if b is None:
                b = state["bar"] = self.bar(total, desc, unit)
            b.update(done - b.n)
            if label and label[0] is not None:
                b.set_postfix_str(str(label[0]), refresh=False)
            if done >= total:
                b.close()
                state["bar"] = None

        return update

    def write(self, msg: str) -> None:
        """One log line on stderr (between bar redraws), unless disabled."""
        if self.enabled:
            tqdm.write(msg, file=self._out)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Add the wall seconds of the ``with`` body to ``elapsed[name]`` (also on errors)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.elapsed[name] = round(self.elapsed.get(name, 0.0) + time.perf_counter() - t0, 3)


def from_args(args: Any) -> Progress:
    """The Progress of a CLI command: off with ``--quiet``, on otherwise (``--json`` too)."""
    return Progress(enabled=not getattr(args, "quiet", False))


class StageTimer:
    """Wall and CPU seconds per named part of a repeated computation, summed over calls
    (unrounded).

    A runtime that accepts one (``IncrementalGNN.timer``) wraps each part of its work in
    ``with timer.part(name):``; a benchmark reads ``seconds`` (wall) and ``cpu_seconds`` (the
    CPU time of the thread that ran the part, ``time.thread_time``: wall minus it is what the
    part spent off the CPU, waiting for a lock, another thread or the OS). ``parts``: names
    reported even when never entered (0.0). Parts run by different threads may share one
    timer; each name is entered by one thread at a time."""

    def __init__(self, parts: tuple[str, ...] = ()) -> None:
        self.seconds: dict[str, float] = dict.fromkeys(parts, 0.0)
        self.cpu_seconds: dict[str, float] = dict.fromkeys(parts, 0.0)

    @contextmanager
    def part(self, name: str) -> Iterator[None]:
        """Add the wall and the thread's CPU seconds of the ``with`` body to ``seconds[name]``
        and ``cpu_seconds[name]`` (also on errors)."""
        c0, t0 = time.thread_time(), time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0
            self.cpu_seconds[name] = self.cpu_seconds.get(name, 0.0) + time.thread_time() - c0
