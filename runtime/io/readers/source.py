"""`open_events`: pick the reader for a path by its suffix, contents and folder layout.

Files: ``.h5/.hdf5/.hdf`` (DSEC group ``events`` -> dsec; dataset ``events`` N x 4 -> v2e-h5),
``.dat`` (Prophesee), ``.txt``/``.csv`` (v2e text), ``.aedat4``, ``.npz``/``.npy``. Unknown
suffixes are sniffed by their first bytes (HDF5, zip, npy, AEDAT4 magic; ``%`` -> dat).
Folders: a simulated clip (``clip.json`` + ``events.npz``; the sensor size comes from
clip.json) or an EventAD/DSEC sequence (``events/left/events_2x.h5`` etc.).
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.io.readers.base import SIZE_OPTIONAL, EventSource

# The one table of event-file formats: format -> (module, its EventSource class), imported on
# first use (a reader's optional dependency, e.g. aedat, is only needed for its own format).
SOURCES: dict[str, tuple[str, str]] = {
    "dsec": ("eventad.runtime.io.readers.dsec", "DsecSource"),
    "v2e-h5": ("eventad.runtime.io.readers.v2e", "V2eH5Source"),
    "v2e-txt": ("eventad.runtime.io.readers.v2e", "V2eTextSource"),
    "dat": ("eventad.runtime.io.readers.dat", "DatSource"),
    "aedat4": ("eventad.runtime.io.readers.aedat4", "Aedat4Source"),
    "npz": ("eventad.runtime.io.readers.npz", "NpzSource"),
}
FORMATS = tuple(SOURCES)
_SUFFIX = {
    ".dat": "dat",
    ".txt": "v2e-txt",
    ".csv": "v2e-txt",
    ".aedat4": "aedat4",
    ".npz": "npz",
    ".npy": "npz",
}
_H5_SUFFIXES = (".h5", ".hdf5", ".hdf")
_MAGIC = (
    (b"\x89HDF\r\n\x1a\n", "h5"),
    (b"PK\x03\x04", "npz"),
    (b"PK\x05\x06", "npz"),
    (b"\x93NUMPY", "npz"),
    (b"#!AER-DAT4", "aedat4"),
    (b"%", "dat"),
)


def _h5_kind(path: Path) -> str:
    import h5py

    from eventad.runtime.io.readers._h5 import h5_errors, open_h5

    with open_h5(path) as f, h5_errors(path):
        obj = f.get("events")
        if isinstance(obj, h5py.Group):
            return "dsec"
        if isinstance(obj, h5py.Dataset):
            return "v2e-h5"
    raise InputError(
        path,
        "no events in this HDF5 file",
        field="events",
        expected="group events/{x,y,p,t} (DSEC) or dataset events N x 4 (v2e)",
    )


def _sniff(path: Path) -> str | None:
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc})") from None
    for magic, kind in _MAGIC:
        if head.startswith(magic):
            return kind
    return None


def detect_format(path: str | Path) -> tuple[str, Path, tuple[int, int] | None]:
    """(format name, file to read, sensor size known from the folder or None)."""
    path = Path(path)
    if path.is_dir():
        clip = path / "clip.json"
        if (path / "events.npz").is_file():
            return "npz", path / "events.npz", _clip_size(clip) if clip.is_file() else None
        from eventad.runtime.io.readers.dsec import find_dsec_file

        return "dsec", find_dsec_file(path), None
    if not path.is_file():
        raise InputError(path, "no such file or folder")
    suffix = path.suffix.lower()
    if suffix in _H5_SUFFIXES:
        return _h5_kind(path), path, None
    if suffix in _SUFFIX:
        return _SUFFIX[suffix], path, None
    kind = _sniff(path)
    if kind == "h5":
        return _h5_kind(path), path, None
    if kind is None:
        raise InputError(
            path,
            "unknown event file format",
            field="suffix",
            expected=".h5 .hdf5 .dat .txt .aedat4 .npz .npy or a clip/sequence folder",
            got=path.suffix or "none",
        )
    return kind, path, None


def _clip_size(clip_json: Path) -> tuple[int, int] | None:
    try:
        meta = json.loads(clip_json.read_text())
        sensor = meta["sensor"]
        w, h = sensor["width"], sensor["height"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(
            clip_json,
            f"cannot read the sensor size ({exc})",
            field="sensor",
            expected='{"width": W, "height": H}',
        ) from None
    if not (isinstance(w, int) and isinstance(h, int)):
        raise InputError(
            clip_json, "", field="sensor", expected="integer width and height", got=sensor
        )
    return w, h


def open_events(
    path: str | Path,
    width: int | None = None,
    height: int | None = None,
    *,
    format: str | None = None,
    chunk_events: int | None = None,
    size_optional: bool = False,
) -> EventSource:
    """Open an event file or folder; ``format`` overrides detection (one of FORMATS).

    ``width``/``height`` are needed only where the file does not store the sensor size; a file
    that does must agree with them. With ``size_optional`` and neither given, a file without a
    stored size opens anyway with ``width = height = None`` (for summaries: `eventad info`).
    Raises InputError for anything unreadable.
    """
    if format is None:
        fmt, file, folder_size = detect_format(path)
    else:
        if format not in FORMATS:
            raise InputError("--format", "", expected=" | ".join(FORMATS), got=format)
        fmt, file, folder_size = format, Path(path), None
    if folder_size is not None:
        for flag, given, found in (
            ("--width", width, folder_size[0]),
            ("--height", height, folder_size[1]),
        ):
            if given is not None and given != found:
                raise InputError(
                    path,
                    f"{flag} {given} disagrees with clip.json",
                    field=flag,
                    expected=str(found),
                    got=given,
                )
        width, height = folder_size
    elif size_optional and width is None and height is None:
        width = height = SIZE_OPTIONAL
    cls = source_class(fmt)
    return cls(file, width, height, chunk_events=chunk_events)


def source_class(fmt: str) -> type[EventSource]:
    """The `EventSource` class of a format of `SOURCES` (anything else: the npz reader's)."""
    module, name = SOURCES.get(fmt, SOURCES["npz"])
    return getattr(importlib.import_module(module), name)


def read_events(
    path: str | Path, format: str, width: int | None = None, height: int | None = None
) -> np.ndarray:
    """All events of a file of a known ``format`` (one of FORMATS) as one EVENT_DTYPE array."""
    return source_class(format)(path, width, height).read_all()


def iter_events(
    path: str | Path,
    format: str,
    width: int | None = None,
    height: int | None = None,
    *,
    duration_us: int | None = None,
    count: int | None = None,
) -> Iterator[np.ndarray]:
    """Stream a file of a known ``format`` as EVENT_DTYPE slices (see `EventSource.slices`)."""
    return source_class(format)(path, width, height).slices(duration_us, count)
