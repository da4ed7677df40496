"""NumPy structured arrays (``.npy``) and archives (``.npz``) with fields x, y, t, p.

Accepted: any integer dtype for x/y, integer t in microseconds (or float seconds when the field
is floating point), p as bool, {0, 1} or {-1, +1}. An ``.npz`` must hold one structured array
named ``events`` (or exactly one array besides ``sensor_size``). Loading never unpickles
(``allow_pickle=False``). ``write_npz(..., width=, height=)`` also stores ``sensor_size``
= [width, height] (int64), which `NpzSource` uses as the file's sensor size.

Streaming (`NpzSource`, `iter_npz`): the ``.npy`` header is parsed and the array data read in
chunks straight from the file or from the (stored or deflated) zip member, so memory stays at
one chunk.
"""

from __future__ import annotations

import tokenize
import warnings
import zipfile
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import (
    EVENT_DTYPE,
    polarity_to_signed,
    sort_by_time,
    validate_events,
)
from eventad.runtime.io.readers.base import EventSource, resolve_size

REQUIRED_FIELDS = ("x", "y", "t", "p")
SIZE_KEY = "sensor_size"
ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")  # a zip's first bytes (local header, empty zip)
# what np.load / zipfile / zlib raise on corrupt or truncated files
LOAD_ERRORS = (
    ValueError,
    OSError,
    EOFError,
    zipfile.BadZipFile,
    zlib.error,
    KeyError,
    NotImplementedError,
    RuntimeError,
    UnicodeDecodeError,
    SyntaxError,
    TypeError,
    tokenize.TokenError,
    MemoryError,
    OverflowError,
)


def to_event_array(arr: np.ndarray, source: str | Path, *, first_index: int = 0) -> np.ndarray:
    """Convert a structured array with fields x, y, t, p to EVENT_DTYPE (copying).

    ``first_index`` (streaming) is added to event indices in error messages."""
    names = arr.dtype.names or ()
    missing = [f for f in REQUIRED_FIELDS if f not in names]
    if missing:
        raise InputError(
            source,
            "",
            field=missing[0],
            expected="a structured array with fields x, y, t, p",
            got=f"fields {list(names)}",
        )
    out = np.empty(arr.shape[0], dtype=EVENT_DTYPE)
    for f in ("x", "y"):
        col = arr[f]
        if not np.issubdtype(col.dtype, np.integer):
            raise InputError(source, "", field=f, expected="integer pixels", got=col.dtype)
        if col.size and (col.min() < 0 or col.max() > np.iinfo(np.uint16).max):
            raise InputError(
                source, "", field=f, expected="0..65535", got=f"{col.min()}..{col.max()}"
            )
        out[f] = col
    t = arr["t"]
    if np.issubdtype(t.dtype, np.floating):
        if t.size and not (np.isfinite(t).all() and np.abs(t).max() <= 9.2e12):
            raise InputError(
                source,
                "",
                field="t",
                expected="finite seconds within int64 us",
                got=f"{t.min()}..{t.max()}",
            )
        out["t"] = np.round(t * 1e6).astype(np.int64)
    elif np.issubdtype(t.dtype, np.integer):
        if t.dtype == np.uint64 and t.size and int(t.max()) > np.iinfo(np.int64).max:
            raise InputError(
                source, "", field="t", expected="timestamps below 2**63 us", got=int(t.max())
            )
        out["t"] = t
    else:
        raise InputError(source, "", field="t", expected="integer microseconds", got=t.dtype)
    p = arr["p"]
    if p.dtype != bool and not np.issubdtype(p.dtype, np.integer):
        raise InputError(source, "", field="p", expected="bool or integer polarity", got=p.dtype)
    if p.dtype != bool and p.size:
        bad = np.flatnonzero((p != 0) & (p != 1) & (p != -1))
        if bad.size:
            raise InputError(
                source,
                f"event {first_index + int(bad[0])}",
                field="p",
                expected="0/1 or -1/+1",
                got=int(p[bad[0]]),
            )
    out["p"] = polarity_to_signed(p)
    return out


def _starts_like_zip(path: Path) -> bool:
    """Whether ``path`` begins with a zip signature (an .npz), whole or not."""
    try:
        with open(path, "rb") as fh:
            return fh.read(4) in ZIP_MAGICS
    except OSError:
        return False


def zip_error(path: Path, detail: object) -> InputError:
    """The InputError of an .npz whose zip structure is cut short or damaged."""
    return InputError(path, f"truncated or corrupt zip archive (.npz): {detail}")


def _missing_directory(path: Path) -> InputError:
    """`zip_error` for a file that starts like a zip but has no central directory."""
    size = path.stat().st_size
    detail = f"no zip central directory at the end of its {size:,} bytes (cut short?)"
    return zip_error(path, detail)


def _pick_key(path: Path, keys: list[str]) -> str:
    if "events" in keys:
        return "events"
    rest = [k for k in keys if k != SIZE_KEY]
    if len(rest) == 1:
        return rest[0]
    raise InputError(
        path, "", field="events", expected="an array named 'events'", got=f"arrays {keys}"
    )


def load_npy(path: str | Path) -> np.ndarray:
    """One array from a ``.npy`` file (never unpickles); InputError if missing, corrupt or npz."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        arr = np.load(path, allow_pickle=False)
    except LOAD_ERRORS as exc:
        raise InputError(path, f"not a readable .npy file ({exc})") from None
    if not isinstance(arr, np.ndarray):
        raise InputError(path, "", expected="a .npy array", got="an .npz archive")
    return arr


def read_npz(path: str | Path, width: int, height: int, *, sort_events: bool = False) -> np.ndarray:
    """Read all events of a ``.npy``/``.npz`` file, validated against a width x height sensor.

    Timestamps that go backwards are an InputError, unless ``sort_events`` (a stable sort)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        loaded = np.load(path, allow_pickle=False)
    except LOAD_ERRORS as exc:
        if _starts_like_zip(path):
            if not zipfile.is_zipfile(path):
                raise _missing_directory(path) from None
            raise zip_error(path, exc) from None
        raise InputError(path, f"not a readable .npy/.npz file ({exc})") from None
    if isinstance(loaded, np.lib.npyio.NpzFile):
        with loaded:
            key = _pick_key(path, list(loaded.keys()))
            try:
                arr = loaded[key]
            except LOAD_ERRORS as exc:
                raise zip_error(path, f"member {key}.npy: {exc}") from None
    else:
        arr = loaded
    if arr.ndim != 1:
        raise InputError(
            path, "", field="events", expected="a 1-D structured array", got=f"shape {arr.shape}"
        )
    events = to_event_array(arr, path)
    if sort_events:
        events = sort_by_time(events)
    return validate_events(events, width, height, path)


def _read_header(path: Path, fh: IO[bytes]) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) of the .npy stream ``fh``, positioned at the data afterwards."""
    fmt = np.lib.format
    try:
        with warnings.catch_warnings():
            # a corrupt header can hold escapes that Python's literal parser warns about
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.simplefilter("ignore", SyntaxWarning)
            version = fmt.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = fmt.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, fortran, dtype = fmt.read_array_header_2_0(fh)
            else:
                raise InputError(path, "", field="npy version", expected="1.0 or 2.0", got=version)
    except InputError:
        raise
    except LOAD_ERRORS as exc:
        raise InputError(path, f"not a readable .npy header ({exc})") from None
    if dtype.hasobject:
        raise InputError(
            path,
            "",
            field="events",
            expected="a plain structured array",
            got="an object dtype (would need pickle)",
        )
    if len(shape) != 1:
        raise InputError(
            path, "", field="events", expected="a 1-D structured array", got=f"shape {shape}"
        )
    return shape, dtype


class NpzSource(EventSource):
    """Events of a ``.npy`` file or of the ``events`` member of an ``.npz``, streamed."""

    format = "npz"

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
        self.path = path
        self._member: str | None = None
        file_size = None
        try:
            is_zip = zipfile.is_zipfile(path)
        except OSError as exc:
            raise InputError(path, f"cannot read ({exc})") from None
        if not is_zip and _starts_like_zip(path):
            raise _missing_directory(path)
        if is_zip:
            try:
                with zipfile.ZipFile(path) as zf:
                    names = [n[:-4] for n in zf.namelist() if n.endswith(".npy")]
                    self._member = _pick_key(path, names) + ".npy"
                    if SIZE_KEY in names and self._member != SIZE_KEY + ".npy":
                        file_size = self._size_member(zf)
            except InputError:
                raise
            except LOAD_ERRORS as exc:
                raise zip_error(path, exc) from None
        with self._open() as fh:
            shape, dtype = _read_header(path, fh)
            header_end = fh.tell()
        data_bytes = self._stored_size() - header_end
        if data_bytes < shape[0] * dtype.itemsize:
            have = data_bytes // dtype.itemsize
            raise InputError(
                path,
                f"truncated: the array data holds {have:,} of the {shape[0]:,} events its "
                "header declares",
                field="events",
                expected=f"{shape[0]} x {dtype.itemsize} = {shape[0] * dtype.itemsize} bytes",
                got=f"{data_bytes} bytes",
            )
        if data_bytes != shape[0] * dtype.itemsize:
            raise InputError(
                path,
                "array data does not match its header",
                field="events",
                expected=f"{shape[0]} x {dtype.itemsize} = {shape[0] * dtype.itemsize} bytes",
                got=f"{data_bytes} bytes",
            )
        names = dtype.names or ()
        missing = [f for f in REQUIRED_FIELDS if f not in names]
        if missing:
            raise InputError(
                path,
                "",
                field=missing[0],
                expected="a structured array with fields x, y, t, p",
                got=f"dtype {dtype}",
            )
        self._dtype = dtype
        w, h = resolve_size(path, file_size, width, height)
        super().__init__(
            path,
            w,
            h,
            count=int(shape[0]),
            chunk_events=chunk_events,
            metadata={"dtype": str(dtype), "member": self._member},
        )

    def _stored_size(self) -> int:
        """Bytes of the .npy stream (the file, or the zip member uncompressed)."""
        try:
            if self._member is None:
                return self.path.stat().st_size
            with zipfile.ZipFile(self.path) as zf:
                return zf.getinfo(self._member).file_size
        except LOAD_ERRORS as exc:
            raise InputError(self.path, f"cannot read ({exc})") from None

    def _size_member(self, zf: zipfile.ZipFile) -> tuple[int, int]:
        with zf.open(SIZE_KEY + ".npy") as fh:
            arr = np.lib.format.read_array(fh, allow_pickle=False)
        if arr.shape != (2,) or arr.dtype.kind not in "iu":
            raise InputError(
                self.path,
                "",
                field=SIZE_KEY,
                expected="[width, height] integers",
                got=f"dtype {arr.dtype}, shape {arr.shape}",
            )
        return int(arr[0]), int(arr[1])

    def _open(self) -> Any:
        """A context manager over a binary stream positioned at the .npy magic."""
        import contextlib

        @contextlib.contextmanager
        def cm() -> Iterator[IO[bytes]]:
            try:
                if self._member is None:
                    fh = open(self.path, "rb")  # noqa: SIM115 (closed below)
                    zf = None
                else:
                    zf = zipfile.ZipFile(self.path)
                    fh = zf.open(self._member)
            except LOAD_ERRORS as exc:
                raise InputError(self.path, f"cannot open ({exc})") from None
            try:
                yield fh
            finally:
                fh.close()
                if zf is not None:
                    zf.close()

        return cm()

    def _raw_chunks(self, start_index: int = 0) -> Iterator[np.ndarray]:
        n = self.count or 0
        size = self._dtype.itemsize
        with self._open() as fh:
            _read_header(self.path, fh)
            index = 0
            while index < n:
                k = min(self.chunk_events, n - index)
                try:
                    buf = fh.read(k * size)
                except LOAD_ERRORS as exc:
                    if self._member is not None:  # a bad CRC, a cut deflate stream
                        raise zip_error(self.path, f"member {self._member}: {exc}") from None
                    raise InputError(
                        self.path, f"corrupt array data ({exc})", field="events"
                    ) from None
                if len(buf) != k * size:
                    raise InputError(
                        self.path,
                        f"truncated at event {index + len(buf) // size}",
                        field="events",
                        expected=f"{n} events",
                    )
                if index + k > start_index:
                    raw = np.frombuffer(buf, dtype=self._dtype)[max(0, start_index - index) :]
                    yield to_event_array(raw, self.path, first_index=max(index, start_index))
                index += k


def write_npz(
    path: str | Path, events: np.ndarray, *, width: int | None = None, height: int | None = None
) -> None:
    """Write events (EVENT_DTYPE) to ``path`` as ``.npz`` with one array ``events``, atomically.

    With ``width`` and ``height`` the sensor size is stored too (array ``sensor_size``)."""
    from eventad.runtime.core.atomic import atomic_path

    if events.dtype != EVENT_DTYPE:
        raise InputError(path, "", field="events", expected=str(EVENT_DTYPE), got=events.dtype)
    arrays = {"events": events}
    if width is not None and height is not None:
        arrays[SIZE_KEY] = np.array([width, height], dtype=np.int64)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
