"""HDF5 access with errors turned into InputError (private helper of the h5 readers).

``hdf5plugin`` is imported before any file is opened: DSEC files are Blosc/zstd compressed and
h5py can only decode them once the plugin filters are registered.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from eventad.runtime.core.errors import InputError

# what h5py / libhdf5 raise on unreadable, truncated or corrupt input
H5_ERRORS = (OSError, KeyError, ValueError, RuntimeError, TypeError, IndexError, AttributeError)
# libhdf5's words for a file shorter than its superblock says: "truncated file: eof = N, ...
# stored_eof = M"
_TRUNCATED = re.compile(r"truncated file: eof = (\d+).*?stored_eof = (\d+)")


def h5_error(path: str | Path, exc: BaseException, what: str = "HDF5 file") -> InputError:
    """The InputError of an h5py/HDF5 failure; a truncated file says so, with both sizes."""
    m = _TRUNCATED.search(str(exc))
    if m:
        have, want = int(m.group(1)), int(m.group(2))
        return InputError(
            path, f"truncated {what}: {have:,} of the {want:,} bytes its superblock declares"
        )
    return InputError(path, f"unreadable {what} ({type(exc).__name__}: {exc})")


@contextlib.contextmanager
def h5_errors(path: str | Path, what: str = "HDF5 file") -> Iterator[None]:
    """Re-raise h5py/HDF5 failures inside the block as InputError naming ``path``."""
    try:
        yield
    except InputError:
        raise
    except H5_ERRORS as exc:
        raise h5_error(path, exc, what) from None


def open_h5(path: str | Path) -> Any:
    """Open ``path`` read-only with the compression plugins registered.

    The chunk cache is off (``rdcc_nbytes=0``): the readers read whole chunks in order, and
    HDF5's cache made the resident memory grow by tens of MB while streaming."""
    import h5py
    import hdf5plugin  # noqa: F401  (registers the Blosc / zstd filters)

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    with h5_errors(path):
        return h5py.File(path, "r", rdcc_nbytes=0)


def filter_names(ds: Any) -> list[str]:
    """Names of the HDF5 filters (compression, shuffle) of dataset ``ds``."""
    plist = ds.id.get_create_plist()
    names = []
    for i in range(plist.get_nfilters()):
        raw = plist.get_filter(i)[3]
        names.append(raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw))
    return names


def size_attrs(*objs: Any) -> tuple[int, int] | None:
    """(width, height) from integer ``width``/``height`` attributes of the first object that has
    both, else None."""
    import numpy as np

    for obj in objs:
        attrs = obj.attrs
        if "width" in attrs and "height" in attrs:
            w, h = np.asarray(attrs["width"]), np.asarray(attrs["height"])
            if w.size == 1 and h.size == 1 and w.dtype.kind in "iu" and h.dtype.kind in "iu":
                return int(w.reshape(())), int(h.reshape(()))
    return None
