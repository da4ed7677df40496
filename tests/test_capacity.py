"""The capacity figure and verdict lines (eventad/reporting/capacity*.py) and `profile`'s view.

The figure is checked by reading back what it drew (bar extents from the matplotlib artists,
identified by their gid) against a hand-made budget, and against the rows of a real budget.
"""

from __future__ import annotations

import json

import matplotlib.pyplot as plt
import pytest
from matplotlib.lines import Line2D

from eventad.cli import main
from eventad.reporting.capacity import capacity_rows, verdict_line
from eventad.reporting.capacity_plot import capacity_figure, plot_capacity
from eventad.runtime.capacity.budget import BudgetOptions, StreamLoad, budget_report
from eventad.runtime.capacity.chip_profiles import load_profile
from eventad.runtime.core.errors import InputError
from tests._capacity import hand_made_budget
from tests.test_budget import CHIP, CPU_BLOCK, bundle, tiny_manifest  # noqa: F401 (fixture)

LEVELS = ("normal", "p99", "peak")


def _key(row: dict) -> str:
    return row["name"] + (f" [{row['power_mode']}]" if row["power_mode"] else "")


def _engine_values(row: dict) -> dict[str, dict[str, float]]:
    """What the budget row says, per engine (bandwidth included) and level."""
    out = {k: e["utilisation"] for k, e in (row.get("engines") or {}).items()}
    if row.get("bandwidth"):
        out["bandwidth"] = row["bandwidth"]["utilisation"]
    return out


def _drawn(fig) -> dict[str, tuple[object, object]]:
    """gid -> (axes, patch) of every bar the figure drew."""
    return {p.get_gid(): (ax, p) for ax in fig.axes for p in ax.patches if p.get_gid()}


@pytest.fixture
def figure():
    fig = capacity_figure(hand_made_budget())
    yield fig
    plt.close(fig)


def test_plotted_values_equal_the_hand_made_budget(figure):
    budget = hand_made_budget()
    drawn = _drawn(figure)
    expected = {}
    for row in budget["chips"]:
        for engine, util in _engine_values(row).items():
            for lvl in LEVELS:
                expected[f"{_key(row)}|{engine}|{lvl}"] = util[lvl]
        mx = (row.get("max_events_per_s") or {}).get("events_per_s")
        if mx is not None:
            expected[f"{_key(row)}|max_events_per_s"] = mx
    assert set(drawn) == set(expected)  # nothing missing, nothing extra
    for gid, value in expected.items():
        _, p = drawn[gid]
        assert p.get_x() + p.get_width() == pytest.approx(value, rel=1e-12), gid


def test_binding_engine_is_marked(figure):
    budget = hand_made_budget()
    drawn = _drawn(figure)
    texts = {t.get_gid(): t for ax in figure.axes for t in ax.texts if t.get_gid()}
    for row in budget["chips"]:
        key, binding = _key(row), row["binding_engine"]
        if binding is None:
            assert f"{key}|binds" not in texts
            continue
        marked = [g for g, (_, p) in drawn.items() if g.startswith(key + "|") and p.get_lw() > 0]
        assert marked == [f"{key}|{binding['p99']}|p99"]  # the verdict load's binding engine
        _, bar = drawn[marked[0]]
        assert texts[f"{key}|binds"].get_position()[1] == pytest.approx(
            bar.get_y() + bar.get_height() / 2
        )
    # chip-a binds on the gpu at normal load but on the cpu at p99: the p99 one is marked
    assert budget["chips"][0]["binding_engine"]["normal"] == "gpu"


def test_hundred_percent_line_and_paper_rows_apart(figure):
    drawn = _drawn(figure)
    util_axes = {ax for g, (ax, _) in drawn.items() if not g.endswith("max_events_per_s")}
    assert len(util_axes) == 2  # the chips, and the paper's rows
    for ax in util_axes:
        assert any(isinstance(ln, Line2D) and list(ln.get_xdata()) == [1.0, 1.0] for ln in ax.lines)
    paper = {ax for g, (ax, _) in drawn.items() if g.startswith("paper-x|")}
    chips = {ax for g, (ax, _) in drawn.items() if g.startswith("chip-")}
    assert len(paper) == 2 and not paper & chips  # own utilisation and rate panels


def test_efficiency_is_labelled_measured_or_assumed(figure):
    labels = [t.get_text() for ax in figure.axes for t in ax.get_yticklabels()]
    assert "gpu: cnn + head  (e 0.5 measured)" in labels
    assert "cpu: graph  (e 0.02 assumed)" in labels
    assert "DRAM bandwidth  (e 0.7 assumed)" in labels
    assert "total: graph + cnn + head  (gather 0.1 assumed, dense 0.5 assumed)" in labels


def test_verdict_lines():
    rows = {c.key: c for c in capacity_rows(hand_made_budget())}
    assert verdict_line(rows["chip-a"]) == (
        "fits at normal load: the GPU cnn + head at 45 %; p99 bound by the CPU graph stage, "
        "1.7x over"
    )
    assert verdict_line(rows["chip-a [15W]"]) == (
        "fits at p99 load: DRAM bandwidth at 93 %; peak bound by DRAM bandwidth, 1.31x over"
    )
    assert verdict_line(rows["chip-b"]).startswith("not judged")
    assert verdict_line(rows["paper-x"]) == (
        "does not fit: the single total engine 2.5x over at normal load, 7.5x over at p99"
    )
    assert rows["paper-x"].paper and not rows["chip-a"].paper


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda b: b["chips"][0].pop("binding_engine"), "chips[0].binding_engine"),
        (
            lambda b: b["chips"][1]["binding_engine"].update(p99="dla"),
            "chips[1].binding_engine.p99",
        ),
        (
            lambda b: b["chips"][0]["engines"]["gpu"]["utilisation"].pop("peak"),
            "chips[0].engines.gpu.utilisation.peak",
        ),
        (lambda b: b["chips"][2]["bandwidth"].pop("utilisation"), "chips[2].bandwidth.utilisation"),
        (lambda b: b.pop("chips"), "chips"),
    ],
)
def test_bad_budget_names_the_field(edit, field):
    budget = hand_made_budget()
    edit(budget)
    with pytest.raises(InputError) as exc:
        capacity_figure(budget, source="p.json")
    assert str(exc.value).startswith(f"p.json: {field}"), str(exc.value)


def test_figure_of_a_real_budget(tmp_path):
    """budget_report's rows carry what the figure reads; the drawn bars are those numbers."""
    chip = tmp_path / "test-chip.toml"
    chip.write_text(CHIP.format(tops=0.5, gbps=50.0) + CPU_BLOCK.format(cpu_tops=0.01, cores=4))
    profiles = [
        load_profile(chip),
        load_profile("jetson-agx-orin-64gb"),
        load_profile("paper-orin"),
    ]
    report = budget_report(
        tiny_manifest(), StreamLoad.fixed(2e5, peak_rate=8e5), profiles, BudgetOptions()
    )
    for row in report["chips"]:
        lvl = report["options"]["verdict_load"]
        be = row["binding_engine"]
        assert row["binds"].startswith("bandwidth" if be[lvl] == "bandwidth" else be[lvl])
        utils = _engine_values(row)
        assert row["binding_utilisation"][lvl] == pytest.approx(max(u[lvl] for u in utils.values()))
    test_chip = report["chips"][0]
    cpu_eff = test_chip["engines"]["cpu"]["efficiency"]
    assert [(e["factor"], e["value"]) for e in cpu_eff] == [("cpu_gather_efficiency", 0.02)]
    assert not cpu_eff[0]["measured"]  # the CPU block's factor is an assumption
    assert test_chip["efficiency_basis"]["gather"]["factor"] == "cpu_gather_efficiency"
    paper = report["chips"][-1]
    assert [e["factor"] for e in paper["engines"]["total"]["efficiency"]] == [
        "gather_efficiency",
        "dense_efficiency",
    ]
    fig = capacity_figure(report)
    drawn = _drawn(fig)
    for row in report["chips"]:
        for engine, util in _engine_values(row).items():
            for lvl in LEVELS:
                _, p = drawn[f"{_key(row)}|{engine}|{lvl}"]
                assert p.get_x() + p.get_width() == pytest.approx(util[lvl], rel=1e-12)
    plt.close(fig)
    out = plot_capacity(report, tmp_path / "cap.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_measured_efficiency_is_labelled_measured(tmp_path):
    """A host profile's factors (assumption = false) are 'measured' in the row and the figure."""
    text = CHIP.replace("assumption = true", 'assumption = false\nsource = "calibrated"')
    path = tmp_path / "test-chip.toml"
    path.write_text(text.format(tops=1.0, gbps=100.0))
    report = budget_report(
        tiny_manifest(), StreamLoad.fixed(1e5), [load_profile(path)], BudgetOptions()
    )
    (row,) = report["chips"]
    (eng,) = row["engines"].values()
    assert [e["measured"] for e in eng["efficiency"]] == [True, True]
    assert row["bandwidth"]["efficiency"]["measured"] is True
    fig = capacity_figure(report)
    labels = [t.get_text() for ax in fig.axes for t in ax.get_yticklabels()]
    plt.close(fig)
    assert any("gather 0.1 measured, dense 0.5 measured" in t for t in labels)


# --------------------------------------------------------------------------- eventad profile


def test_profile_human_verdicts_and_wide(capsys, bundle):  # noqa: F811
    base = ["profile", str(bundle), "--chip", "jetson-agx-orin-64gb,paper-orin", "--rate", "1e6"]
    assert main(base) == 0
    out = capsys.readouterr().out
    assert "need@eff" not in out and "does it fit, and what binds" in out
    before, paper = out.split("the paper's own analysis rows")
    assert "jetson-agx-orin-64gb" in before and "paper-orin" not in before
    assert "paper-orin" in paper.split("paper:")[0]
    assert main([*base, "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    caps = {c.key: c for c in capacity_rows(r)}
    for row in r["chips"]:
        assert row["verdict_line"] == verdict_line(caps[_key(row)])
        assert row["verdict_line"] in out
        for key in ("required_tops", "required_peak_tops", "utilisation", "binds", "latency"):
            assert key in row  # --json keeps its content
    assert main([*base, "--wide"]) == 0
    wide = capsys.readouterr().out
    assert "need@eff normal/p99" in wide and "bw util normal/p99" in wide


def test_profile_chart_is_the_capacity_figure(capsys, bundle, tmp_path):  # noqa: F811
    out = tmp_path / "cap.png"
    argv = ["profile", str(bundle), "--chip", "jetson-agx-orin-64gb", "--rate", "1e6"]
    assert main([*argv, "--chart", str(out), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["chart"] == str(out) and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main([*argv, "--chart", str(tmp_path / "cap.svg")]) == 2
    assert "--chart" in capsys.readouterr().err
