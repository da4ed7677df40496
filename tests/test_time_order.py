"""Events out of time order: one check (eventad.runtime.core.events.check_time_order) on every path,
a clear exit-2 error naming the file, the first offending index and both timestamps, and
``--sort-events`` (a stable sort by t) on the commands that read events."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from eventad.cli import main
from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import (
    EVENT_DTYPE,
    check_time_order,
    first_backward_step,
    sort_by_time,
)
from eventad.runtime.io.readers import open_events
from eventad.runtime.io.readers.npz import read_npz, write_npz
from tests.test_readers import (
    expected_events,
    hand_dat,
    hand_dsec,
    hand_v2e_h5,
    hand_v2e_txt,
)

W, H = 64, 48


def first_back(t) -> int | None:
    """The first i with t[i] < t[i - 1], by a plain loop (the reference)."""
    t = [int(v) for v in t]
    return next((i for i in range(1, len(t)) if t[i] < t[i - 1]), None)


def step_text(t, i: int) -> str:
    """The expected 'index i (t[i-1] = a us > t[i] = b us)' part, regex-escaped."""
    return re.escape(f"index {i} (t[{i - 1}] = {int(t[i - 1])} us > t[{i}] = {int(t[i])} us)")


def time_reversed(ev: np.ndarray, a: int, n: int) -> np.ndarray:
    """``ev`` with about n events from ``a`` in descending time (ties in their order), cut where
    times differ (at least two distinct times) so that a stable sort by t gives ``ev`` back."""
    t = ev["t"]
    starts = np.flatnonzero(np.r_[True, t[1:] != t[:-1]])  # where each timestamp begins
    k = int(np.searchsorted(starts, a))
    a = int(starts[k])
    m = max(int(np.searchsorted(starts, a + n)), k + 2)
    b = int(starts[m]) if m < len(starts) else len(ev)
    out = ev.copy()
    block = ev[a:b]
    out[a:b] = block[np.argsort(-block["t"], kind="stable")]
    return out


def columns(n: int, seed: int = 0):
    """(x, y, t, p01) with strictly increasing t: a stable sort of any permutation restores it."""
    rng = np.random.default_rng(seed)
    x = rng.integers(0, W, n).astype(np.uint16)
    y = rng.integers(0, H, n).astype(np.uint16)
    t = (1000 + 37 * np.arange(n) + rng.integers(0, 30, n)).astype(np.int64)
    p = rng.integers(0, 2, n).astype(np.uint8)
    return x, y, t, p


# -- the one check ------------------------------------------------------------------------------
def test_check_names_index_and_both_timestamps():
    t = np.array([10, 20, 20, 50123, 50001, 7])
    step = first_backward_step(t)
    assert (step.index, step.t_previous_us, step.t_us) == (4, 50123, 50001)
    with pytest.raises(InputError) as e:
        check_time_order(t, "events.h5")
    assert str(e.value) == (
        "events.h5: t: timestamps go backwards at index 4 (t[3] = 50123 us > t[4] = 50001 us); "
        "expected non-decreasing times; pass --sort-events to sort them"
    )
    assert (e.value.source, e.value.field, e.value.exit_code) == ("events.h5", "t", 2)
    # a later slice of a stream: global indices, the previous slice's last time
    step = first_backward_step(np.array([30, 31]), first_index=100, t_previous=40)
    assert (step.index, step.t_previous_us, step.t_us) == (100, 40, 30)
    step = first_backward_step(np.array([40, 41, 39]), first_index=100, t_previous=40)
    assert (step.index, step.t_previous_us, step.t_us) == (102, 41, 39)
    assert first_backward_step(np.array([5, 5, 5]), t_previous=5) is None  # ties are in order
    assert first_backward_step(np.array([], np.int64), t_previous=9) is None


def test_check_does_not_wrap_unsigned_times():
    t = np.array([2**40, 3, 2**63 + 5], dtype=np.uint64)  # a difference would wrap around
    step = first_backward_step(t)
    assert (step.index, step.t_previous_us, step.t_us) == (1, 2**40, 3)
    assert first_backward_step(np.array([3, 2**63 + 5], dtype=np.uint64)) is None


def test_sort_by_time_is_stable():
    ev = np.zeros(6, EVENT_DTYPE)
    ev["t"] = [5, 3, 5, 3, 1, 5]
    ev["x"] = np.arange(6)
    got = sort_by_time(ev)
    assert got["t"].tolist() == [1, 3, 3, 5, 5, 5]
    assert got["x"].tolist() == [4, 1, 3, 0, 2, 5]  # ties keep their file order
    ordered = got.copy()
    assert sort_by_time(ordered) is ordered  # sorted input: no copy


# -- every reader -------------------------------------------------------------------------------
def _write(fmt: str, folder: Path, x, y, t, p) -> Path:
    if fmt == "dsec":
        return hand_dsec(folder / "e.h5", x, y, t, p, ms=False, t_dtype="<i8", size=(W, H))
    if fmt == "v2e-h5":
        return hand_v2e_h5(folder / "e.h5", x, y, t, p)
    if fmt == "v2e-txt":
        return hand_v2e_txt(folder / "e.txt", x, y, t, p)
    if fmt == "dat":
        return hand_dat(folder / "e.dat", x, y, t, p)
    write_npz(folder / "e.npz", expected_events(x, y, t, p), width=W, height=H)
    return folder / "e.npz"


@pytest.mark.parametrize("fmt", ["npz", "dsec", "v2e-h5", "v2e-txt", "dat"])
@pytest.mark.parametrize("at", [399, 455])  # the first step back: on / off a chunk boundary
def test_every_reader_names_the_first_step_back(tmp_path, fmt, at):
    x, y, t, p = columns(1000, seed=at)
    ordered = expected_events(x, y, t, p)
    bad = time_reversed(ordered, at, 100)
    i = first_back(bad["t"])
    assert i == at + 1
    f = _write(fmt, tmp_path, bad["x"], bad["y"], bad["t"], (bad["p"] > 0).astype(np.uint8))
    src = open_events(f, W, H, chunk_events=100)
    with pytest.raises(InputError, match=f"^{re.escape(str(f))}: t: timestamps go backwards at "
                       f"{step_text(bad['t'], i)}; expected non-decreasing times; pass "
                       "--sort-events to sort them$"):  # fmt: skip
        src.read_all()
    with pytest.raises(InputError, match=step_text(bad["t"], i)):
        for _ in src.slices(count=64):
            pass
    np.testing.assert_array_equal(src.read_all(sort_events=True), ordered)
    lo, hi = int(t[200]), int(t[700])  # a time range of the sorted stream
    np.testing.assert_array_equal(
        src.read_all(t_start_us=lo, t_end_us=hi, sort_events=True), ordered[200:700]
    )


def test_read_npz_checks_and_sorts(tmp_path):
    ordered = expected_events(*columns(500, seed=3))
    bad = time_reversed(ordered, 100, 100)
    np.savez(tmp_path / "e.npz", events=bad)
    with pytest.raises(InputError, match=step_text(bad["t"], first_back(bad["t"]))):
        read_npz(tmp_path / "e.npz", W, H)
    np.testing.assert_array_equal(read_npz(tmp_path / "e.npz", W, H, sort_events=True), ordered)


# -- eventad info -------------------------------------------------------------------------------
def test_info_reports_time_order(tmp_path, capsys):
    ordered = expected_events(*columns(3000, seed=5))
    bad = time_reversed(ordered, 1234, 100)
    i = first_back(bad["t"])
    steps = sum(int(bad["t"][k] < bad["t"][k - 1]) for k in range(1, len(bad)))
    write_npz(tmp_path / "bad.npz", bad, width=W, height=H)
    write_npz(tmp_path / "ok.npz", ordered, width=W, height=H)

    assert main(["info", str(tmp_path / "ok.npz"), "--json"]) == 0
    ok = json.loads(capsys.readouterr().out)
    assert ok["time_ordered"] is True and ok["first_backwards"] is None
    assert ok["backward_steps"] == 0

    assert main(["info", str(tmp_path / "bad.npz"), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["time_ordered"] is False and r["backward_steps"] == steps
    assert r["first_backwards"] == {
        "index": i,
        "t_previous_us": int(bad["t"][i - 1]),
        "t_us": int(bad["t"][i]),
    }
    # what needs no order is reported; the p99 window rate (which does) is not
    for key in ("count", "t_first_us", "t_last_us", "x_min", "x_max", "on_fraction"):
        assert r[key] == ok[key], key
    assert r["rate_mean_ev_per_s"] == pytest.approx(ok["rate_mean_ev_per_s"])
    assert r["rate_p99_ev_per_s"] is None and "--sort-events" in r["note"]

    assert main(["info", str(tmp_path / "bad.npz")]) == 0
    human = capsys.readouterr().out
    assert f"goes backwards at index {i} (t[{i - 1}] = {bad['t'][i - 1]} us" in human
    assert "ordered (non-decreasing timestamps)" not in human

    assert main(["info", str(tmp_path / "bad.npz"), "--sort-events", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["sorted"] is True and s["time_ordered"] is False  # the file as stored
    for key in ("count", "t_first_us", "t_last_us", "rate_mean_ev_per_s", "rate_p99_ev_per_s"):
        assert s[key] == ok[key], key


# -- the commands that read events --------------------------------------------------------------
@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    """(a small simulated rush-out clip, the same clip with about 100 events in descending time,
    the first index out of order, the reordered timestamps)."""
    from tests.test_quantize import _write_clip

    root = tmp_path_factory.mktemp("order")
    clip = _write_clip(root / "clip", "rush-out", 2)  # 15 frames, 2% of the events
    ev = np.load(clip / "events.npz")["events"]
    bad = time_reversed(ev, len(ev) // 2, 100)
    assert first_back(bad["t"]) is not None
    assert np.array_equal(sort_by_time(bad), ev)  # sorting gives the simulator's stream back
    reversed_clip = root / "reversed"
    shutil.copytree(clip, reversed_clip)
    np.savez(reversed_clip / "events.npz", events=bad)
    return clip, reversed_clip, first_back(bad["t"]), bad["t"]


def _rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.mark.parametrize("mode", ["batch", "async"])
def test_run_refuses_then_sorts(tiny_bundle, clips, tmp_path, capsys, mode):
    clip, bad, i, t = clips
    capsys.readouterr()
    base = ["run", str(tiny_bundle), "--mode", mode]
    if mode == "async":
        base.append("--max-speed")
    assert main([*base, str(bad), "--json"]) == 2
    out, err = capsys.readouterr()
    events = bad / "events.npz"
    assert err.strip().splitlines()[-1] == (
        f"eventad run: error: {events}: t: timestamps go backwards at index {i} "
        f"(t[{i - 1}] = {t[i - 1]} us > t[{i}] = {t[i]} us); expected non-decreasing times; "
        "pass --sort-events to sort them"
    )
    e = json.loads(out)["error"]
    assert (e["source"], e["field"], e["exit_code"]) == (str(events), "t", 2)
    assert f"index {i} " in e["message"]
    # a loose events file goes through the streaming reader: the same message
    assert main([*base, str(events)]) == 2
    assert f"{events}: t: timestamps go backwards at index {i} " in capsys.readouterr().err

    assert main([*base, str(bad), "--sort-events", "--out", str(tmp_path / "s.jsonl")]) == 0
    assert main([*base, str(clip), "--out", str(tmp_path / "o.jsonl")]) == 0
    sorted_rows, rows = _rows(tmp_path / "s.jsonl"), _rows(tmp_path / "o.jsonl")
    assert len(rows) > 0 and {"t_us", "track_id", "logits"} <= set(rows[0])
    assert sorted_rows == rows  # the same stream: the same rows, bit for bit


def test_eval_refuses_then_sorts(tiny_bundle, clips, tmp_path, capsys):
    clip, bad, i, t = clips
    for name, folder in (("bad", bad), ("ok", clip)):
        (tmp_path / name).mkdir()
        shutil.copytree(folder, tmp_path / name / "c")
        (tmp_path / name / "dataset.json").write_text(
            json.dumps(
                {"format": "eventad-dataset", "format_version": 1, "splits": {"test": ["c"]}}
            )
        )
    capsys.readouterr()
    argv = ["eval", str(tiny_bundle), "--quiet", "--json", "--retries", "0", "--data"]
    assert main([*argv, str(tmp_path / "bad")]) == 2
    msg = json.loads(capsys.readouterr().out)["error"]["message"]
    events = tmp_path / "bad" / "c" / "events.npz"
    assert f"{events}: t: timestamps go backwards at index {i} (t[{i - 1}] = {t[i - 1]} us" in msg
    assert main([*argv, str(tmp_path / "bad"), "--sort-events"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert main([*argv, str(tmp_path / "ok")]) == 0
    want = json.loads(capsys.readouterr().out)
    assert got["counts"] == want["counts"] and got["counts"]["n_objects"] > 0
    for key in ("auc", "ap", "auc_frame", "mtta_s"):
        assert got[key] == want[key], key


def test_profile_events_refuses_then_sorts(tiny_bundle, clips, capsys):
    clip, bad, i, t = clips
    capsys.readouterr()
    argv = ["profile", str(tiny_bundle), "--chip", "paper-orin", "--json", "--events"]
    for path in (bad, bad / "events.npz"):  # a clip folder, an events file
        assert main([*argv, str(path)]) == 2
        assert f"timestamps go backwards at index {i} " in capsys.readouterr().err
    assert main([*argv, str(bad / "events.npz"), "--sort-events"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert main([*argv, str(clip / "events.npz")]) == 0
    want = json.loads(capsys.readouterr().out)
    assert got["stream"]["stats"] == want["stream"]["stats"]  # rates of the same stream
    assert got["stream"]["stats"]["n_events"] == len(t)


def test_convert_refuses_then_writes_sorted(clips, tmp_path, capsys):
    clip, bad, i, _ = clips  # a clip folder: the sensor size comes from its clip.json
    capsys.readouterr()
    assert main(["convert", str(bad), str(tmp_path / "a.h5")]) == 2
    assert f"{bad / 'events.npz'}: t: timestamps go backwards at index {i} " in (
        capsys.readouterr().err
    )
    assert not (tmp_path / "a.h5").exists()
    assert main(["convert", str(bad), str(tmp_path / "a.h5"), "--sort-events"]) == 0
    got = open_events(tmp_path / "a.h5").read_all()
    np.testing.assert_array_equal(got, np.load(clip / "events.npz")["events"])


def test_commands_without_sort_events_point_to_convert(tiny_bundle, clips, tmp_path, capsys):
    """quantize (and train) read clips too but cannot sort: the hint says how to sort a copy."""
    _, bad, i, _ = clips
    capsys.readouterr()
    argv = ["quantize", str(tiny_bundle), "--calib", str(bad), "--out", str(tmp_path / "q")]
    assert main([*argv, "--quiet", "--json"]) == 2
    out, err = capsys.readouterr()
    line = err.strip().splitlines()[-1]
    assert f"{bad / 'events.npz'}: t: timestamps go backwards at index {i} " in line
    assert line.endswith(
        "expected non-decreasing times; this command does not sort: write a sorted copy with "
        "eventad convert IN OUT --sort-events"
    )
    assert "--sort-events to sort them" not in line
    assert json.loads(out)["error"]["message"] == line.removeprefix("eventad quantize: error: ")
    assert main([*argv, "--sort-events"]) == 2  # and it is not a quantize flag
    assert "unrecognized arguments: --sort-events" in capsys.readouterr().err
