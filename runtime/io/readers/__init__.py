"""Event, frame and annotation readers. Each yields/returns the project's own types:
events as ``EVENT_DTYPE`` arrays (eventad.runtime.core.events), errors as ``InputError``.

Entry points: `open_events(path, width=None, height=None) -> EventSource` (format detection,
streamed slices, read_all, info) and `open_writer(path, width, height)` (.h5 DSEC layout or
.npz). `read_events` / `iter_events(path, format, ...)` read a file of a known format through
the one registry `SOURCES` (format -> reader class in the modules dsec, v2e, dat, aedat4, npz).
docs/readers.md describes the formats and layouts.
"""

from eventad.runtime.io.readers.base import EventSource
from eventad.runtime.io.readers.source import (
    FORMATS,
    SOURCES,
    detect_format,
    iter_events,
    open_events,
    read_events,
)
from eventad.runtime.io.readers.writers import DsecWriter, NpzWriter, open_writer, write_dsec

__all__ = [
    "FORMATS",
    "DsecWriter",
    "EventSource",
    "NpzWriter",
    "SOURCES",
    "detect_format",
    "iter_events",
    "open_events",
    "open_writer",
    "read_events",
    "write_dsec",
]
