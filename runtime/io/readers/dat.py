"""Prophesee ``.dat`` files (DAT 2D / CD events).

Layout: ASCII header lines that begin with ``%``; then one byte event type and one byte event
size (must be 8); then 8-byte little-endian events: uint32 t (us), uint32 v with
x = v & 0x3FFF, y = (v >> 14) & 0x3FFF, p = (v >> 28) & 0xF (0 = OFF, 1 = ON).
The sensor size comes from the header (``% Width W`` and ``% Height H``, or ``% geometry WxH``)
when present, else from the arguments. The event-type byte is recorded in ``metadata`` and not
interpreted. Events are read in buffered blocks of ``chunk_events``; time seeks bisect the file.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.io.readers.base import EventSource, bisect_time, pack_columns, resolve_size

RAW_DTYPE = np.dtype([("t", "<u4"), ("v", "<u4")])
MAX_HEADER_BYTES = 1 << 20
_GEOMETRY = re.compile(r"^geometry\s+(\d+)\s*x\s*(\d+)\s*$", re.IGNORECASE)
_KEYVAL = re.compile(r"^(width|height)\s+(\S+)\s*$", re.IGNORECASE)


def parse_dat_header(path: Path) -> tuple[list[str], int, int, int]:
    """(header lines without '%', event type, event size, byte offset of the first event)."""
    lines: list[str] = []
    try:
        with open(path, "rb") as fh:
            while True:
                pos = fh.tell()
                if fh.read(1) != b"%":
                    fh.seek(pos)
                    break
                line = fh.readline()
                if fh.tell() > MAX_HEADER_BYTES:
                    raise InputError(
                        path,
                        "header too long",
                        field="header",
                        expected=f"'%' lines within {MAX_HEADER_BYTES} bytes",
                    )
                lines.append(line.decode("latin-1").strip())
            tail = fh.read(2)
            start = fh.tell()
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc})") from None
    if len(tail) < 2:
        raise InputError(
            path,
            "truncated after the header",
            field="event type/size",
            expected="2 bytes (event type, event size = 8)",
            got=f"{len(tail)} bytes",
        )
    return lines, tail[0], tail[1], start


def header_size(path: Path, lines: list[str]) -> tuple[int, int] | None:
    """(width, height) from '% Width' / '% Height' or '% geometry WxH' lines, else None."""
    found: dict[str, int] = {}
    for line in lines:
        m = _GEOMETRY.match(line)
        if m:
            found.setdefault("width", int(m.group(1)))
            found.setdefault("height", int(m.group(2)))
            continue
        m = _KEYVAL.match(line)
        if m:
            key = m.group(1).lower()
            try:
                found[key] = int(m.group(2))
            except ValueError:
                raise InputError(
                    path,
                    "",
                    field=f"header % {m.group(1)}",
                    expected="an integer",
                    got=m.group(2)[:40],
                ) from None
    if "width" in found and "height" in found:
        return found["width"], found["height"]
    return None


class DatSource(EventSource):
    """Events of a Prophesee ``.dat`` file."""

    format = "dat"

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
        lines, ev_type, ev_size, start = parse_dat_header(path)
        if ev_size != 8:
            raise InputError(
                path, "", field="event size", expected="8 bytes (CD events)", got=ev_size
            )
        nbytes = path.stat().st_size - start
        if nbytes % 8:
            raise InputError(
                path,
                f"truncated: {nbytes % 8} bytes after the last whole event",
                field="events",
                expected="a multiple of 8 bytes",
                got=nbytes,
            )
        w, h = resolve_size(path, header_size(path, lines), width, height)
        super().__init__(
            path,
            w,
            h,
            count=nbytes // 8,
            chunk_events=chunk_events,
            metadata={"event_type": ev_type, "header": lines[:50]},
        )
        self._start = start

    def _decode(self, raw: np.ndarray, first_index: int) -> np.ndarray:
        v = raw["v"]
        return pack_columns(
            self.path,
            v & 0x3FFF,
            (v >> 14) & 0x3FFF,
            raw["t"],
            (v >> 28) & 0xF,
            first_index=first_index,
        )

    def _raw_chunks(self, start_index: int = 0) -> Iterator[np.ndarray]:
        n = self.count or 0
        try:
            with open(self.path, "rb") as fh:
                fh.seek(self._start + 8 * start_index)
                index = start_index
                while index < n:
                    k = min(self.chunk_events, n - index)
                    buf = fh.read(8 * k)
                    if len(buf) != 8 * k:
                        raise InputError(
                            self.path,
                            "file shrank while reading",
                            field="events",
                            expected=f"{8 * k} bytes",
                            got=len(buf),
                        )
                    ev = self._decode(np.frombuffer(buf, dtype=RAW_DTYPE), index)
                    index += k
                    yield ev
        except OSError as exc:
            raise InputError(self.path, f"cannot read ({exc})") from None

    def _seek_index(self, t_us: int) -> int | None:
        try:
            with open(self.path, "rb") as fh:

                def t_at(i: int) -> int:
                    fh.seek(self._start + 8 * i)
                    return int(np.frombuffer(fh.read(4), dtype="<u4")[0])

                return bisect_time(self.count or 0, t_at, t_us)
        except OSError as exc:
            raise InputError(self.path, f"cannot read ({exc})") from None
