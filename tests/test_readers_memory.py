"""Bounded memory: streaming a file much larger than a slice grows the peak RSS by far less than
the file's decoded size (measured in a fresh subprocess as VmHWM, the peak resident set of the
process's own address space; getrusage's ru_maxrss would include the parent's peak, which
Linux carries across exec)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

if not sys.platform.startswith("linux"):
    pytest.skip("peak-RSS probe reads /proc/self/status (Linux)", allow_module_level=True)

from eventad.runtime.core.events import EVENT_DTYPE
from eventad.runtime.io.readers import open_writer

N_EVENTS = 12_000_000  # 156 MB decoded as EVENT_DTYPE
BLOCK = 1_000_000
W, H = 640, 480


def _blocks(seed: int = 0):
    rng = np.random.default_rng(seed)
    t0 = 0
    for a in range(0, N_EVENTS, BLOCK):
        n = min(BLOCK, N_EVENTS - a)
        ev = np.empty(n, EVENT_DTYPE)
        ev["x"] = rng.integers(0, W, n)
        ev["y"] = rng.integers(0, H, n)
        ev["t"] = t0 + np.sort(rng.integers(0, 100_000, n))
        ev["p"] = rng.choice(np.array([-1, 1], np.int8), n)
        t0 += 100_000
        yield ev


@pytest.fixture(scope="module")
def big_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("big")
    with open_writer(d / "big.h5", W, H) as w:
        for ev in _blocks():
            w.write(ev)
    raw = np.dtype([("t", "<u4"), ("v", "<u4")])
    with open(d / "big.dat", "wb") as fh:
        fh.write(b"% Width 640\n% Height 480\n" + bytes([0x0C, 8]))
        for ev in _blocks():
            r = np.empty(len(ev), raw)
            r["t"] = ev["t"]
            r["v"] = (
                ev["x"].astype(np.uint32)
                | (ev["y"].astype(np.uint32) << 14)
                | ((ev["p"] > 0).astype(np.uint32) << 28)
            )
            fh.write(r.tobytes())
    return d


PROBE = textwrap.dedent("""
    import json, sys
    from eventad.runtime.io.readers import open_events

    def rss_mb():
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
        raise RuntimeError("no VmHWM")

    mode, path, out = sys.argv[1], sys.argv[2], sys.argv[3:]
    src = open_events(path)
    if mode == "stream":
        it = src.slices(count=100_000)
        n = len(next(it))
        base = rss_mb()
        for ev in it:
            n += len(ev)
    else:  # convert: stream into a writer, like `eventad convert`
        from eventad.runtime.io.readers import open_writer
        it = src.slices()
        first = next(it)
        with open_writer(out[0], src.width, src.height) as w:
            w.write(first)
            base = rss_mb()
            n = len(first)
            for ev in it:
                w.write(ev)
                n += len(ev)
    print(json.dumps({"n": n, "base_mb": base, "peak_mb": rss_mb()}))
""")


def _probe(*args: str) -> dict:
    res = subprocess.run(
        [sys.executable, "-c", PROBE, *args],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("name", ["big.h5", "big.dat"])
def test_streaming_memory_is_bounded(big_files, name):
    r = _probe("stream", str(big_files / name))
    decoded_mb = N_EVENTS * EVENT_DTYPE.itemsize / 2**20
    assert r["n"] == N_EVENTS
    growth = r["peak_mb"] - r["base_mb"]
    assert growth < decoded_mb / 8, (growth, decoded_mb)  # measured: ~7 MB of 149 MB


def test_convert_to_h5_memory_is_bounded(big_files):
    r = _probe("convert", str(big_files / "big.dat"), str(big_files / "out.h5"))
    decoded_mb = N_EVENTS * EVENT_DTYPE.itemsize / 2**20
    assert r["n"] == N_EVENTS
    growth = r["peak_mb"] - r["base_mb"]
    assert growth < decoded_mb / 4, (growth, decoded_mb)  # measured: ~25 MB of 149 MB
