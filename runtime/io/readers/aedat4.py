"""AEDAT4 files (iniVation DV) through the ``aedat`` package (Rust decoder, optional extra).

The container holds typed packets of several streams; this reader takes the first stream of
type ``events`` (its width/height come from the file's stream description), skips frames, IMU
and triggers, and merges consecutive event packets into chunks of about ``chunk_events``.
Packet events are t (u8, us), x, y (u2), on (bool) -> EVENT_DTYPE with p = +1 for on.
Why ``aedat`` and not ``dv-processing``: docs/readers.md.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from eventad.runtime.core.errors import InputError, require_module
from eventad.runtime.io.readers.base import EventSource, pack_columns, resolve_size

EXTRA = "aedat4"
MAGIC = b"#!AER-DAT4.0\r\n"


def check_header(path: Path) -> None:
    """Validate the AEDAT4 file header before the decoder sees it.

    Layout (AEDAT 4.0): the magic line, a uint32 byte size, then that many bytes of a
    FlatBuffers ``IOHeader`` table (compression i32, dataTablePosition i64, infoNode string:
    the XML stream description). ``aedat`` aborts the whole process (a panic across the FFI
    boundary) on an infoNode that is not UTF-8, so the header's offsets and that string are
    checked here and turned into an InputError.
    """
    import struct

    try:
        with open(path, "rb") as fh:
            head = fh.read(len(MAGIC) + 4)
            if head[: len(MAGIC)] != MAGIC or len(head) < len(MAGIC) + 4:
                raise InputError(
                    path, "", field="magic", expected=repr(MAGIC), got=repr(head[: len(MAGIC)])
                )
            (size,) = struct.unpack("<I", head[len(MAGIC) :])
            buf = fh.read(size)
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc})") from None

    def bad(what: str) -> InputError:
        return InputError(path, f"corrupt AEDAT4 header ({what})", field="IOHeader")

    def u32(off: int) -> int:
        if not 0 <= off <= len(buf) - 4:
            raise bad("offset outside the header")
        return struct.unpack_from("<I", buf, off)[0]

    if len(buf) < size:
        raise InputError(
            path, f"truncated AEDAT4 header ({len(buf)} of {size} bytes)", field="IOHeader"
        )
    if size < 8:
        raise bad(f"{size} bytes")
    table = u32(0)
    vtable = table - struct.unpack_from("<i", buf, table)[0] if table <= len(buf) - 4 else -1
    if not 0 <= vtable <= len(buf) - 4:
        raise bad("vtable outside the header")
    vt_size = struct.unpack_from("<H", buf, vtable)[0]
    field_slot = vtable + 4 + 2 * 2  # the third field: infoNode
    if vt_size < 4 + 2 * 3 or field_slot + 2 > len(buf):
        return  # no infoNode
    rel = struct.unpack_from("<H", buf, field_slot)[0]
    if rel == 0:
        return
    at = table + rel
    start = at + u32(at)
    length = u32(start)
    if start + 4 + length > len(buf):
        raise bad("infoNode string outside the header")
    try:
        buf[start + 4 : start + 4 + length].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise bad(f"infoNode is not UTF-8: {exc}") from None


def _decoder(path: Path) -> Any:
    aedat = require_module("aedat", EXTRA)
    check_header(path)
    try:
        return aedat.Decoder(str(path))
    except (KeyboardInterrupt, SystemExit, GeneratorExit, MemoryError):
        raise
    except BaseException as exc:  # the Rust side raises RuntimeError, or panics
        raise InputError(path, f"not a readable AEDAT4 file ({exc})") from None


def _next(path: Path, it: Any) -> Any:
    try:
        return next(it)
    except StopIteration:
        return None
    except (KeyboardInterrupt, SystemExit, GeneratorExit, MemoryError):
        raise
    except BaseException as exc:
        raise InputError(path, f"corrupt or truncated AEDAT4 packet ({exc})") from None


class Aedat4Source(EventSource):
    """Events of the first event stream of an AEDAT4 file."""

    format = "aedat4"

    def __init__(
        self,
        path: str | Path,
        width: int | None = None,
        height: int | None = None,
        *,
        chunk_events: int | None = None,
    ) -> None:
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "no such file")
        dec = _decoder(path)
        try:
            streams = dict(dec.id_to_stream())
        except (KeyboardInterrupt, SystemExit, GeneratorExit, MemoryError):
            raise
        except BaseException as exc:
            raise InputError(path, f"unreadable stream table ({exc})") from None
        event_ids = sorted(k for k, v in streams.items() if v.get("type") == "events")
        if not event_ids:
            raise InputError(
                path,
                "no event stream",
                field="streams",
                expected="a stream of type 'events'",
                got=[v.get("type") for v in streams.values()],
            )
        self.stream_id = event_ids[0]
        desc = streams[self.stream_id]
        size = None
        if isinstance(desc.get("width"), int) and isinstance(desc.get("height"), int):
            size = (desc["width"], desc["height"])
        w, h = resolve_size(path, size, width, height)
        super().__init__(
            path,
            w,
            h,
            count=None,
            chunk_events=chunk_events,
            metadata={
                "stream_id": self.stream_id,
                "streams": {str(k): v.get("type") for k, v in streams.items()},
            },
        )

    def _packets(self) -> Iterator[np.ndarray]:
        it = iter(_decoder(self.path))
        while True:
            packet = _next(self.path, it)
            if packet is None:
                return
            if packet.get("stream_id") == self.stream_id and "events" in packet:
                yield packet["events"]

    def _raw_chunks(self, start_index: int = 0) -> Iterator[np.ndarray]:
        # no seek support: start_index is always 0 (time ranges are cut by the base class)
        parts: list[np.ndarray] = []
        have = 0
        index = 0  # of the first event in parts
        for ev in self._packets():
            names = ev.dtype.names or ()
            if not {"t", "x", "y", "on"} <= set(names):
                raise InputError(
                    self.path, "", field="events", expected="fields t, x, y, on", got=list(names)
                )
            parts.append(ev)
            have += len(ev)
            if have >= self.chunk_events:
                yield self._pack(parts, index)
                index += have
                parts, have = [], 0
        if parts:
            yield self._pack(parts, index)

    def _pack(self, parts: list[np.ndarray], index: int) -> np.ndarray:
        ev = parts[0] if len(parts) == 1 else np.concatenate(parts)
        return pack_columns(self.path, ev["x"], ev["y"], ev["t"], ev["on"], first_index=index)
