"""Event, frame and annotation readers. Each yields/returns the project's own types:
events as ``EVENT_DTYPE`` arrays (eventad.runtime.core.events), errors as ``InputError``.

Entry points: `open_events(path, width=None, height=None) -> EventSource` (format detection,
streamed slices, read_all, info) and `open_writer(path, width, height)` (.h5 DSEC layout or
.npz). Per-format functions live in the modules: dsec, v2e, dat, aedat4, npz. docs/readers.md
describes the formats and layouts.
"""

from eventad.runtime.io.readers.base import EventSource
from eventad.runtime.io.readers.source import FORMATS, detect_format, open_events
from eventad.runtime.io.readers.writers import DsecWriter, NpzWriter, open_writer, write_dsec

__all__ = [
    "FORMATS",
    "DsecWriter",
    "EventSource",
    "NpzWriter",
    "detect_format",
    "open_events",
    "open_writer",
    "write_dsec",
]
