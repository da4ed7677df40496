"""Event-reader throughput: events/s per format for read_all and for streamed slices.

Writes synthetic recordings (uniform pixels, sorted times, ~1 M ev/s) in each format to a temp
folder, then times ``open_events(f).read_all()`` and ``for ev in src.slices(count=SLICE)``
(best of --repeat runs, wall clock, this machine). Prints a table and writes JSON.

    .venv/bin/python bench/bench_readers.py [--events 2000000] [--json out/bench_readers.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from eventad.runtime.core.events import EVENT_DTYPE
from eventad.runtime.io.readers import open_events, write_dsec
from eventad.runtime.io.readers.npz import write_npz

W, H = 640, 480
SLICE = 100_000


def synthetic(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ev = np.empty(n, EVENT_DTYPE)
    ev["x"] = rng.integers(0, W, n)
    ev["y"] = rng.integers(0, H, n)
    ev["t"] = np.sort(rng.integers(0, n, n))  # ~1 event per us
    ev["p"] = rng.choice(np.array([-1, 1], np.int8), n)
    return ev


def write_all(d: Path, ev: np.ndarray, n_text: int, n_aedat: int) -> dict[str, tuple[Path, int]]:
    import h5py

    files: dict[str, tuple[Path, int]] = {}
    write_dsec(d / "dsec.h5", ev, W, H)
    files["dsec (blosc-zstd)"] = (d / "dsec.h5", len(ev))
    rows = np.stack([ev["t"], ev["x"], ev["y"], ev["p"] > 0], axis=1).astype(np.uint32)
    with h5py.File(d / "v2e.h5", "w") as f:
        f.create_dataset("events", data=rows, chunks=(1 << 16, 4))
        f.attrs["width"], f.attrs["height"] = W, H
    files["v2e-h5"] = (d / "v2e.h5", len(ev))
    raw = np.empty(len(ev), [("t", "<u4"), ("v", "<u4")])
    raw["t"] = ev["t"]
    raw["v"] = (
        ev["x"].astype(np.uint32)
        | (ev["y"].astype(np.uint32) << 14)
        | ((ev["p"] > 0).astype(np.uint32) << 28)
    )
    (d / "e.dat").write_bytes(b"% Width 640\n% Height 480\n" + bytes([0x0C, 8]) + raw.tobytes())
    files["dat"] = (d / "e.dat", len(ev))
    write_npz(d / "e.npz", ev, width=W, height=H)
    files["npz"] = (d / "e.npz", len(ev))
    sub = ev[:n_text]
    lines = [f"{t / 1e6:.6f} {x} {y} {int(p > 0)}\n" for x, y, t, p in sub.tolist()]
    (d / "e.txt").write_text("".join(lines))
    files["v2e-txt"] = (d / "e.txt", n_text)
    try:
        import dv_processing as dv

        wr = dv.io.MonoCameraWriter(
            str(d / "e.aedat4"), dv.io.MonoCameraWriter.EventOnlyConfig("bench", (W, H))
        )
        for a in range(0, n_aedat, 10_000):
            store = dv.EventStore()
            for x, y, t, p in ev[a : min(a + 10_000, n_aedat)].tolist():
                store.push_back(t, x, y, p > 0)
            wr.writeEvents(store)
        del wr
        files["aedat4"] = (d / "e.aedat4", n_aedat)
    except ImportError:
        print("dv_processing not installed: no AEDAT4 file to read", file=sys.stderr)
    return files


def best_of(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--events", type=int, default=2_000_000)
    ap.add_argument("--text-events", type=int, default=300_000)
    ap.add_argument("--aedat-events", type=int, default=300_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", type=Path, default=Path("out/bench_readers.json"))
    args = ap.parse_args(argv)
    ev = synthetic(args.events)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        files = write_all(Path(tmp), ev, args.text_events, args.aedat_events)
        for name, (path, n) in files.items():
            src = open_events(path, W, H)
            assert len(src.read_all()) == n

            def streamed(src=src) -> None:
                for _ in src.slices(count=SLICE):
                    pass

            t_all = best_of(src.read_all, args.repeat)
            t_stream = best_of(streamed, args.repeat)
            results.append(
                {
                    "format": name,
                    "events": n,
                    "file_mb": path.stat().st_size / 1e6,
                    "read_all_ev_per_s": n / t_all,
                    "streamed_ev_per_s": n / t_stream,
                }
            )
    out = {
        "bench": "readers",
        "slice_events": SLICE,
        "repeat": args.repeat,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "results": results,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=1))
    print(f"{'format':<20}{'events':>10}{'MB':>8}{'read_all Mev/s':>16}{'streamed Mev/s':>16}")
    for r in results:
        print(
            f"{r['format']:<20}{r['events']:>10}{r['file_mb']:>8.1f}"
            f"{r['read_all_ev_per_s'] / 1e6:>16.2f}{r['streamed_ev_per_s'] / 1e6:>16.2f}"
        )
    print(f"(json: {args.json})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
