"""The report `eventad demo` leaves (eventad/reporting/demo_report.py) and the parity figure.

Inputs are hand-made (scores, latencies, budget, parity gate) around a small simulated clip, so
what each part must show is known here.
"""

from __future__ import annotations

import json
import re

import matplotlib.pyplot as plt
import numpy as np
import pytest

from eventad.cli import main
from eventad.reporting.demo_report import DemoInputs, clip_series, read_scores, write_demo_report
from eventad.reporting.parity_plot import parity_figure
from eventad.runtime.core.errors import InputError
from eventad.runtime.io.clip_folders import read_clip
from tests._capacity import hand_made_budget
from tests.test_budget import tiny_manifest

GATE = {
    "reference": "float64 torch (hand-made)",
    "rule": "max|ours - ref| <= atol + rtol * max|ref| per output",
    "rtol": 1e-4,
    "atol": 1e-6,
    "outputs": {
        "cnn.fusion0": {"max_abs_error": 2e-7, "max_abs_ref": 0.5, "bound": 5.1e-5, "ok": True},
        "head.risk": {"max_abs_error": 3e-6, "max_abs_ref": 0.1, "bound": 1.1e-5, "ok": True},
        "graph.det0": {"max_abs_error": 4e-5, "max_abs_ref": 0.1, "bound": 1.1e-5, "ok": False},
    },
}


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """A demo folder: a 6-frame simulated clip, a checksummed placeholder bundle with a parity
    gate, hand-made scores (track 7 crosses 0.5 at frame 3) and per-frame latencies."""
    from eventad.runtime.model.bundle import new_bundle

    out = tmp_path_factory.mktemp("demo")
    argv = [
        "simulate",
        "--frames",
        "6",
        "--fps",
        "4",
        "--width",
        "160",
        "--height",
        "120",
        "--quiet",
    ]
    assert main([*argv, "--out", str(out / "clip"), "--json"]) == 0
    clip = read_clip(out / "clip")
    m = tiny_manifest()
    with new_bundle(out / "bundle") as draft:
        for name, prec in m.pop("precision").items():
            draft.path(name, prec).write_bytes(name.encode())
        draft.manifest.update(m, sensor=m["config"]["sensor"], frame={}, cnn={}, head={})
        draft.manifest.update(parity={"lut": 1e-9}, parity_gate=GATE)
    times = [int(t) for t in clip.frame_times_us]
    risky = [0.1, 0.2, 0.4, 0.7, 0.9, 0.8]
    other = [0.3, 0.25, 0.2, 0.15, 0.1, 0.05]
    with open(out / "scores.jsonl", "w") as fh:
        for i, t in enumerate(times):
            fh.write(json.dumps({"t_us": t, "frame": i, "track_id": 7, "score": risky[i]}) + "\n")
            if i < 5:  # track 8 leaves before the last frame
                fh.write(json.dumps({"t_us": t, "frame": i, "track_id": 8, "score": other[i]}))
                fh.write("\n")
    stages = {"cnn": [10.0, 12.0, 11.0, 30.0, 9.0, 10.5], "graph": [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]}
    (out / "latency.json").write_text(json.dumps({"unit": "ms", "per": "frame", "stages": stages}))
    inp = DemoInputs(
        out=out,
        clip=out / "clip",
        scores=out / "scores.jsonl",
        latency=out / "latency.json",
        bundle=out / "bundle",
        profile=hand_made_budget(),
    )
    return inp, write_demo_report(inp), times, risky, other, stages


def test_report_holds_the_four_parts(demo):
    inp, r, *_ = demo
    html = (inp.out / "report.html").read_text()
    md = (inp.out / "report.md").read_text()
    assert r["images"] == ["risk.png", "capacity.png", "latency.png", "parity.png"]
    assert re.findall(r'src="([^"]+)"', html) == r["images"]
    for name in r["images"]:
        assert (inp.out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for heading in (
        "Scores over time",
        "Capacity per chip",
        "Latency per stage",
        "Bundle parity and verification",
    ):
        assert f"## {heading}" in md
    assert "fits at normal load: the GPU cnn + head at 45 %" in md  # the capacity verdicts
    assert "| graph.det0 | 4e-05 | 0.1 | 1.1e-05 | NO |" in md  # the gate as recorded
    assert "each file's size and sha256 match" in md


def test_scores_series_is_the_run_rows(demo):
    inp, _, times, risky, other, _ = demo
    series = clip_series(read_clip(inp.clip), read_scores(inp.scores), 0.5)
    assert series["tracks"]["7"] == {"t_us": times, "score": risky}
    assert series["tracks"]["8"]["score"] == other[:5]
    both = [max(a, b) for a, b in zip(risky[:5], other[:5], strict=True)]
    assert series["frame_scores"] == [*both, risky[5]]  # the max over the frame's objects
    assert series["first_alarm_us"] == times[3]  # 0.7 is the first frame score >= 0.5
    gt = read_clip(inp.clip).ground_truth
    assert series["anomaly_start_us"] == gt["anomaly_start_us"]
    assert series["risky_track_ids"] == gt["risky_track_ids"]


def test_latency_table_is_the_samples(demo):
    inp, _, _, _, _, stages = demo
    md = (inp.out / "report.md").read_text()
    for stage, v in stages.items():
        p50, p99 = np.percentile(v, [50, 99])
        assert f"| {stage} | {p50:.2f} | {p99:.2f} | {np.mean(v):.2f} | {max(v):.2f} |" in md


def test_parity_figure_draws_the_gate():
    fig = parity_figure(GATE)
    ax = fig.axes[0]
    bars = {p.get_gid(): p for p in ax.patches if p.get_gid()}
    ticks = {ln.get_gid(): ln for ln in ax.lines if ln.get_gid()}
    for name, e in GATE["outputs"].items():
        p = bars[f"{name}|error"]
        assert p.get_x() + p.get_width() == pytest.approx(e["max_abs_error"], rel=1e-12)
        assert list(ticks[f"{name}|bound"].get_xdata()) == [e["bound"], e["bound"]]
    colours = {n: bars[f"{n}|error"].get_facecolor()[:3] for n in GATE["outputs"]}
    assert colours["graph.det0"] != colours["head.risk"]  # the failing output stands out
    assert "2 of 3 outputs within their bound" in ax.get_title(loc="left")
    plt.close(fig)


def test_bad_inputs_name_the_file(demo, tmp_path):
    inp = demo[0]
    bad = tmp_path / "scores.jsonl"
    bad.write_text('{"t_us": 1, "track_id": 2, "score": 0.5}\n{"t_us": 1, "track_id": 2}\n')
    with pytest.raises(InputError, match=r"scores.jsonl: score: line 2"):
        read_scores(bad)
    with pytest.raises(InputError, match="parity_gate.outputs.head.risk.bound"):
        parity_figure({"outputs": {"head.risk": {"max_abs_error": 1.0, "ok": True}}})
    with pytest.raises(InputError, match="latency.json"):
        write_demo_report(
            DemoInputs(
                tmp_path,
                inp.clip,
                inp.scores,
                tmp_path / "latency.json",
                inp.bundle,
                hand_made_budget(),
            )
        )
