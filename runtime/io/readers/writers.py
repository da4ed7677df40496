"""Streaming event writers: DSEC-layout HDF5 and ``.npz``, each written atomically.

Both take EVENT_DTYPE chunks in time order through ``write(events)`` and publish the file at
its final path only when the ``with`` block ends without error (temp file + rename).

DSEC layout written (readable by DSEC's own tools and by `DsecSource`):
  events/x u2, events/y u2, events/p u1 (0 = OFF, 1 = ON), events/t i8 (us, relative),
  t_offset i8 = the first event's t (absolute t = events/t + t_offset),
  ms_to_idx u8 [K + 1], K = floor(t_last_rel / 1000): ms_to_idx[k] = first index with
  t_rel >= 1000 k; root attributes width, height (ints) when given.
Compression: Blosc with zstd (level 5) and byte shuffle (``hdf5plugin``), chunks of 2^18 rows.
``.npz``: one member ``events.npy`` (EVENT_DTYPE) plus ``sensor_size`` when the size is known;
the data goes to a temporary raw file first, so memory stays at one chunk.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import zipfile
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from eventad.runtime.core.atomic import atomic_path
from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import EVENT_DTYPE, check_time_order

H5_CHUNK_ROWS = 1 << 18
MS_CHUNK_ROWS = 1 << 16
WRITE_SUFFIXES = {".h5": "dsec", ".hdf5": "dsec", ".npz": "npz"}


class _Writer:
    """Shared checks (dtype, time order, sensor bounds) and the context-manager protocol."""

    def __init__(self, path: str | Path, width: int | None, height: int | None) -> None:
        self.path = Path(path)
        self.width = width
        self.height = height
        self.count = 0
        self.t_last: int | None = None
        self._atomic = atomic_path(self.path)
        self.tmp = self._atomic.__enter__()
        self._closed = False
        try:
            self._open()
        except BaseException as exc:
            self._atomic.__exit__(type(exc), exc, exc.__traceback__)
            raise

    def _open(self) -> None:
        raise NotImplementedError

    def _check(self, ev: np.ndarray) -> None:
        if not isinstance(ev, np.ndarray) or ev.dtype != EVENT_DTYPE:
            raise InputError(
                self.path,
                "",
                field="events",
                expected=str(EVENT_DTYPE),
                got=getattr(ev, "dtype", type(ev).__name__),
            )
        if len(ev) == 0:
            return
        check_time_order(
            ev["t"], self.path, first_index=self.count, t_previous=self.t_last, hint=None
        )
        for name, lim in (("x", self.width), ("y", self.height)):
            if lim is not None and int(ev[name].max()) >= lim:
                raise InputError(
                    self.path, "", field=name, expected=f"< {lim}", got=int(ev[name].max())
                )
        if not np.all((ev["p"] == 1) | (ev["p"] == -1)):
            raise InputError(self.path, "", field="p", expected="-1 or +1")

    def write(self, ev: np.ndarray) -> None:
        """Append one time-ordered EVENT_DTYPE chunk."""
        self._check(ev)
        if len(ev):
            self._write(ev)
            self.count += len(ev)
            self.t_last = int(ev["t"][-1])

    def _write(self, ev: np.ndarray) -> None:
        raise NotImplementedError

    def _finish(self) -> None:
        raise NotImplementedError

    def _abort(self) -> None:
        pass

    def close(self, ok: bool = True) -> None:
        """Finish and publish the file (``ok``), or discard it."""
        if self._closed:
            return
        self._closed = True
        if ok:
            try:
                self._finish()
            except BaseException as exc:
                self._abort()
                self._atomic.__exit__(type(exc), exc, exc.__traceback__)
                raise
            self._atomic.__exit__(None, None, None)
        else:
            self._abort()
            err = RuntimeError("aborted")
            self._atomic.__exit__(RuntimeError, err, None)

    def __enter__(self) -> _Writer:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close(ok=et is None)


class _Appender:
    """Appends to a resizable 1-D dataset in whole chunks (a pending tail < one chunk is kept in
    memory), so HDF5 never re-reads a partly written chunk and needs no chunk cache."""

    def __init__(self, ds: Any, chunk_rows: int) -> None:
        self.ds = ds
        self.chunk_rows = chunk_rows
        self.pending: list[np.ndarray] = []
        self.n_pending = 0

    def append(self, data: np.ndarray) -> None:
        self.pending.append(np.asarray(data, dtype=self.ds.dtype))
        self.n_pending += len(data)
        if self.n_pending >= self.chunk_rows:
            self._flush(self.n_pending - self.n_pending % self.chunk_rows)

    def close(self) -> None:
        self._flush(self.n_pending)

    def _flush(self, rows: int) -> None:
        if rows == 0:
            return
        buf = np.concatenate(self.pending) if len(self.pending) > 1 else self.pending[0]
        n0 = self.ds.shape[0]
        self.ds.resize((n0 + rows,))
        self.ds[n0:] = buf[:rows]
        rest = buf[rows:]
        self.pending = [rest] if len(rest) else []
        self.n_pending = len(rest)


class DsecWriter(_Writer):
    """Append events to a DSEC-layout HDF5 file (see the module docstring)."""

    def __init__(
        self,
        path: str | Path,
        width: int | None = None,
        height: int | None = None,
        *,
        clevel: int = 5,
    ) -> None:
        self.clevel = clevel
        super().__init__(path, width, height)

    def _open(self) -> None:
        import h5py
        import hdf5plugin

        width, height = self.width, self.height
        # whole-chunk writes only (see _Appender): no chunk cache, so memory stays flat
        self._f = h5py.File(self.tmp, "w", rdcc_nbytes=0)
        comp = hdf5plugin.Blosc(cname="zstd", clevel=self.clevel, shuffle=hdf5plugin.Blosc.SHUFFLE)
        g = self._f.create_group("events")
        self._cols = {
            name: _Appender(
                g.create_dataset(
                    name, shape=(0,), maxshape=(None,), dtype=dt, chunks=(H5_CHUNK_ROWS,), **comp
                ),
                H5_CHUNK_ROWS,
            )
            for name, dt in (("x", "<u2"), ("y", "<u2"), ("p", "u1"), ("t", "<i8"))
        }
        self._ms = _Appender(
            self._f.create_dataset(
                "ms_to_idx",
                shape=(0,),
                maxshape=(None,),
                dtype="<u8",
                chunks=(MS_CHUNK_ROWS,),
                **comp,
            ),
            MS_CHUNK_ROWS,
        )
        self.t_offset: int | None = None
        self._next_ms = 0
        if width is not None and height is not None:
            self._f.attrs["width"] = int(width)
            self._f.attrs["height"] = int(height)

    def _write(self, ev: np.ndarray) -> None:
        if self.t_offset is None:
            self.t_offset = int(ev["t"][0])
        t_rel = ev["t"] - self.t_offset
        self._cols["x"].append(ev["x"])
        self._cols["y"].append(ev["y"])
        self._cols["p"].append((ev["p"] > 0).astype(np.uint8))
        self._cols["t"].append(t_rel)
        last_ms = int(t_rel[-1]) // 1000
        # ms_to_idx[k] for every new millisecond up to this chunk's last, in bounded pieces
        while self._next_ms <= last_ms:
            stop = min(last_ms + 1, self._next_ms + MS_CHUNK_ROWS)
            ks = np.arange(self._next_ms, stop, dtype=np.int64)
            self._ms.append(self.count + np.searchsorted(t_rel, ks * 1000, "left"))
            self._next_ms = stop

    def _finish(self) -> None:
        for a in (*self._cols.values(), self._ms):
            a.close()
        self._f.create_dataset("t_offset", data=np.int64(self.t_offset or 0))
        self._f.close()

    def _abort(self) -> None:
        # already failing; the temp file is removed anyway
        with contextlib.suppress(Exception):
            self._f.close()


class NpzWriter(_Writer):
    """Append events to an ``.npz`` (one ``events`` array), via a temporary raw file."""

    def _open(self) -> None:
        fd, raw = tempfile.mkstemp(
            prefix=f".{self.path.name}.", suffix=".raw", dir=self.path.parent
        )
        self._raw_path = Path(raw)
        self._raw = os.fdopen(fd, "wb")

    def _write(self, ev: np.ndarray) -> None:
        self._raw.write(np.ascontiguousarray(ev).tobytes())

    def _finish(self) -> None:
        self._raw.close()
        try:
            with zipfile.ZipFile(self.tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
                with zf.open("events.npy", "w", force_zip64=True) as fh:
                    np.lib.format.write_array_header_1_0(
                        fh,
                        {
                            "descr": np.lib.format.dtype_to_descr(EVENT_DTYPE),
                            "fortran_order": False,
                            "shape": (self.count,),
                        },
                    )
                    with open(self._raw_path, "rb") as src:
                        while block := src.read(8 << 20):
                            fh.write(block)
                if self.width is not None and self.height is not None:
                    with zf.open("sensor_size.npy", "w") as fh:
                        np.lib.format.write_array(
                            fh, np.array([self.width, self.height], dtype=np.int64)
                        )
        finally:
            self._raw_path.unlink(missing_ok=True)

    def _abort(self) -> None:
        self._raw.close()
        self._raw_path.unlink(missing_ok=True)


def open_writer(
    path: str | Path, width: int | None = None, height: int | None = None
) -> DsecWriter | NpzWriter:
    """A streaming writer chosen by the suffix of ``path``: .h5/.hdf5 (DSEC layout) or .npz."""
    path = Path(path)
    kind = WRITE_SUFFIXES.get(path.suffix.lower())
    if kind is None:
        raise InputError(
            path,
            "",
            field="output suffix",
            expected=" or ".join(sorted(WRITE_SUFFIXES)),
            got=path.suffix or "none",
        )
    if kind == "dsec":
        return DsecWriter(path, width, height)
    return NpzWriter(path, width, height)


def write_dsec(
    path: str | Path, events: np.ndarray, width: int | None = None, height: int | None = None
) -> None:
    """Write EVENT_DTYPE events to ``path`` in the DSEC layout, atomically."""
    with DsecWriter(path, width, height) as w:
        for a in range(0, max(len(events), 1), H5_CHUNK_ROWS):
            w.write(events[a : a + H5_CHUNK_ROWS])
