"""The pipelined batch loop (CNN of the next frame on a second thread) against the serial one.

Both run the same arithmetic on the same inputs, so the rows must be identical, not close; the
latency bookkeeping must still give one sample per frame and stage, with ``total`` covering the
frame's own stages.
"""

from __future__ import annotations

import numpy as np
import pytest

from eventad.runtime.loops.batch import STAGES, OnnxBackend, run_clip
from eventad.runtime.model.bundle import load_bundle
from tests.conftest import synthetic_clip


class FailingFrames:
    """A clip whose frame ``bad`` cannot be read (the error must surface, not hang)."""

    def __init__(self, bad: int) -> None:
        self.base = synthetic_clip(n_frames=4)
        self.width, self.height = self.base.width, self.base.height
        self.events = self.base.events
        self.frame_times_us = self.base.frame_times_us
        self.bad = bad

    def frame(self, i: int) -> np.ndarray:
        if i == self.bad:
            raise OSError(f"frame {i}: unreadable")
        return self.base.frame(i)

    def boxes_at_frame(self, i: int):
        return self.base.boxes_at_frame(i)


@pytest.mark.parametrize("published_eval", [False, True])
def test_pipelined_rows_identical(tiny_bundle, published_eval):
    b = load_bundle(tiny_bundle)
    backend = OnnxBackend(b, threads=1)
    clip = synthetic_clip(n_frames=7)
    serial = run_clip(clip, backend, b.config, pipeline=False, published_eval=published_eval)
    piped = run_clip(clip, backend, b.config, pipeline=True, published_eval=published_eval)
    assert len(serial.rows) > 0
    assert piped.rows == serial.rows  # exact: same inputs, same kernels
    assert [f["counts"] for f in piped.frames] == [f["counts"] for f in serial.frames]
    for res in (serial, piped):
        for s in STAGES:
            assert len(res.latency_ms[s]) == len(clip.frame_times_us), s
        lat = res.latency_ms
        for k in range(len(clip.frame_times_us)):
            own = lat["objects"][k] + lat["head"][k] + lat["graph"][k]
            assert lat["total"][k] >= own * (1 - 1e-9)
            assert lat["period"][k] > 0


@pytest.mark.parametrize("pipeline", [False, True])
def test_frame_error_propagates(tiny_bundle, pipeline):
    b = load_bundle(tiny_bundle)
    with pytest.raises(OSError, match="frame 2"):
        run_clip(FailingFrames(bad=2), OnnxBackend(b, threads=1), b.config, pipeline=pipeline)


def test_run_threads_flag(tiny_bundle, tmp_path, capsys):
    """`eventad run --threads 1` and `--threads 2` write the same rows; a negative count exits 2."""
    from eventad.cli import main
    from eventad.runtime.core.threads import use_threads
    from tests.test_run_inputs import _make_clip

    clip = _make_clip(tmp_path)
    rows = []
    with use_threads(None):  # restore the process-wide count afterwards
        for k in (1, 2):
            out = tmp_path / f"t{k}.jsonl"
            assert (
                main(["run", str(tiny_bundle), str(clip), "--threads", str(k), "--out", str(out)])
                == 0
            )
            rows.append(out.read_text())
    assert rows[0] and rows[0] == rows[1]
    capsys.readouterr()
    assert main(["run", str(tiny_bundle), str(clip), "--threads", "-1", "--json"]) == 2
    assert "--threads" in capsys.readouterr().out


def test_run_latency_out(tiny_bundle, tmp_path, capsys):
    """`eventad run --latency-out`: every per-frame (batch) or per-update (async) sample, from
    which the summary's percentiles are taken."""
    import json

    from eventad.cli import main
    from eventad.sim.writer import ClipOptions, simulate_clip, write_clip

    clip = write_clip(
        simulate_clip(ClipOptions(scenario="normal", seed=2, n_frames=3)), tmp_path / "clip"
    )
    lat = tmp_path / "latency.json"
    base = ["run", str(tiny_bundle), str(clip), "--latency-out", str(lat), "--json"]
    assert main([*base, "--threads", "1"]) == 0
    s = json.loads(capsys.readouterr().out)
    data = json.loads(lat.read_text())
    assert s["latency"] == str(lat) and data["unit"] == "ms" and data["per"] == "frame"
    assert set(data["stages"]) == set(s["latency_ms"])
    for stage, v in data["stages"].items():
        assert len(v) == s["frames"] == 3
        assert s["latency_ms"][stage]["p50"] == pytest.approx(float(np.percentile(v, 50)))
    assert main([*base, "--mode", "async", "--max-speed"]) == 0
    s = json.loads(capsys.readouterr().out)
    data = json.loads(lat.read_text())
    assert data["per"] == "update" and len(data["stages"]["update"]) == s["updates"]
    assert s["update_latency_ms"]["p99"] == pytest.approx(
        float(np.percentile(data["stages"]["update"], 99))
    )
