"""The two event files v2e writes: HDF5 and text.

- HDF5: one dataset ``events``, shape (N, 4), unsigned integers, columns [t_us, x, y, p] with
  p in {0, 1}. Read in row chunks. The sensor size comes from integer ``width``/``height``
  attributes (root or dataset) when present, else from the arguments.
- Text: one event per line, ``t_seconds x y p`` separated by whitespace, p in {0, 1} (-1 is
  accepted too); lines starting with ``#`` and blank lines are skipped. t is converted to
  integer microseconds with round(t * 1e6). Read in blocks of about 8 MiB.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.io.readers._h5 import h5_errors, open_h5, size_attrs
from eventad.runtime.io.readers.base import (
    U2_MAX,
    EventSource,
    bisect_time,
    pack_columns,
    resolve_size,
)

TEXT_BLOCK_BYTES = 8 << 20
T_MAX_S = 9.2e12  # keeps round(t * 1e6) within int64


class V2eH5Source(EventSource):
    """Events of a v2e HDF5 file (dataset ``events`` N x 4: t_us, x, y, p)."""

    format = "v2e-h5"

    def __init__(
        self,
        path: str | Path,
        width: int | None = None,
        height: int | None = None,
        *,
        chunk_events: int | None = None,
    ) -> None:
        import h5py

        path = Path(path)
        with open_h5(path) as f, h5_errors(path):
            ds = f.get("events")
            if not isinstance(ds, h5py.Dataset):
                raise InputError(
                    path,
                    "",
                    field="events",
                    expected="a dataset of shape (N, 4) [t_us, x, y, p] (v2e)",
                    got="missing" if ds is None else type(ds).__name__,
                )
            if ds.ndim != 2 or ds.shape[1] != 4 or ds.dtype.kind not in "iu":
                raise InputError(
                    path,
                    "",
                    field="events",
                    expected="an integer dataset of shape (N, 4) [t_us, x, y, p]",
                    got=f"dtype {ds.dtype}, shape {ds.shape}",
                )
            n = ds.shape[0]
            file_size = size_attrs(f, ds)
            dtype = str(ds.dtype)
        w, h = resolve_size(path, file_size, width, height)
        super().__init__(path, w, h, count=n, chunk_events=chunk_events, metadata={"dtype": dtype})

    def _raw_chunks(self, start_index: int = 0) -> Iterator[np.ndarray]:
        n = self.count or 0
        with open_h5(self.path) as f:
            with h5_errors(self.path):
                ds = f["events"]
            for a in range(start_index, n, self.chunk_events):
                b = min(a + self.chunk_events, n)
                with h5_errors(self.path, "events data"):
                    rows = ds[a:b]
                yield pack_columns(
                    self.path, rows[:, 1], rows[:, 2], rows[:, 0], rows[:, 3], first_index=a
                )

    def _seek_index(self, t_us: int) -> int | None:
        n = self.count or 0
        with open_h5(self.path) as f, h5_errors(self.path):
            ds = f["events"]
            return bisect_time(n, lambda i: int(ds[i, 0]), t_us)


class V2eTextSource(EventSource):
    """Events of a v2e text file (``t_seconds x y p`` per line), parsed block by block."""

    format = "v2e-txt"
    block_bytes = TEXT_BLOCK_BYTES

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
        w, h = resolve_size(path, None, width, height)
        super().__init__(path, w, h, count=None, chunk_events=chunk_events)
        if chunk_events is not None:  # ~26 bytes per line in v2e's output
            self.block_bytes = max(4096, min(TEXT_BLOCK_BYTES, 32 * self.chunk_events))

    def _blocks(self) -> Iterator[tuple[int, bytes]]:
        """(line number of the block's first line, whole lines) blocks of the file."""
        line_no = 1
        rest = b""
        try:
            with open(self.path, "rb") as fh:
                while True:
                    data = fh.read(self.block_bytes)
                    if not data:
                        break
                    data = rest + data
                    cut = data.rfind(b"\n") + 1
                    if cut == 0:
                        rest = data
                        if len(rest) > 64 * self.block_bytes:
                            raise InputError(
                                self.path,
                                f"line {line_no} too long",
                                expected="'t_seconds x y p' lines",
                            )
                        continue
                    block, rest = data[:cut], data[cut:]
                    yield line_no, block
                    line_no += block.count(b"\n")
        except OSError as exc:
            raise InputError(self.path, f"cannot read ({exc})") from None
        if rest:
            yield line_no, rest

    def _parse(self, line_no: int, block: bytes) -> np.ndarray:
        """(n, 4) float64 rows of one block of whole lines."""
        if b"#" in block or b"\n\n" in block or block[:1].isspace():
            lines = [
                ln for ln in block.splitlines() if ln.strip() and not ln.lstrip().startswith(b"#")
            ]
            block = b"\n".join(lines)
            n_lines = len(lines)
        else:
            n_lines = block.count(b"\n") + (0 if block.endswith(b"\n") else 1)
        tokens = block.split()
        if len(tokens) != 4 * n_lines:
            lines = block.splitlines()
            for k, ln in enumerate(lines):
                if len(ln.split()) != 4:
                    cut = k == len(lines) - 1 and not block.endswith(b"\n")  # the file's end
                    raise InputError(
                        self.path,
                        f"line near {line_no + k}"
                        + (": truncated (the file ends inside this line)" if cut else ""),
                        expected="4 values 't_seconds x y p'",
                        got=repr(ln[:60].decode("latin-1")),
                    )
            raise InputError(self.path, f"lines from {line_no}", expected="4 values per line")
        try:
            rows = np.array(tokens, dtype=np.float64).reshape(-1, 4)
        except ValueError as exc:
            raise InputError(
                self.path,
                f"lines from {line_no}: not a number ({exc})",
                expected="'t_seconds x y p'",
            ) from None
        if not np.isfinite(rows).all():
            i = int(np.flatnonzero(~np.isfinite(rows).all(axis=1))[0])
            raise InputError(
                self.path, f"lines from {line_no}: row {i} not finite", expected="finite numbers"
            )
        return rows

    def _raw_chunks(self, start_index: int = 0) -> Iterator[np.ndarray]:
        # no seek support: start_index is always 0 (time ranges are cut by the base class)
        index = 0
        for line_no, block in self._blocks():
            rows = self._parse(line_no, block)
            t_s = rows[:, 0]
            if np.abs(t_s).max(initial=0.0) > T_MAX_S:
                raise InputError(
                    self.path, f"lines from {line_no}", field="t", expected=f"|t| <= {T_MAX_S:g} s"
                )
            cols = []
            for j, name in ((1, "x"), (2, "y"), (3, "p")):
                c = rows[:, j]
                bad = np.flatnonzero((c != np.round(c)) | (c < -1) | (c > U2_MAX))
                if bad.size:
                    i = int(bad[0])
                    raise InputError(
                        self.path,
                        f"event {index + i}",
                        field=name,
                        expected="an integer" + (" 0..65535" if j < 3 else " 0/1"),
                        got=float(c[i]),
                    )
                cols.append(c.astype(np.int64))
            t = np.rint(t_s * 1e6).astype(np.int64)
            ev = pack_columns(self.path, cols[0], cols[1], t, cols[2], first_index=index)
            index += len(ev)
            yield ev
