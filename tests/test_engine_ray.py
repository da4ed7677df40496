"""The evaluation engines (eventad.runtime.eval.worker_pool): serial and Ray give the same rows and
metrics; failing clips are reported by name; a killed Ray worker loses and doubles nothing.

Ray tests share one local runtime (``ray.init(num_cpus=2)``) and skip, saying why, when Ray
is not installed (the dev extra installs it). Metric equality is exact up to 1e-12: both
engines feed the same per-clip records, in the split's order, to the same merge, so the only
freedom is float summation order, which the sort removes (the tolerance is there for numpy's
pairwise sums, not for any expected difference).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from eventad.cli import main
from eventad.runtime.core.errors import InputError
from eventad.runtime.eval.evaluate import evaluate_bundle, scored_rows
from eventad.runtime.eval.worker_pool import EngineOptions, FolderBytes, SerialEngine, error_text
from eventad.runtime.io.clip_folders import read_clip

SCORE_KEYS = ("auc", "ap", "auc_frame", "mtta_s")  # the metrics that do not depend on timing
EXACT = 1e-12
EVENT_KEEP = 0.02  # thin the simulated events: keeps the graph fast


def _write_clip(out: Path, scenario: str, seed: int) -> Path:
    from eventad.sim import writer

    clip = writer.simulate_clip(
        writer.ClipOptions(
            scenario=scenario, seed=seed, n_frames=15, fps=10.0, width=320, height=240
        )
    )
    keep = np.random.default_rng(seed).random(clip.events.size) < EVENT_KEEP
    writer.write_clip(dataclasses.replace(clip, events=clip.events[keep]), out)
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Splits: test = 4 clips (2 anomalies); good = train = 2 of them; bad = those 2 + a clip
    whose events.npz is corrupted (raises on every attempt)."""
    root = tmp_path_factory.mktemp("engine") / "ds"
    plan = [("rush-out", 0), ("normal", 1), ("cut-in", 2), ("normal", 3)]
    test = []
    for scenario, seed in plan:
        rel = f"test/{scenario}-{seed}"
        _write_clip(root / rel, scenario, seed)
        test.append(rel)
    shutil.copytree(root / test[0], root / "bad" / "corrupt-9")
    (root / "bad" / "corrupt-9" / "events.npz").write_bytes(b"not an npz file" * 10)
    splits = {
        "train": test[:2],  # calibration of the quantize test
        "test": test,
        "good": test[:2],
        "bad": [test[0], "bad/corrupt-9", test[1]],
    }
    (root / "dataset.json").write_text(
        json.dumps({"format": "eventad-dataset", "format_version": 1, "splits": splits})
    )
    return root


@pytest.fixture(scope="module")
def ray_runtime():
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install .[scale] or .[dev])")
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    if started:
        ray.shutdown()


@pytest.fixture(scope="module")
def serial(tiny_bundle, dataset):
    return evaluate_bundle(tiny_bundle, dataset, "test")


def _rows(result: dict) -> list:
    """Every scored row: (clip, track, t, score, label), in the result's order."""
    return list(scored_rows(result))


def _same_metrics(a: dict, b: dict) -> None:
    for k in SCORE_KEYS:
        assert (a[k] is None) == (b[k] is None), k
        if a[k] is not None:
            assert abs(a[k] - b[k]) <= EXACT, (k, a[k], b[k])
    for k in ("n_clips", "n_frames", "n_objects", "n_positive_objects", "n_events"):
        assert a["counts"][k] == b["counts"][k], k


def test_ray_gives_the_serial_rows_and_metrics(tiny_bundle, dataset, serial, ray_runtime):
    for transfer in ("path", "object"):
        r = evaluate_bundle(
            tiny_bundle,
            dataset,
            "test",
            engine=EngineOptions(engine="ray", workers=2, transfer=transfer),
        )
        assert r["engine"] == "ray" and r["workers"] == 2
        assert r["clips_failed"] == [] and r["counts"]["n_clips_failed"] == 0
        names = [
            Path(p).name
            for p in json.loads((dataset / "dataset.json").read_text())["splits"]["test"]
        ]
        assert r["clips_covered"] == names  # the split's order, whatever finished first
        assert _rows(r) == _rows(serial)  # same objects, same scores, bit for bit
        _same_metrics(r, serial)
        workers = {c["worker"] for c in r["clips"]}
        assert len(workers) == 2, workers  # both actors took clips
        assert all(c["clip_s"] > 0 for c in r["clips"])
    assert serial["engine"] == "serial" and serial["workers"] == 1


def test_failing_clip_is_reported_and_left_out(tiny_bundle, dataset, ray_runtime):
    good = evaluate_bundle(tiny_bundle, dataset, "good")
    for engine in ("serial", "ray"):
        r = evaluate_bundle(
            tiny_bundle, dataset, "bad", engine=EngineOptions(engine=engine, workers=2, retries=1)
        )
        assert [f["clip"] for f in r["clips_failed"]] == ["corrupt-9"], engine
        assert "events.npz" in r["clips_failed"][0]["error"]
        assert r["counts"]["n_clips_failed"] == 1
        assert r["clips_covered"] == good["clips_covered"]  # the metrics name their clips
        assert _rows(r) == _rows(good)
        _same_metrics(r, good)


def _kill_once(clip, marker: Path):
    """``clip`` whose frame 2 kills the process reading it, the first time only (the marker
    file, holding the killed pid, says it happened). A local class: Ray pickles it by value."""

    class KillOnce:
        def __init__(self, clip, marker: str) -> None:
            self._clip, self._marker = clip, marker

        def __getattr__(self, name: str):
            if name.startswith("_"):
                raise AttributeError(name)
            return getattr(self._clip, name)

        def frame(self, i: int):
            if i == 2 and not os.path.exists(self._marker):
                Path(self._marker).write_text(str(os.getpid()))
                os._exit(1)  # the worker process dies mid-clip
            return self._clip.frame(i)

    return KillOnce(clip, str(marker))


def test_killed_worker_loses_and_doubles_no_clip(
    tiny_bundle, dataset, serial, ray_runtime, tmp_path
):
    paths = [
        dataset / p for p in json.loads((dataset / "dataset.json").read_text())["splits"]["test"]
    ]
    clips = [read_clip(p) for p in paths]
    marker = tmp_path / "killed"
    clips[1] = _kill_once(clips[1], marker)
    r = evaluate_bundle(
        tiny_bundle, None, "test", clips=clips, engine=EngineOptions(engine="ray", workers=2)
    )
    assert marker.is_file(), "the worker was not killed"
    killed = f"pid{marker.read_text()}"
    assert r["clips_failed"] == []
    assert r["clips_covered"] == serial["clips_covered"]  # each clip once, none lost
    assert r["clips"][1]["worker"] != killed  # clip 1 finished on the restarted worker
    assert _rows(r) == _rows(serial)
    _same_metrics(r, serial)


def test_cli_engine_ray_json_equals_serial(tiny_bundle, dataset, ray_runtime, tmp_path):
    out = {}
    for engine in ("serial", "ray"):
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = main(
                [
                    "eval",
                    str(tiny_bundle),
                    "--data",
                    str(dataset),
                    "--engine",
                    engine,
                    "--workers",
                    "2",
                    "--quiet",
                    "--json",
                    "--out",
                    str(tmp_path / engine),
                ]
            )
        assert rc == 0
        out[engine] = json.loads(buf.getvalue())
        assert out[engine]["engine"] == engine and out[engine]["clips_failed"] == []
        assert {"workers", "wall_s"} <= set(out[engine])
        clips = json.loads((tmp_path / engine / "clips.json").read_text())
        assert all("clip_s" in c and "worker" in c for c in clips)
    _same_metrics(out["ray"], out["serial"])


def test_cli_failed_clip_exits_1_with_the_result(tiny_bundle, dataset, capsys):
    rc = main(["eval", str(tiny_bundle), "--data", str(dataset), "--split", "bad", "--json"])
    assert rc == 1
    r = json.loads(capsys.readouterr().out)
    assert r["clips_failed"][0]["clip"] == "corrupt-9" and r["auc"] is not None


def test_engine_ray_without_ray_is_input_error(tiny_bundle, dataset, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    rc = main(["eval", str(tiny_bundle), "--data", str(dataset), "--engine", "ray", "--json"])
    assert rc == 2
    err = json.loads(capsys.readouterr().out)["error"]
    assert "[scale]" in err["message"] and err["source"] == "--engine"


def test_engine_options_are_checked():
    with pytest.raises(InputError, match="--engine"):
        EngineOptions(engine="dask")
    with pytest.raises(InputError, match="--workers"):
        EngineOptions(engine="ray", workers=0)
    with pytest.raises(InputError, match="--address"):
        EngineOptions(engine="serial", address="auto")
    assert EngineOptions(engine="ray", address="auto").ships_bytes
    assert not EngineOptions(engine="ray").ships_bytes


@dataclasses.dataclass(frozen=True)
class _FlakySpec:
    """A worker that raises on its first call for each index listed in ``flaky``."""

    flaky: tuple[int, ...]
    always: tuple[int, ...] = ()

    def build(self):
        seen: set[int] = set()

        def work(index: int, name: str, payload):
            if index in self.always or (index in self.flaky and index not in seen):
                seen.add(index)
                raise InputError(name, "boom")
            return payload * 2

        return work


def test_serial_engine_retries_then_reports():
    eng = SerialEngine(EngineOptions(retries=1))
    items = [(i, f"c{i}", i) for i in range(4)]
    r = eng.map(_FlakySpec(flaky=(1,), always=(2,)), items)
    assert r.values == {0: 0, 1: 2, 3: 6}
    assert r.timings[1]["attempts"] == 2 and r.timings[2]["attempts"] == 2
    assert r.failed == [{"index": 2, "clip": "c2", "error": "InputError: c2: boom"}]
    none = SerialEngine(EngineOptions(retries=0)).map(_FlakySpec(flaky=(1,)), items)
    assert [f["index"] for f in none.failed] == [1]


def test_folder_bytes_round_trip(tiny_bundle, tmp_path):
    fb = FolderBytes.from_dir(tiny_bundle)
    out = fb.materialise(tmp_path)
    assert out.name == Path(tiny_bundle).name
    for rel, data in fb.files:
        assert (out / rel).read_bytes() == data
    assert fb.materialise(tmp_path) == out  # reused
    assert FolderBytes.from_dir(out).digest == fb.digest
    assert error_text(ValueError("a\nb")) == "ValueError: a"


def test_quantize_evaluates_on_ray(tiny_bundle, dataset, serial, ray_runtime, tmp_path):
    """`quantize_bundle(engine=ray)`: its fp32 and int8 end-to-end evaluations (Ray) equal
    serial evaluations of the same bundles."""
    from eventad.quantize import quantizer
    from eventad.quantize.options import QuantOptions

    opts = QuantOptions(calib_frames=4, probe_frames=1, max_auc_drop=1.0, decide="end-to-end")
    out = tmp_path / "int8"
    report = quantizer.quantize_bundle(
        tiny_bundle,
        dataset,
        out,
        opts,
        log=lambda s: None,
        engine=EngineOptions(engine="ray", workers=2),
    )
    assert report["engine"]["engine"] == "ray" and report["engine"]["workers"] == 2
    int8 = evaluate_bundle(out, dataset, "test")
    assert abs(report["auc_fp32"] - serial["auc"]) <= EXACT
    assert abs(report["auc_int8"] - int8["auc"]) <= EXACT


def test_core_imports_do_not_import_ray():
    import subprocess

    code = (
        "import sys, eventad.runtime.eval.worker_pool, eventad.runtime.eval.evaluate, "
        "eventad.runtime.io.dataset_layouts, eventad.commands.eval, eventad.quantize.quantizer; "
        "assert 'ray' not in sys.modules, 'ray imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_bench_eval_keys(tiny_bundle, dataset, ray_runtime, monkeypatch, tmp_path):
    """`eventad bench eval` on the module's clips (its own simulation and export are swapped
    for the fixtures): the issue's keys, and the two engines identical."""
    import argparse

    from eventad.commands import bench_eval

    monkeypatch.setattr(bench_eval, "_dataset", lambda work, n, frames, log: dataset)
    monkeypatch.setattr(bench_eval, "_bundle", lambda work, log: Path(tiny_bundle))
    args = argparse.Namespace(
        clips=4, workers=2, frames=15, work=tmp_path, repeats=1, serial_threads=0, quiet=True
    )
    r = bench_eval.run(args)
    assert r["identical"] is True
    assert {"serial_s", "ray_s", "speedup", "startup_s", "per_clip_s"} <= set(r)
    q = r["serial_s"] / r["ray_s"]  # the inputs are rounded to 1 ms, the ratio to 1e-3
    assert abs(r["speedup"] - q) <= q * (0.0005 / r["serial_s"] + 0.0005 / r["ray_s"]) + 5.1e-4
    proj = r["projection_4677_clips_s"]
    # serial_s is rounded to 1 ms: the projection may differ by 4677 / 4 clips x 0.5 ms
    assert abs(proj["serial"] - 4677 * r["serial_s"] / 4) <= 4677 / 4 * 0.0005 + 0.05
    assert len(r["open_s"]["path"]) == len(r["open_s"]["object_store"]) == 2
    assert "speedup" in bench_eval.format_human(r)
