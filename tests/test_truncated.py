"""Files cut short (a copy or a write that stopped): each reader says so and names the file."""

from __future__ import annotations

import re

import numpy as np
import pytest

from eventad.cli import main
from eventad.runtime.core.errors import InputError
from eventad.runtime.io.readers import open_events
from eventad.runtime.io.readers.npz import read_npz, write_npz
from tests.test_readers import (
    H,
    W,
    dv_aedat4,
    expected_events,
    hand_dsec,
    hand_v2e_h5,
    hand_v2e_txt,
    make_columns,
)


def _cut(path, keep: float):
    """``path`` cut to ``keep`` of its bytes, as ``trunc-<name>``; (new path, its size)."""
    data = path.read_bytes()
    out = path.with_name("trunc-" + path.name)
    out.write_bytes(data[: int(len(data) * keep)])
    return out, int(len(data) * keep)


@pytest.mark.parametrize("compressed", [False, True])
@pytest.mark.parametrize("keep", [0.6, 0.002])  # inside the data, inside the first header
def test_truncated_npz_is_a_truncated_zip(tmp_path, compressed, keep):
    ev = expected_events(*make_columns(5000, seed=1))
    if compressed:
        np.savez_compressed(tmp_path / "e.npz", events=ev)
    else:
        write_npz(tmp_path / "e.npz", ev, width=W, height=H)
    f, size = _cut(tmp_path / "e.npz", keep)
    want = (
        f"^{re.escape(str(f))}: truncated or corrupt zip archive \\(.npz\\): no zip central "
        f"directory at the end of its {size:,} bytes"
    )
    with pytest.raises(InputError, match=want):  # the streaming reader (run, info, convert)
        open_events(f, W, H)
    with pytest.raises(InputError, match=want):  # the whole-file reader (clips, profile)
        read_npz(f, W, H)


def test_truncated_npz_on_the_command_line(tmp_path, capsys):
    write_npz(tmp_path / "e.npz", expected_events(*make_columns(5000, seed=2)), width=W, height=H)
    f, _ = _cut(tmp_path / "e.npz", 0.5)
    assert main(["info", str(f)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"eventad info: error: {f}: truncated or corrupt zip archive (.npz)")
    assert ".npy header" not in err and "PK" not in err


def test_corrupt_npz_member_is_a_corrupt_zip(tmp_path):
    write_npz(tmp_path / "e.npz", expected_events(*make_columns(5000, seed=3)), width=W, height=H)
    data = bytearray((tmp_path / "e.npz").read_bytes())
    data[len(data) // 2] ^= 0xFF  # inside events.npy: its CRC no longer matches
    (tmp_path / "bad.npz").write_bytes(bytes(data))
    want = "truncated or corrupt zip archive \\(.npz\\): member events.npy: Bad CRC-32"
    with pytest.raises(InputError, match=want):
        open_events(tmp_path / "bad.npz", W, H).read_all()
    with pytest.raises(InputError, match=want):
        read_npz(tmp_path / "bad.npz", W, H)


@pytest.mark.parametrize("writer", [hand_dsec, hand_v2e_h5])
def test_truncated_hdf5_says_so_with_both_sizes(tmp_path, writer):
    x, y, t, p = make_columns(20000, seed=4)
    f, size = _cut(writer(tmp_path / "e.h5", x, y, t, p), 0.7)
    full = (tmp_path / "e.h5").stat().st_size
    with pytest.raises(InputError) as e:
        open_events(f, W, H).read_all()
    msg = str(e.value)
    assert msg.startswith(f"{f}: truncated HDF5 file: {size:,} of the ")
    declared = int(re.search(r"of the ([\d,]+) bytes", msg).group(1).replace(",", ""))
    assert size < declared <= full


def test_truncated_text_names_the_cut_line(tmp_path):
    x, y, t, p = make_columns(300, seed=5)
    src = hand_v2e_txt(tmp_path / "e.txt", x, y, t, p)
    text = src.read_text()
    cut = text.rindex(" ", 0, len(text) - 4)  # inside the last line, before its polarity
    (tmp_path / "cut.txt").write_text(text[:cut])
    line = text[:cut].count("\n") + 1
    with pytest.raises(InputError, match=f"line near {line}: truncated \\(the file ends inside"):
        open_events(tmp_path / "cut.txt", W, H).read_all()
    (tmp_path / "bad.txt").write_text(text.replace(f"{y[5]} {p[5]}\n", f"{y[5]}\n", 1))
    with pytest.raises(InputError) as e:  # a short line elsewhere is not called truncated
        open_events(tmp_path / "bad.txt", W, H).read_all()
    assert "line near" in str(e.value) and "ends inside" not in str(e.value)


def test_truncated_aedat4_header(tmp_path):
    x, y, t, p = make_columns(300, seed=6)
    f, _ = _cut(dv_aedat4(tmp_path / "e.aedat4", x, y, t, p), 0.01)
    with pytest.raises(InputError, match=r"truncated AEDAT4 header \(\d+ of \d+ bytes\)"):
        open_events(f)
