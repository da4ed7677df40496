"""Fuzz every event reader: corrupt, truncated, mistyped and random input raises InputError and
nothing else; whatever is accepted comes out as valid EVENT_DTYPE events.

Examples per test: EVENT_FUZZ_EXAMPLES (env ``EVENTAD_FUZZ_EXAMPLES``, default 50).
"""

from __future__ import annotations

import functools
import os
import tempfile
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import EVENT_DTYPE, validate_events
from eventad.runtime.io.readers import open_events
from eventad.runtime.io.readers.npz import write_npz
from tests.test_readers import (
    H,
    W,
    dv_aedat4,
    expected_events,
    hand_dat,
    hand_dsec,
    hand_v2e_h5,
    hand_v2e_txt,
    make_columns,
)

EXAMPLES = int(os.environ.get("EVENTAD_FUZZ_EXAMPLES", "50"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=False,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def exercise(path: Path, fmt: str | None = None) -> None:
    """Open, read, stream, seek and summarise; only InputError may escape."""
    try:
        try:
            src = open_events(path, format=fmt, chunk_events=64)
        except InputError as exc:
            if exc.field not in ("--width", "--height") or "does not store" not in str(exc):
                return
            src = open_events(path, W, H, format=fmt, chunk_events=64)
        ev = src.read_all()
        assert ev.dtype == EVENT_DTYPE
        validate_events(ev, src.width, src.height, path)
        assert sum(len(a) for a in src.slices(count=50)) == len(ev)
        assert sum(len(a) for a in src.slices(duration_us=997)) == len(ev)
        info = src.info()
        assert info["count"] == len(ev)
        if len(ev):
            mid = int(ev["t"][len(ev) // 2])
            np.testing.assert_array_equal(src.read_all(t_start_us=mid), ev[ev["t"] >= mid])
    except InputError:
        pass


SUFFIX = {
    "dsec": ".h5",
    "v2e-h5": ".h5",
    "v2e-txt": ".txt",
    "dat": ".dat",
    "aedat4": ".aedat4",
    "npz": ".npz",
    "npy": ".npy",
}
FMT = {"npy": "npz"}


@functools.cache
def valid_bytes(kind: str) -> bytes:
    """A small valid file of each kind (written by the independent routes), as bytes."""
    x, y, t, p = make_columns(300, seed=99, t0=1_000_000)
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / f"f{SUFFIX[kind]}"  # dv-processing aborts on other suffixes
        if kind == "dsec":
            hand_dsec(f, x, y, t, p, t_offset=999_000)
        elif kind == "v2e-h5":
            hand_v2e_h5(f, x, y, t, p)
        elif kind == "v2e-txt":
            hand_v2e_txt(f, x, y, t, p)
        elif kind == "dat":
            hand_dat(f, x, y, t, p)
        elif kind == "aedat4":
            dv_aedat4(f, x, y, t, p)
        elif kind == "npz":
            write_npz(f, expected_events(x, y, t, p), width=W, height=H)
        elif kind == "npy":
            np.save(f, expected_events(x, y, t, p))
        return f.read_bytes()


@st.composite
def mutated(draw, kind: str) -> bytes:
    data = bytearray(valid_bytes(kind))
    for _ in range(draw(st.integers(0, 8))):
        i = draw(st.integers(0, len(data) - 1))
        data[i] = draw(st.integers(0, 255))
    if draw(st.booleans()):
        data = data[: draw(st.integers(0, len(data)))]
    return bytes(data)


def run_bytes(data: bytes, kind: str) -> None:
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / f"fuzz{SUFFIX[kind]}"
        f.write_bytes(data)
        exercise(f)
        exercise(f, FMT.get(kind, kind))


@pytest.mark.parametrize("kind", ["dsec", "v2e-h5", "v2e-txt", "dat", "npz", "npy"])
@FUZZ
@given(data=st.data())
def test_mutated_files(kind, data):
    run_bytes(data.draw(mutated(kind)), kind)


@FUZZ
@given(data=st.data())
def test_mutated_aedat4(data):
    pytest.importorskip("aedat")
    pytest.importorskip("dv_processing")
    run_bytes(data.draw(mutated("aedat4")), "aedat4")


@pytest.mark.parametrize("kind", ["dsec", "v2e-txt", "dat", "aedat4", "npz"])
@FUZZ
@given(
    head=st.sampled_from(
        [
            b"",
            b"%",
            b"% Width 64\n% Height 48\n",
            b"#!AER-DAT4.0\r\n",
            b"\x89HDF\r\n\x1a\n",
            b"PK\x03\x04",
            b"\x93NUMPY",
        ]
    ),
    body=st.binary(max_size=600),
)
def test_random_bytes(kind, head, body):
    if kind == "aedat4":
        pytest.importorskip("aedat")
    run_bytes(head + body, kind)


TEXT = st.text(alphabet="0123456789.-+e #\n\t xnaif", max_size=400)


@FUZZ
@given(text=TEXT)
def test_random_text(text):
    run_bytes(text.encode(), "v2e-txt")


@FUZZ
@given(
    lines=st.lists(
        st.tuples(
            st.floats(allow_nan=True, allow_infinity=True, width=64),
            st.integers(-3, 70000),
            st.integers(-3, 70000),
            st.integers(-2, 3),
        ),
        max_size=40,
    )
)
def test_structured_text(lines):
    text = "".join(f"{t!r} {x} {y} {p}\n" for t, x, y, p in lines)
    run_bytes(text.encode(), "v2e-txt")


@FUZZ
@given(
    header=st.lists(
        st.sampled_from(
            [
                "% Width 64",
                "% Height 48",
                "% geometry 64x48",
                "% Width x",
                "% Height -1",
                "% geometry 100000x3",
                "% Version 2",
                "% end",
                "%",
                "% Width 0",
            ]
        ),
        max_size=5,
    ),
    ev_type=st.integers(0, 255),
    ev_size=st.sampled_from([8, 8, 8, 0, 4, 16, 255]),
    words=st.lists(st.tuples(st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1)), max_size=40),
    sort=st.booleans(),
)
def test_structured_dat(header, ev_type, ev_size, words, sort):
    if sort:
        words = sorted(words)
    head = "".join(h + "\n" for h in header).encode()
    body = b"".join(int(t).to_bytes(4, "little") + int(v).to_bytes(4, "little") for t, v in words)
    run_bytes(head + bytes([ev_type, ev_size]) + body, "dat")


INT_DTYPES = ["<u1", "<u2", "<u4", "<u8", "<i1", "<i2", "<i4", "<i8", "<f4", "?"]


@st.composite
def column(draw, n: int):
    dt = draw(st.sampled_from(INT_DTYPES))
    kind = draw(st.sampled_from(["small", "any", "sorted"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if dt == "?":
        return rng.integers(0, 2, n).astype(bool)
    info = np.finfo(dt) if dt == "<f4" else np.iinfo(dt)
    lo, hi = (0, 3) if kind == "small" else (max(info.min, -(2**62)), min(info.max, 2**62))
    v = rng.uniform(lo, hi, n) if dt == "<f4" else rng.integers(lo, hi, n, endpoint=True)
    v = v.astype(dt)
    return np.sort(v) if kind == "sorted" else v


@FUZZ
@given(data=st.data())
def test_structured_dsec_h5(data):
    n = data.draw(st.integers(0, 200))
    lens = {c: n if data.draw(st.integers(0, 9)) else data.draw(st.integers(0, 5)) for c in "xypt"}
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "e.h5"
        with h5py.File(f, "w") as h:
            g = h.create_group("events")
            for c in "xypt":
                if data.draw(st.integers(0, 12)) == 0:
                    continue  # missing dataset
                if c in "xy" and data.draw(st.booleans()):
                    g.create_dataset(
                        c, data=np.random.default_rng(n).integers(0, 48, lens[c]).astype("<u2")
                    )
                else:
                    g.create_dataset(c, data=data.draw(column(lens[c])))
            choice = data.draw(st.integers(0, 4))
            if choice == 1:
                h.create_dataset("t_offset", data=np.int64(data.draw(st.integers(-(2**62), 2**62))))
            elif choice == 2:
                h.create_dataset("t_offset", data=np.zeros(3, "<f4"))
            elif choice == 3:
                h.create_dataset("ms_to_idx", data=data.draw(column(data.draw(st.integers(0, 9)))))
            if data.draw(st.booleans()):
                h.attrs["width"] = data.draw(st.sampled_from([W, 0, -1, 70000, 2**40]))
                h.attrs["height"] = data.draw(st.sampled_from([H, 0, 3]))
        exercise(f)


@FUZZ
@given(data=st.data())
def test_structured_v2e_h5(data):
    n = data.draw(st.integers(0, 100))
    k = data.draw(st.sampled_from([4, 4, 4, 3, 5]))
    dt = data.draw(st.sampled_from(INT_DTYPES))
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    rows = np.abs(rng.normal(0, data.draw(st.sampled_from([2, 50, 1e6, 1e12])), (n, k)))
    if data.draw(st.booleans()):
        rows[:, 0] = np.sort(rows[:, 0])
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "e.h5"
        with h5py.File(f, "w") as h:
            if data.draw(st.integers(0, 8)):
                with np.errstate(invalid="ignore"):
                    arr = rows.astype(dt) if dt != "?" else rows > 1
                h.create_dataset(
                    "events", data=arr if data.draw(st.integers(0, 5)) else arr.reshape(-1)
                )
            else:
                h.create_group("events")
        exercise(f, "v2e-h5")
        exercise(f)


@FUZZ
@given(data=st.data())
def test_structured_npz(data):
    n = data.draw(st.integers(0, 80))
    names = data.draw(
        st.lists(st.sampled_from(["x", "y", "t", "p", "q"]), min_size=0, max_size=5, unique=True)
    )
    fields = [(nm, data.draw(st.sampled_from(INT_DTYPES + ["<f8"]))) for nm in names]
    arr = np.zeros(n, dtype=fields) if fields else np.zeros(n)
    rng = np.random.default_rng(n)
    for nm, _ in fields:
        arr[nm] = rng.integers(0, data.draw(st.sampled_from([2, 50, 70000])), n)
    if fields and "t" in names and data.draw(st.booleans()):
        arr["t"] = np.sort(arr["t"])
    with tempfile.TemporaryDirectory() as d:
        kind = data.draw(st.sampled_from(["npy", "npz", "npz2", "npzc"]))
        f = Path(d) / ("e.npy" if kind == "npy" else "e.npz")
        if kind == "npy":
            np.save(f, arr)
        elif kind == "npz":
            np.savez(
                f,
                events=arr,
                sensor_size=np.array(data.draw(st.sampled_from([[W, H], [0, 1], [1, 2, 3]]))),
            )
        elif kind == "npz2":
            np.savez(f, a=arr, b=arr)
        else:
            np.savez_compressed(f, arr)
        exercise(f)
