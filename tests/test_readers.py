"""Event readers against files written by an independent route (h5py by hand, struct, text,
dv-processing for AEDAT4), plus streaming, seeking, errors, writers and the CLI."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import h5py
import hdf5plugin
import numpy as np
import pytest

from eventad.cli import main
from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import EVENT_DTYPE
from eventad.runtime.io.readers import open_events, open_writer, write_dsec
from eventad.runtime.io.readers.npz import read_npz, write_npz
from eventad.runtime.io.readers.source import SOURCES, iter_events, read_events, source_class

W, H = 64, 48


# -- independent writers (used by the fuzz tests too) -------------------------------------------
def make_columns(n: int, seed: int = 0, t0: int = 0, w: int = W, h: int = H):
    """(x, y, t, p01) columns with sorted t (ties included)."""
    rng = np.random.default_rng(seed)
    x = rng.integers(0, w, n).astype(np.uint16)
    y = rng.integers(0, h, n).astype(np.uint16)
    t = (t0 + np.sort(rng.integers(0, max(n, 1) * 40, n))).astype(np.int64)
    p = rng.integers(0, 2, n).astype(np.uint8)
    return x, y, t, p


def expected_events(x, y, t, p01) -> np.ndarray:
    out = np.zeros(len(x), dtype=EVENT_DTYPE)
    out["x"], out["y"], out["t"] = x, y, t
    out["p"] = np.where(np.asarray(p01) > 0, 1, -1)
    return out


def hand_dsec(
    path: Path,
    x,
    y,
    t,
    p,
    *,
    t_offset: int = 0,
    t_dtype: str = "<u4",
    ms: bool = True,
    compress: bool = True,
    size: tuple[int, int] | None = None,
) -> Path:
    """DSEC layout via plain h5py: events/{x,y,p,t}, t_offset, ms_to_idx (t relative)."""
    t_rel = np.asarray(t, dtype=np.int64) - t_offset
    kw = (
        dict(hdf5plugin.Blosc(cname="zstd", clevel=3, shuffle=hdf5plugin.Blosc.SHUFFLE))
        if compress
        else {}
    )
    chunks = (min(max(len(x), 1), 4096),)
    with h5py.File(path, "w") as f:
        g = f.create_group("events")
        g.create_dataset("x", data=np.asarray(x, "<u2"), chunks=chunks, **kw)
        g.create_dataset("y", data=np.asarray(y, "<u2"), chunks=chunks, **kw)
        g.create_dataset("p", data=np.asarray(p, "u1"), chunks=chunks, **kw)
        g.create_dataset("t", data=t_rel.astype(t_dtype), chunks=chunks, **kw)
        f.create_dataset("t_offset", data=np.int64(t_offset))
        if ms and len(t_rel):
            k = np.arange(int(t_rel[-1]) // 1000 + 1)
            f.create_dataset("ms_to_idx", data=np.searchsorted(t_rel, k * 1000).astype("<u8"))
        if size:
            f.attrs["width"], f.attrs["height"] = size
    return path


def hand_v2e_h5(path: Path, x, y, t, p) -> Path:
    rows = np.stack([t, x, y, p], axis=1).astype(np.uint32)
    with h5py.File(path, "w") as f:
        f.create_dataset(
            "events", data=rows, chunks=(min(max(len(rows), 1), 1000), 4), compression="gzip"
        )
    return path


def hand_v2e_txt(path: Path, x, y, t, p) -> Path:
    lines = ["# v2e output", "# Format: time (float s), x, y, polarity (0=off, 1=on)"]
    lines += [f"{ti / 1e6:.6f} {xi} {yi} {pi}" for ti, xi, yi, pi in zip(t, x, y, p, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    return path


def hand_dat(
    path: Path, x, y, t, p, *, size: tuple[int, int] | None = (W, H), geometry: bool = False
) -> Path:
    head = b"% Date 2024-01-01 00:00:00\n% Version 2\n"
    if size and geometry:
        head += f"% geometry {size[0]}x{size[1]}\n".encode()
    elif size:
        head += f"% Width {size[0]}\n% Height {size[1]}\n".encode()
    body = b"".join(
        struct.pack("<II", int(ti), (int(pi) << 28) | (int(yi) << 14) | int(xi))
        for xi, yi, ti, pi in zip(x, y, t, p, strict=True)
    )
    path.write_bytes(head + bytes([0x0C, 8]) + body)
    return path


def dv_aedat4(path: Path, x, y, t, p, size=(W, H)) -> Path:
    dv = pytest.importorskip("dv_processing")
    writer = dv.io.MonoCameraWriter(str(path), dv.io.MonoCameraWriter.EventOnlyConfig("test", size))
    for a in range(0, len(x), 500):  # several packets
        store = dv.EventStore()
        for i in range(a, min(a + 500, len(x))):
            store.push_back(int(t[i]), int(x[i]), int(y[i]), bool(p[i]))
        writer.writeEvents(store)
    del writer  # closes the file
    return path


# -- per-format reads ---------------------------------------------------------------------------
@pytest.mark.parametrize("t_dtype", ["<u4", "<i8"])
def test_dsec_by_hand(tmp_path, t_dtype):
    x, y, t, p = make_columns(5000, seed=1, t0=7_000_000)
    f = hand_dsec(tmp_path / "events.h5", x, y, t, p, t_offset=6_999_000, t_dtype=t_dtype)
    got = read_events(f, "dsec", W, H)
    assert got.dtype == EVENT_DTYPE
    np.testing.assert_array_equal(got, expected_events(x, y, t, p))
    src = open_events(f, W, H)
    assert src.format == "dsec" and src.count == 5000
    assert src.metadata["t_offset_us"] == 6_999_000 and "blosc" in src.metadata["filters"]


def test_eventad_folder_layout(tmp_path):
    x, y, t, p = make_columns(300, seed=2)
    d = tmp_path / "video_01" / "events" / "left"
    d.mkdir(parents=True)
    hand_dsec(d / "events_2x.h5", x, y, t, p)
    hand_dsec(d / "events.h5", x[:10], y[:10], t[:10], p[:10])
    src = open_events(tmp_path / "video_01", W, H)
    assert src.path.name == "events_2x.h5"  # the downsampled file EventAD uses wins
    np.testing.assert_array_equal(src.read_all(), expected_events(x, y, t, p))


def test_clip_folder_size_from_clip_json(tmp_path):
    x, y, t, p = make_columns(100, seed=3, w=20, h=10)
    ev = expected_events(x, y, t, p)
    write_npz(tmp_path / "events.npz", ev)
    (tmp_path / "clip.json").write_text(json.dumps({"sensor": {"width": 20, "height": 10}}))
    src = open_events(tmp_path)
    assert (src.width, src.height) == (20, 10)
    np.testing.assert_array_equal(src.read_all(), ev)
    with pytest.raises(InputError, match="--width"):
        open_events(tmp_path, width=30)


def test_v2e_h5_by_hand(tmp_path):
    x, y, t, p = make_columns(2500, seed=4)
    f = hand_v2e_h5(tmp_path / "v2e.h5", x, y, t, p)
    np.testing.assert_array_equal(read_events(f, "v2e-h5", W, H), expected_events(x, y, t, p))
    assert open_events(f, W, H).format == "v2e-h5"


def test_v2e_text_by_hand(tmp_path):
    x, y, t, p = make_columns(2000, seed=5, t0=123)
    f = hand_v2e_txt(tmp_path / "v2e-dvs-events.txt", x, y, t, p)
    np.testing.assert_array_equal(read_events(f, "v2e-txt", W, H), expected_events(x, y, t, p))
    # tiny blocks: lines split across reads, same result
    src = open_events(f, W, H, chunk_events=10)
    src.block_bytes = 97
    np.testing.assert_array_equal(src.read_all(), expected_events(x, y, t, p))


@pytest.mark.parametrize("geometry", [False, True])
def test_dat_by_struct(tmp_path, geometry):
    x, y, t, p = make_columns(1500, seed=6)
    f = hand_dat(tmp_path / "rec_td.dat", x, y, t, p, geometry=geometry)
    src = open_events(f)
    assert (src.width, src.height) == (W, H) and src.count == 1500
    assert src.metadata["event_type"] == 0x0C
    np.testing.assert_array_equal(src.read_all(), expected_events(x, y, t, p))
    np.testing.assert_array_equal(read_events(f, "dat"), expected_events(x, y, t, p))


def test_dat_large_coordinates_and_missing_size(tmp_path):
    x = np.array([0, 1279, 16383], np.uint16)
    y = np.array([719, 0, 16383], np.uint16)
    t, p = np.array([1, 2, 3]), np.array([1, 0, 1])
    f = hand_dat(tmp_path / "a.dat", x, y, t, p, size=None)
    with pytest.raises(InputError, match="--width"):
        open_events(f)
    np.testing.assert_array_equal(read_events(f, "dat", 16384, 16384), expected_events(x, y, t, p))


def test_aedat4_written_by_dv_processing(tmp_path):
    pytest.importorskip("aedat")
    x, y, t, p = make_columns(1700, seed=7, t0=1_700_000_000)
    f = dv_aedat4(tmp_path / "rec.aedat4", x, y, t, p)
    src = open_events(f)
    assert src.format == "aedat4" and (src.width, src.height) == (W, H)
    np.testing.assert_array_equal(src.read_all(), expected_events(x, y, t, p))
    parts = list(src.slices(count=256))
    assert [len(a) for a in parts[:-1]] == [256] * (len(parts) - 1)


def test_npz_variants(tmp_path):
    x, y, t, p = make_columns(900, seed=8)
    ev = expected_events(x, y, t, p)
    tonic = np.zeros(900, dtype=[("x", "<i2"), ("y", "<i2"), ("t", "<i8"), ("p", "?")])
    tonic["x"], tonic["y"], tonic["t"], tonic["p"] = x, y, t, p.astype(bool)
    np.save(tmp_path / "a.npy", tonic)
    np.savez_compressed(tmp_path / "b.npz", events=tonic)
    for name in ("a.npy", "b.npz"):
        src = open_events(tmp_path / name, W, H, chunk_events=100)
        np.testing.assert_array_equal(src.read_all(), ev)
        np.testing.assert_array_equal(
            np.concatenate(list(iter_events(tmp_path / name, "npz", W, H, count=77))), ev
        )
        np.testing.assert_array_equal(read_npz(tmp_path / name, W, H), ev)
    data = (tmp_path / "a.npy").read_bytes()
    (tmp_path / "short.npy").write_bytes(data[:-13])  # one event short of the header's count
    with pytest.raises(InputError, match="truncated: the array data holds 899 of the 900 events"):
        open_events(tmp_path / "short.npy", W, H)
    (tmp_path / "long.npy").write_bytes(data + b"\0" * 5)  # bytes beyond the header's count
    with pytest.raises(InputError, match="does not match its header"):
        open_events(tmp_path / "long.npy", W, H)


# -- sensor size ------------------------------------------------------------------------------
def test_size_from_file_and_flags(tmp_path):
    x, y, t, p = make_columns(50, seed=9)
    f = hand_dsec(tmp_path / "e.h5", x, y, t, p)
    with pytest.raises(InputError, match="--width") as e:
        open_events(f)
    assert "640x480" in str(e.value)  # the hint names DSEC's size
    g = hand_dsec(tmp_path / "g.h5", x, y, t, p, size=(W, H))
    assert (open_events(g).width, open_events(g).height) == (W, H)
    with pytest.raises(InputError, match="disagrees"):
        open_events(g, width=W + 1)


# -- streaming ------------------------------------------------------------------------------
def test_slices_by_count_and_duration(tmp_path):
    x, y, t, p = make_columns(4000, seed=10, t0=1000)
    t[1000:1100] = t[1000]  # a run of equal timestamps
    t.sort()
    ev = expected_events(x, y, t, p)
    f = hand_dsec(tmp_path / "e.h5", x, y, t, p)
    src = open_events(f, W, H, chunk_events=333)
    parts = list(src.slices(count=250))
    assert [len(a) for a in parts] == [250] * 16
    np.testing.assert_array_equal(np.concatenate(parts), ev)
    d = 7_000
    parts = list(src.slices(duration_us=d))
    np.testing.assert_array_equal(np.concatenate(parts), ev)
    keys = [np.unique((a["t"] - ev["t"][0]) // d) for a in parts]
    assert all(len(k) == 1 for k in keys)  # one window per slice
    expected_windows = np.unique((ev["t"] - ev["t"][0]) // d)
    np.testing.assert_array_equal(np.concatenate(keys), expected_windows)


@pytest.mark.parametrize("fmt", ["dsec", "v2e-h5", "dat", "npz", "v2e-txt"])
def test_time_range_seek(tmp_path, fmt):
    x, y, t, p = make_columns(3000, seed=11, t0=5_000_000)
    ev = expected_events(x, y, t, p)
    path = {
        "dsec": lambda: hand_dsec(tmp_path / "e.h5", x, y, t, p, t_offset=4_990_000),
        "v2e-h5": lambda: hand_v2e_h5(tmp_path / "e.h5", x, y, t, p),
        "dat": lambda: hand_dat(tmp_path / "e.dat", x, y, t, p),
        "npz": lambda: (write_npz(tmp_path / "e.npz", ev), tmp_path / "e.npz")[1],
        "v2e-txt": lambda: hand_v2e_txt(tmp_path / "e.txt", x, y, t, p),
    }[fmt]()
    src = open_events(path, W, H, chunk_events=128)
    for lo, hi in ((5_030_017, 5_061_000), (0, 5_000_500), (5_119_000, 10**12), (7 * 10**6, 8e6)):
        m = (ev["t"] >= lo) & (ev["t"] < hi)
        np.testing.assert_array_equal(src.read_all(t_start_us=lo, t_end_us=int(hi)), ev[m])


def test_dsec_seek_with_wrong_ms_to_idx_falls_back(tmp_path):
    x, y, t, p = make_columns(2000, seed=12)
    f = hand_dsec(tmp_path / "e.h5", x, y, t, p)
    with h5py.File(f, "r+") as h:
        h["ms_to_idx"][...] = len(x)  # claims every ms starts at the end
    ev = expected_events(x, y, t, p)
    got = open_events(f, W, H).read_all(t_start_us=20_000)
    np.testing.assert_array_equal(got, ev[ev["t"] >= 20_000])


def test_backwards_time_across_chunk_boundary_names_index(tmp_path):
    x, y, t, p = make_columns(1000, seed=13)
    t[500:] -= 30  # steps back exactly at a chunk boundary (chunk 100)
    assert t[500] < t[499]
    f = hand_dsec(tmp_path / "e.h5", x, y, t, p, ms=False)
    src = open_events(f, W, H, chunk_events=100)
    step = f"index 500 \\(t\\[499\\] = {t[499]} us > t\\[500\\] = {t[500]} us\\)"
    with pytest.raises(InputError, match=f"timestamps go backwards at {step}") as e:
        for _ in src.slices(count=1000):
            pass
    assert e.value.field == "t"


def test_out_of_sensor_names_index(tmp_path):
    x, y, t, p = make_columns(300, seed=14)
    x[222] = W + 3
    f = hand_dat(tmp_path / "a.dat", x, y, t, p)
    with pytest.raises(InputError, match="event 222") as e:
        open_events(f).read_all()
    assert e.value.field == "x" and "64x48" in str(e.value)


# -- writers ----------------------------------------------------------------------------------
def test_dsec_writer_layout_read_by_h5py(tmp_path):
    x, y, t, p = make_columns(3000, seed=15, t0=9_000_123)
    ev = expected_events(x, y, t, p)
    write_dsec(tmp_path / "out.h5", ev, W, H)
    with h5py.File(tmp_path / "out.h5", "r") as f:
        off = int(f["t_offset"][()])
        t_rel = f["events/t"][:]
        np.testing.assert_array_equal(t_rel + off, t)
        np.testing.assert_array_equal(f["events/x"][:], x)
        np.testing.assert_array_equal(f["events/y"][:], y)
        np.testing.assert_array_equal(f["events/p"][:], p)
        ms = f["ms_to_idx"][:]
        k = np.arange(len(ms))
        assert len(ms) == t_rel[-1] // 1000 + 1
        np.testing.assert_array_equal(ms, np.searchsorted(t_rel, k * 1000, "left"))
        assert f["events/x"].dtype == np.uint16 and f["events/p"].dtype == np.uint8
    assert [q.name for q in tmp_path.iterdir()] == ["out.h5"]  # no temp files left


@pytest.mark.parametrize("suffix", [".h5", ".npz"])
def test_writer_round_trip_exact_streamed(tmp_path, suffix):
    x, y, t, p = make_columns(5000, seed=16, t0=-50)
    ev = expected_events(x, y, t, p)
    out = tmp_path / f"o{suffix}"
    with open_writer(out, W, H) as w:
        for a in range(0, 5000, 777):
            w.write(ev[a : a + 777])
    src = open_events(out)
    assert (src.width, src.height) == (W, H)
    got = src.read_all()
    assert got.dtype == EVENT_DTYPE
    np.testing.assert_array_equal(got, ev)


def test_writer_rejects_unsorted_and_leaves_nothing(tmp_path):
    ev = expected_events(*make_columns(100, seed=17))
    out = tmp_path / "o.h5"
    with pytest.raises(InputError, match="backwards at index 50 "), open_writer(out, W, H) as w:
        w.write(ev[50:])
        w.write(ev[:50])
    assert list(tmp_path.iterdir()) == []


def test_empty_file_round_trip(tmp_path):
    empty = np.zeros(0, EVENT_DTYPE)
    write_dsec(tmp_path / "e.h5", empty, W, H)
    src = open_events(tmp_path / "e.h5")
    assert src.count == 0 and len(src.read_all()) == 0 and list(src.slices(count=5)) == []
    info = src.info()
    assert info["count"] == 0 and info["rate_mean_ev_per_s"] is None


# -- stats / CLI --------------------------------------------------------------------------------
def test_info_stats_against_numpy(tmp_path):
    rng = np.random.default_rng(18)
    t = (
        np.sort(
            np.concatenate(
                [rng.integers(0, 2_000_000, 20000), rng.integers(500_000, 520_000, 5000)]
            )
        )
        + 10_000_000
    )
    n = len(t)
    x, y = rng.integers(0, W, n), rng.integers(0, H, n)
    p = (rng.random(n) < 0.3).astype(np.uint8)
    f = hand_dsec(tmp_path / "e.h5", x, y, t, p, size=(W, H))
    info = open_events(f, chunk_events=1000).info()
    k = (t - t[0]) // 10_000
    rates = np.bincount(k) / 0.01  # independent: every window from the first to the last
    assert info["count"] == n and info["t_first_us"] == t[0] and info["t_last_us"] == t[-1]
    assert (info["x_min"], info["x_max"]) == (x.min(), x.max())
    assert (info["y_min"], info["y_max"]) == (y.min(), y.max())
    assert info["rate_mean_ev_per_s"] == pytest.approx(n * 1e6 / (t[-1] - t[0]))
    assert info["rate_p99_ev_per_s"] == pytest.approx(np.percentile(rates, 99))
    assert info["on_fraction"] == pytest.approx(p.mean())
    # the project's stream_stats module (written separately) gives the same rates
    stream_stats = pytest.importorskip("eventad.runtime.capacity.stream_rates")
    ref = stream_stats.event_rate_stats(t)
    assert info["rate_mean_ev_per_s"] == pytest.approx(ref.mean_ev_per_s)
    assert info["rate_p99_ev_per_s"] == pytest.approx(ref.p99_ev_per_s)


def test_cli_info_and_convert(tmp_path, capsys):
    x, y, t, p = make_columns(2000, seed=19)
    src = hand_dat(tmp_path / "in.dat", x, y, t, p)
    assert main(["info", str(src), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["count"] == 2000 and info["width"] == W and info["t_last_us"] == int(t[-1])
    for key in ("rate_mean_ev_per_s", "rate_p99_ev_per_s", "on_fraction", "x_min", "y_max"):
        assert key in info
    ev = expected_events(x, y, t, p)
    for out in ("o.h5", "o.npz"):
        assert main(["convert", str(src), str(tmp_path / out), "--json"]) == 0
        res = json.loads(capsys.readouterr().out)
        assert res["count"] == 2000
        np.testing.assert_array_equal(open_events(tmp_path / out).read_all(), ev)
    assert main(["convert", str(src), str(tmp_path / "o.npz")]) == 2  # exists, no --force
    assert "already exists" in capsys.readouterr().err
    assert main(["convert", str(src), str(tmp_path / "o.csv")]) == 2
    assert main(["info", str(tmp_path / "missing.h5")]) == 2
    txt = hand_v2e_txt(tmp_path / "v.txt", x, y, t, p)
    # a summary needs no sensor size (issue 11.3); converting to a layout that stores it does
    assert main(["info", str(txt)]) == 0
    assert "sensor size not stored" in capsys.readouterr().out
    assert main(["convert", str(txt), str(tmp_path / "v.h5")]) == 2
    assert "--width" in capsys.readouterr().err
    assert main(["info", str(txt), "--width", str(W), "--height", str(H)]) == 0
    assert f"{W}x{H} given" in capsys.readouterr().out


def test_iter_functions_are_lazy_but_check_headers_early(tmp_path):
    (tmp_path / "bad.h5").write_bytes(b"not hdf5 at all")
    with pytest.raises(InputError):
        iter_events(tmp_path / "bad.h5", "dsec", W, H)


def test_one_registry_of_formats():
    """FORMATS is the registry's keys; each maps to its reader class, imported on first use."""
    from eventad.runtime.io.readers import FORMATS
    from eventad.runtime.io.readers.dat import DatSource
    from eventad.runtime.io.readers.v2e import V2eTextSource

    assert FORMATS == tuple(SOURCES) == ("dsec", "v2e-h5", "v2e-txt", "dat", "aedat4", "npz")
    assert source_class("dat") is DatSource and source_class("v2e-txt") is V2eTextSource
    for fmt in FORMATS:
        cls = source_class(fmt)
        assert cls.__name__ == SOURCES[fmt][1] and callable(cls.slices)
