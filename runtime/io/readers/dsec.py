"""DSEC ``events.h5`` (and EventAD's per-video copies of it).

Layout: datasets ``events/x`` (u2), ``events/y`` (u2), ``events/p`` (u1, 0/1), ``events/t``
(us, u4 or i8), ``t_offset`` (i8 scalar; absolute time = t + t_offset) and ``ms_to_idx``
(u8; ``ms_to_idx[k]`` = index of the first event with t >= 1000 k). Compressed with Blosc/zstd
(``hdf5plugin``). The sensor size is not stored by DSEC (640x480; EventAD's ``events_2x.h5`` is
downsampled to 320x240): pass it, unless the file has integer ``width``/``height`` attributes on
the root or on ``events`` (our writer adds them).

A folder is accepted too: the first of ``events/left/events_2x.h5``, ``events/left/events.h5``,
``events/events.h5``, ``events.h5`` below it (EventAD / DSEC per-sequence layouts).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.io.readers._h5 import filter_names, h5_errors, open_h5, size_attrs
from eventad.runtime.io.readers.base import EventSource, bisect_time, pack_columns, resolve_size

FOLDER_CANDIDATES = (
    "events/left/events_2x.h5",
    "events/left/events.h5",
    "events/events.h5",
    "events.h5",
)
SIZE_HINT = "DSEC recordings are 640x480, EventAD's events_2x.h5 320x240"
COLUMNS = ("x", "y", "p", "t")


def find_dsec_file(path: str | Path) -> Path:
    """``path`` itself when it is a file, else the first DSEC/EventAD candidate below it."""
    path = Path(path)
    if path.is_dir():
        for rel in FOLDER_CANDIDATES:
            if (path / rel).is_file():
                return path / rel
        raise InputError(
            path,
            "no DSEC events file in this folder",
            field="events",
            expected="one of " + ", ".join(FOLDER_CANDIDATES),
        )
    return path


def _scalar_int(f, name: str, path: Path) -> int | None:
    if name not in f:
        return None
    arr = np.asarray(f[name][()])
    if arr.size != 1 or arr.dtype.kind not in "iu":
        raise InputError(
            path,
            "",
            field=name,
            expected="an integer scalar (microseconds)",
            got=f"dtype {arr.dtype}, shape {arr.shape}",
        )
    return int(arr.reshape(()))


class DsecSource(EventSource):
    """Events of a DSEC-layout HDF5 file, read in chunks of ``chunk_events`` rows."""

    format = "dsec"

    def __init__(
        self,
        path: str | Path,
        width: int | None = None,
        height: int | None = None,
        *,
        chunk_events: int | None = None,
    ) -> None:
        import h5py

        path = find_dsec_file(path)
        with open_h5(path) as f, h5_errors(path):
            g = f.get("events")
            if not isinstance(g, h5py.Group):
                raise InputError(
                    path,
                    "",
                    field="events",
                    expected="a group with datasets x, y, p, t (DSEC layout)",
                    got="missing" if g is None else type(g).__name__,
                )
            lengths = {}
            dtypes = {}
            for name in COLUMNS:
                ds = g.get(name)
                if not isinstance(ds, h5py.Dataset):
                    raise InputError(
                        path,
                        "missing dataset",
                        field=f"events/{name}",
                        expected="a 1-D integer dataset",
                    )
                if ds.ndim != 1 or ds.dtype.kind not in "iub":
                    raise InputError(
                        path,
                        "",
                        field=f"events/{name}",
                        expected="a 1-D integer dataset",
                        got=f"dtype {ds.dtype}, shape {ds.shape}",
                    )
                lengths[name] = ds.shape[0]
                dtypes[name] = str(ds.dtype)
            if len(set(lengths.values())) != 1:
                raise InputError(
                    path,
                    "datasets of different lengths",
                    field="events",
                    expected="x, y, p, t of one length",
                    got=lengths,
                )
            n = lengths["x"]
            t_offset = _scalar_int(f, "t_offset", path) or 0
            ms = f.get("ms_to_idx")
            ms_len = None
            if ms is not None:
                if not isinstance(ms, h5py.Dataset) or ms.ndim != 1 or ms.dtype.kind not in "iu":
                    raise InputError(
                        path,
                        "",
                        field="ms_to_idx",
                        expected="a 1-D integer dataset",
                        got=getattr(ms, "dtype", ms),
                    )
                ms_len = ms.shape[0]
            file_size = size_attrs(f, g)
            filters = filter_names(g["t"])
        w, h = resolve_size(path, file_size, width, height, SIZE_HINT)
        super().__init__(
            path,
            w,
            h,
            count=n,
            chunk_events=chunk_events,
            metadata={
                "t_offset_us": t_offset,
                "ms_to_idx_len": ms_len,
                "dtypes": dtypes,
                "filters": filters,
            },
        )
        self.t_offset = t_offset

    def _raw_chunks(self, start_index: int = 0) -> Iterator[np.ndarray]:
        n = self.count or 0
        step = self.chunk_events
        with open_h5(self.path) as f:
            with h5_errors(self.path):
                cols = [f["events"][name] for name in COLUMNS]
            for a in range(start_index, n, step):
                b = min(a + step, n)
                with h5_errors(self.path, "events data"):
                    x, y, p, t = (ds[a:b] for ds in cols)
                yield pack_columns(self.path, x, y, t, p, first_index=a, t_add=self.t_offset)

    def _seek_index(self, t_us: int) -> int | None:
        """Start from ``ms_to_idx`` when it is consistent, else bisect events/t."""
        n = self.count or 0
        rel = t_us - self.t_offset
        if rel <= 0 or n == 0:
            return 0
        with open_h5(self.path) as f, h5_errors(self.path):
            t = f["events"]["t"]

            def t_at(i: int) -> int:
                return int(t[i])

            ms_len = self.metadata["ms_to_idx_len"]
            if ms_len:
                k = min(rel // 1000, ms_len - 1)
                idx = int(f["ms_to_idx"][k])
                # valid start: every event before idx is earlier than the requested time
                if 0 <= idx <= n and (idx == 0 or t_at(idx - 1) < rel):
                    return idx
            return bisect_time(n, t_at, rel)
