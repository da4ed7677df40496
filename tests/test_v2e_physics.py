"""Physics of the v2e pixel model (sim/v2e.py): counts, rates, refractory period, timestamps.

References are computed here from the model's equations (docs: shared/reference/events.md),
not from the emulator's internals, except where a per-pixel random threshold is needed.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import EVENT_DTYPE
from eventad.sim.v2e import PRESETS, V2EEmulator, V2EParams, emulate, lin_log, rgb_to_luma

W, H = 40, 30
QUIET = dict(leak_rate_hz=0.0, shot_noise_rate_hz=0.0, cutoff_hz=0.0)


def _counts(events: np.ndarray, width: int = W, height: int = H) -> np.ndarray:
    return np.bincount(
        events["y"].astype(np.int64) * width + events["x"], minlength=width * height
    ).reshape(height, width)


def _base(lo: float = 40.0, hi: float = 120.0) -> np.ndarray:
    """A smooth brightness ramp above the lin-log knee (code values)."""
    return np.tile(np.linspace(lo, hi, W), (H, 1))


def test_lin_log_values():
    x = np.array([0.0, 10.0, 20.0, 21.0, 255.0])
    y = lin_log(x)
    assert y[0] == 0.0
    assert y[1] == pytest.approx(10 * math.log(20) / 20, abs=1e-8)
    assert y[2] == pytest.approx(math.log(20), abs=1e-8)  # continuous at the knee
    assert y[3] == pytest.approx(math.log(21), abs=1e-8)
    assert y[4] == pytest.approx(math.log(255), abs=1e-8)
    assert np.all(np.round(y, 8) == y)


@pytest.mark.parametrize("k", [1, 3, 6])
def test_log_step_gives_k_events_per_pixel(k):
    sigma = 0.02
    p = V2EParams(sigma_thres=sigma, **QUIET)
    emu = V2EEmulator(W, H, p, seed=3)
    x0 = _base()
    delta = (k + 0.5) * p.pos_thres  # a step of k and a half nominal thresholds
    emu.feed(x0, 0)
    ev = emu.feed(x0 * math.exp(delta), 50_000)
    assert np.all(ev["p"] == 1)
    n = _counts(ev)
    # k events give or take the threshold spread: the extremes of delta / thr over 4 sigma
    lo = math.floor(delta / (p.pos_thres + 4 * sigma))
    hi = math.floor(delta / (p.pos_thres - 4 * sigma))
    assert n.min() >= lo and n.max() <= hi
    assert abs(n.mean() - k) < 0.25
    # with no spread every pixel gives exactly k
    emu0 = V2EEmulator(W, H, V2EParams(sigma_thres=0.0, **QUIET), seed=3)
    emu0.feed(x0, 0)
    assert np.all(_counts(emu0.feed(x0 * math.exp(delta), 50_000)) == k)


def test_step_down_gives_off_events_and_remainder_is_kept():
    p = V2EParams(sigma_thres=0.0, **QUIET)
    emu = V2EEmulator(W, H, p, seed=0)
    x0 = _base()
    emu.feed(x0, 0)
    # 2.5 thresholds down: 2 OFF events, 0.5 threshold kept as remainder
    ev = emu.feed(x0 * math.exp(-2.5 * 0.2), 10_000)
    assert np.all(ev["p"] == -1) and np.all(_counts(ev) == 2)
    # another 0.6 threshold down: remainder 0.5 + 0.6 = 1.1 -> one more OFF event
    ev = emu.feed(x0 * math.exp(-3.1 * 0.2), 20_000)
    assert np.all(ev["p"] == -1) and np.all(_counts(ev) == 1)


def test_linear_region_below_knee():
    # below code value 20 the response is linear: 2 -> 10 is 8 * ln(20)/20 = 1.198 log units
    emu = V2EEmulator(W, H, V2EParams(sigma_thres=0.0, **QUIET), seed=0)
    emu.feed(np.full((H, W), 2.0), 0)
    ev = emu.feed(np.full((H, W), 10.0), 10_000)
    assert np.all(_counts(ev) == math.floor(8 * math.log(20) / 20 / 0.2))


def test_timestamps_spread_over_the_interval():
    emu = V2EEmulator(W, H, V2EParams(sigma_thres=0.0, **QUIET), seed=0)
    x0 = _base()
    # left half steps by 2.5 thresholds, right half by 5.5: N = 5 slots of 10 ms
    gain = np.ones((H, W))
    gain[:, : W // 2] = math.exp(2.5 * 0.2)
    gain[:, W // 2 :] = math.exp(5.5 * 0.2)
    emu.feed(x0, 1_000)
    ev = emu.feed(x0 * gain, 51_000)
    assert np.all(np.diff(ev["t"]) >= 0)
    left = ev[ev["x"] < W // 2]
    right = ev[ev["x"] >= W // 2]
    assert set(left["t"].tolist()) == {11_000, 21_000}  # slots 1, 2 of 5
    assert set(right["t"].tolist()) == {11_000, 21_000, 31_000, 41_000, 51_000}


def _static_run(
    params: V2EParams, level: float, n_frames: int, dt_us: int, size=(32, 32), seed=0
) -> np.ndarray:
    h, w = size
    frame = np.full((h, w), level)
    emu = V2EEmulator(w, h, params, seed=seed)
    chunks = []
    for i in range(n_frames + 1):
        chunks.append(emu.feed(frame, i * dt_us))
    return np.concatenate(chunks)


@pytest.mark.parametrize("level", [0.0, 255.0])
def test_shot_noise_rate_matches(level):
    rate = 20.0
    p = V2EParams(shot_noise_rate_hz=rate, leak_rate_hz=0.0, cutoff_hz=0.0)
    n_frames, dt_us, pixels = 400, 10_000, 32 * 32
    ev = _static_run(p, level, n_frames, dt_us)
    duration = n_frames * dt_us * 1e-6
    inten01 = (level + 20) / 275
    expected = rate * (1 - 0.75 * inten01)  # factor 0.25 at full intensity
    measured = ev.size / (pixels * duration)
    assert measured == pytest.approx(expected, rel=0.10)
    on_fraction = np.mean(ev["p"] == 1)
    assert 0.45 < on_fraction < 0.55


def test_leak_rate_matches():
    rate = 2.0
    p = V2EParams(leak_rate_hz=rate, shot_noise_rate_hz=0.0, cutoff_hz=0.0)
    n_frames, dt_us, pixels = 800, 10_000, 32 * 32
    ev = _static_run(p, 100.0, n_frames, dt_us)
    measured = ev.size / (pixels * n_frames * dt_us * 1e-6)
    assert measured == pytest.approx(rate, rel=0.10)
    assert np.all(ev["p"] == 1)  # the reference leaks down: ON events
    # not synchronised: events spread over many frame times
    assert np.unique(ev["t"]).size > n_frames // 2


def test_no_leak_no_noise_static_scene_is_silent():
    ev = _static_run(PRESETS["clean"], 100.0, 50, 10_000)
    assert ev.size == 0


def test_refractory_period_never_violated():
    refr = 500
    p = V2EParams(refractory_us=refr, shot_noise_rate_hz=200.0, leak_rate_hz=1.0)
    rng = np.random.default_rng(5)
    frames = rng.uniform(30, 220, size=(120, 16, 16))  # flicker every 200 us
    times = np.arange(120) * 200
    ev = emulate(frames, times, 16, 16, p, seed=1)
    assert ev.size > 0
    order = np.lexsort((ev["t"], ev["y"], ev["x"]))
    s = ev[order]
    same = (s["x"][1:] == s["x"][:-1]) & (s["y"][1:] == s["y"][:-1])
    gaps = np.diff(s["t"])[same]
    assert gaps.min() >= refr
    free = emulate(
        frames,
        times,
        16,
        16,
        V2EParams(refractory_us=0, shot_noise_rate_hz=200.0, leak_rate_hz=1.0),
        seed=1,
    )
    assert free.size > ev.size  # the dead time did drop events


def test_timestamps_sorted_and_inside_their_frame_interval():
    rng = np.random.default_rng(2)
    base = rng.uniform(20, 230, size=(H, W + 60))
    emu = V2EEmulator(W, H, PRESETS["noisy"], seed=4)
    t_prev = None
    total = 0
    for i in range(30):
        t = 7_000 + i * 33_333
        ev = emu.feed(base[:, 2 * i : 2 * i + W], t)
        assert ev.dtype == EVENT_DTYPE
        if t_prev is None:
            assert ev.size == 0
        elif ev.size:
            assert np.all(np.diff(ev["t"]) >= 0)
            assert ev["t"].min() > t_prev and ev["t"].max() <= t
            assert ev["x"].max() < W and ev["y"].max() < H
            assert set(np.unique(ev["p"]).tolist()) <= {-1, 1}
        total += ev.size
        t_prev = t
    assert total > 0


def test_bandwidth_depends_on_intensity():
    # cutoff 30 Hz, 1 ms frames: a dim pixel follows a log step more slowly than a bright one
    p = V2EParams(cutoff_hz=30.0, sigma_thres=0.0, leak_rate_hz=0.0, shot_noise_rate_hz=0.0)
    emu = V2EEmulator(2, 1, p, seed=0)
    x0 = np.array([[25.0, 150.0]])
    x1 = x0 * math.exp(1.0)  # a step of 5 thresholds
    emu.feed(x0, 0)
    m = 5
    ev = np.concatenate([emu.feed(x1, 1_000 * (i + 1)) for i in range(m)])
    n = _counts(ev, 2, 1)[0]
    tau = 1 / (2 * math.pi * 30.0)
    eps = np.minimum(1.0, (x1[0] + 20) / 275 * 1e-3 / tau)  # from the new frame's intensity
    followed = 1.0 * (1 - (1 - eps) ** m)  # first-order response after m frames
    assert n.tolist() == np.floor(followed / 0.2 + 1e-9).astype(int).tolist()
    assert n[0] < n[1]


def test_deterministic_by_seed():
    rng = np.random.default_rng(0)
    frames = rng.uniform(20, 200, size=(10, H, W))
    times = np.arange(10) * 10_000
    a = emulate(frames, times, W, H, PRESETS["noisy"], seed=7)
    b = emulate(frames, times, W, H, PRESETS["noisy"], seed=7)
    c = emulate(frames, times, W, H, PRESETS["noisy"], seed=8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_rgb_to_luma_matches_opencv():
    rgb = np.random.default_rng(1).integers(0, 256, size=(8, 9, 3), dtype=np.uint8)
    ours = rgb_to_luma(rgb)
    ref = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    assert np.abs(ours - ref).max() <= 0.51


@pytest.mark.parametrize(
    ("frame", "t", "field"),
    [
        (np.zeros((H, W + 1)), 10, "shape"),
        (np.full((H, W), -1.0), 10, "values"),
        (np.zeros((H, W)), 0, "t_us"),
    ],
)
def test_bad_frames_raise_input_error(frame, t, field):
    emu = V2EEmulator(W, H, seed=0)
    emu.feed(np.zeros((H, W)), 0)
    with pytest.raises(InputError, match=field):
        emu.feed(frame, t)


@pytest.mark.parametrize(
    ("name", "value"),
    [("pos_thres", 0.0), ("sigma_thres", -1.0), ("shot_noise_rate_hz", float("nan"))],
)
def test_bad_params_raise_input_error(name, value):
    with pytest.raises(InputError, match=name):
        V2EParams(**{name: value})
