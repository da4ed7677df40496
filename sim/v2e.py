"""The v2e pixel model (Hu, Delbruck et al. 2021): intensity frames -> DVS events.

Per pixel, for each new frame (8-bit code values ``x`` in [0, 255], time ``t`` in microseconds,
``dt = t - t_prev`` in seconds):

1. lin-log conversion: ``y = x * ln(20) / 20`` for ``x <= 20`` else ``ln(x)``, rounded to 1e-8.
2. intensity-dependent first-order low-pass (off when ``cutoff_hz <= 0``):
   ``tau = 1 / (2 pi cutoff_hz)``, ``inten01 = (x + 20) / 275``,
   ``eps = min(1, inten01 * dt / tau)``, ``lp <- (1 - eps) lp + eps y``.
3. leak: the reference drifts down by ``dt * leak_rate_i * pos_thres * j`` where ``leak_rate_i``
   is log-normal around ``leak_rate_hz`` (spread ``leak_rate_spread_decades``, normalised to mean
   ``leak_rate_hz``) and ``j = max(0, 1 + leak_jitter_fraction * N(0, 1))`` is drawn per pixel
   and frame. With leak on, each reference starts a uniform random fraction of its ON threshold
   below the signal, so leak events of different pixels are not synchronised.
4. events: ``diff = lp - ref``; ``n_on = floor(max(diff, 0) / thr_on_i)``,
   ``n_off = floor(max(-diff, 0) / thr_off_i)``; the reference moves by whole thresholds (the
   remainder is kept). Thresholds ``thr_i ~ Normal(nominal, sigma_thres)`` clamped to >= 0.01,
   drawn once per pixel. The k-th event of a pixel in this interval gets
   ``t_prev + ceil(k * dt_us / N)`` with ``N`` the largest count of any pixel (so the last slot
   is the frame time).
5. shot noise: per pixel and frame an ON (and, exclusively, an OFF) event with probability
   ``(shot_noise_rate_hz / 2) * dt * (1 - (1 - 0.25) * inten01)`` (a factor 0.25 at full
   intensity), at a uniform random time in ``(t_prev, t]``. Shot-noise events leave the reference
   unchanged, so the noise rate equals the set rate.
6. refractory period: an event (signal or noise) within ``refractory_us`` of the pixel's last
   emitted event is dropped (the reference still moves: the change was seen, the event lost).

Output events use ``eventad.runtime.core.events.EVENT_DTYPE`` (p = -1 / +1), sorted by t (ties in
pixel raster order). Everything is vectorised over pixels and deterministic for a given seed
and sequence of frames.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import EVENT_DTYPE

LIN_LOG_KNEE = 20.0  # 8-bit code value below which the conversion is linear
MIN_THRESHOLD = 0.01  # per-pixel thresholds are clamped to at least this (log units)
SHOT_NOISE_BRIGHT_FACTOR = 0.25  # shot-noise rate factor at full intensity (inten01 = 1)
_NEVER = np.iinfo(np.int64).min // 4  # "no event yet" timestamp


@dataclass(frozen=True)
class V2EParams:
    """Emulator parameters (defaults: the v2e defaults). Thresholds are in log-intensity units."""

    pos_thres: float = 0.2  # nominal ON threshold
    neg_thres: float = 0.2  # nominal OFF threshold
    sigma_thres: float = 0.03  # per-pixel threshold spread (standard deviation)
    cutoff_hz: float = 300.0  # photoreceptor bandwidth at full intensity; <= 0: no low-pass
    leak_rate_hz: float = 0.01  # leak events per pixel per second (ON)
    leak_rate_spread_decades: float = 0.1  # log-normal spread of the per-pixel leak rate
    leak_jitter_fraction: float = 0.1  # per-frame multiplicative jitter of the leak drift
    shot_noise_rate_hz: float = 0.001  # shot-noise events per pixel per second (ON + OFF)
    refractory_us: int = 500  # dead time after an event, microseconds

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise InputError(
                    "v2e parameters", "", field=f.name, expected="a number", got=repr(value)
                )
            if not math.isfinite(value):
                raise InputError(
                    "v2e parameters", "", field=f.name, expected="a finite number", got=value
                )
        for name in ("pos_thres", "neg_thres"):
            if getattr(self, name) < MIN_THRESHOLD:
                raise InputError(
                    "v2e parameters",
                    "",
                    field=name,
                    expected=f">= {MIN_THRESHOLD}",
                    got=getattr(self, name),
                )
        for name in (
            "sigma_thres",
            "leak_rate_hz",
            "leak_rate_spread_decades",
            "leak_jitter_fraction",
            "shot_noise_rate_hz",
            "refractory_us",
        ):
            if getattr(self, name) < 0:
                raise InputError(
                    "v2e parameters", "", field=name, expected=">= 0", got=getattr(self, name)
                )
        if not isinstance(self.refractory_us, int):
            object.__setattr__(self, "refractory_us", int(round(self.refractory_us)))

    def to_dict(self) -> dict[str, float | int]:
        return dataclasses.asdict(self)


PRESETS: dict[str, V2EParams] = {
    "default": V2EParams(),
    # ideal sensor: small threshold spread, unlimited bandwidth, no leak, no shot noise
    "clean": V2EParams(sigma_thres=0.02, cutoff_hz=0.0, leak_rate_hz=0.0, shot_noise_rate_hz=0.0),
    # limited bandwidth, leak events and shot noise
    "noisy": V2EParams(sigma_thres=0.05, cutoff_hz=30.0, leak_rate_hz=0.1, shot_noise_rate_hz=5.0),
}


def preset(name: str) -> V2EParams:
    """The parameters of a named preset: ``default``, ``clean`` or ``noisy``."""
    if name not in PRESETS:
        raise InputError("--preset", "", expected=" or ".join(PRESETS), got=repr(name))
    return PRESETS[name]


def lin_log(x: np.ndarray) -> np.ndarray:
    """v2e lin-log conversion of code values ``x`` (float64 [H, W]), rounded to 1e-8."""
    x = np.asarray(x, dtype=np.float64)
    lin = x * (math.log(LIN_LOG_KNEE) / LIN_LOG_KNEE)
    out = np.where(x <= LIN_LOG_KNEE, lin, np.log(np.maximum(x, LIN_LOG_KNEE)))
    return np.round(out, 8)


def rgb_to_luma(rgb: np.ndarray) -> np.ndarray:
    """ITU-R BT.601 luma of RGB code values (uint8 or float [H, W, 3]) -> float32 [H, W]."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise InputError("frame", "", field="shape", expected="[H, W, 3] RGB", got=rgb.shape)
    w = np.array([0.299, 0.587, 0.114], dtype=np.float32)
    return rgb.astype(np.float32) @ w


class V2EEmulator:
    """Streaming v2e emulator for a ``width`` x ``height`` sensor.

    ``feed(frame, t_us)`` takes frames in time order; the first frame only initialises the
    pixel state (no events). The state is private; one emulator per stream.
    """

    def __init__(
        self, width: int, height: int, params: V2EParams | None = None, seed: int = 0
    ) -> None:
        if width <= 0 or height <= 0:
            raise InputError(
                "v2e", "", field="sensor", expected="width, height > 0", got=f"{width}x{height}"
            )
        self.width = int(width)
        self.height = int(height)
        self.params = params if params is not None else V2EParams()
        self._rng = np.random.default_rng(seed)
        p = self.params
        shape = (self.height, self.width)
        rng = self._rng
        self._thr_on = np.maximum(rng.normal(p.pos_thres, p.sigma_thres, shape), MIN_THRESHOLD)
        self._thr_off = np.maximum(rng.normal(p.neg_thres, p.sigma_thres, shape), MIN_THRESHOLD)
        s = p.leak_rate_spread_decades * math.log(10.0)
        self._leak_rate = p.leak_rate_hz * np.exp(s * rng.standard_normal(shape) - 0.5 * s * s)
        self._leak_phase = self._rng.random(shape) if p.leak_rate_hz > 0 else None
        self._lp: np.ndarray | None = None
        self._ref: np.ndarray | None = None
        self._t_prev: int | None = None
        self._last_t = np.full(self.width * self.height, _NEVER, dtype=np.int64)

    @property
    def thresholds(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the per-pixel (ON, OFF) thresholds, float64 [H, W]."""
        return self._thr_on.copy(), self._thr_off.copy()

    def _check_frame(self, frame: np.ndarray) -> np.ndarray:
        frame = np.asarray(frame)
        if frame.shape != (self.height, self.width):
            raise InputError(
                "frame",
                "",
                field="shape",
                expected=f"[{self.height}, {self.width}] grayscale (see rgb_to_luma)",
                got=list(frame.shape),
            )
        if frame.dtype == np.uint8:
            return frame.astype(np.float64)
        if not np.issubdtype(frame.dtype, np.number):
            raise InputError("frame", "", field="dtype", expected="uint8 or float", got=frame.dtype)
        x = frame.astype(np.float64)
        if not np.all(np.isfinite(x)) or x.min() < 0:
            raise InputError(
                "frame",
                "",
                field="values",
                expected="finite code values >= 0 (255 = full scale)",
                got=f"{np.nanmin(x)}..{np.nanmax(x)}",
            )
        return x

    def feed(self, frame: np.ndarray, t_us: int) -> np.ndarray:
        """Add one grayscale frame (code values, [H, W]) at ``t_us``; return its events.

        ``frame``: uint8, or float code values >= 0 (255 is full scale; brighter values are
        allowed and treated as full scale by the bandwidth and shot-noise terms).

        Returns the events of the interval (t_prev, t_us] as an EVENT_DTYPE array sorted by t.
        """
        x = self._check_frame(frame)
        t_us = int(t_us)
        log_new = lin_log(x)
        if self._t_prev is None:
            self._lp = log_new.copy()
            self._ref = log_new.copy()
            if self._leak_phase is not None:
                self._ref -= self._leak_phase * self._thr_on
            self._t_prev = t_us
            return np.empty(0, dtype=EVENT_DTYPE)
        if t_us <= self._t_prev:
            raise InputError(
                "frame",
                "timestamps must increase",
                field="t_us",
                expected=f"> {self._t_prev}",
                got=t_us,
            )
        return self._step(x, log_new, t_us)

    def _step(self, x: np.ndarray, log_new: np.ndarray, t_us: int) -> np.ndarray:
        p = self.params
        t_prev = self._t_prev
        dt_us = t_us - t_prev
        dt = dt_us * 1e-6
        inten01 = (x + 20.0) / 275.0
        lp, ref = self._lp, self._ref
        if p.cutoff_hz > 0:
            tau = 1.0 / (2.0 * math.pi * p.cutoff_hz)
            eps = np.minimum(1.0, inten01 * (dt / tau))
            lp += eps * (log_new - lp)
        else:
            lp[...] = log_new
        if p.leak_rate_hz > 0:
            drift = dt * p.pos_thres * self._leak_rate
            if p.leak_jitter_fraction > 0:
                jitter = 1.0 + p.leak_jitter_fraction * self._rng.standard_normal(drift.shape)
                drift = drift * np.maximum(jitter, 0.0)
            ref -= drift
        diff = lp - ref
        n_on = np.floor(np.maximum(diff, 0.0) / self._thr_on)
        n_off = np.floor(np.maximum(-diff, 0.0) / self._thr_off)
        ref += n_on * self._thr_on - n_off * self._thr_off
        counts = (n_on + n_off).astype(np.int64).ravel()

        # signal events: the k-th event of a pixel at slot k of N
        pix = np.flatnonzero(counts)
        c = counts[pix]
        n_max = int(c.max()) if c.size else 0
        rep = np.repeat(pix, c)
        first = np.repeat(np.cumsum(c) - c, c)
        k = np.arange(rep.size, dtype=np.int64) - first + 1
        t_sig = t_prev + (-((-k * dt_us) // max(n_max, 1)))
        p_sig = np.where(n_on.ravel()[rep] > 0, 1, -1).astype(np.int8)

        # shot noise, merged into the pixel-major order of the signal events
        if p.shot_noise_rate_hz > 0:
            prob = (
                (p.shot_noise_rate_hz / 2.0)
                * dt
                * (1.0 - (1.0 - SHOT_NOISE_BRIGHT_FACTOR) * np.minimum(inten01, 1.0))
            )
            prob = np.minimum(prob, 0.5).ravel()
            u = self._rng.random(prob.size)
            on = u < prob
            noise_pix = np.flatnonzero(u < 2.0 * prob)
            if noise_pix.size:
                t_noise = self._rng.integers(t_prev + 1, t_us + 1, size=noise_pix.size)
                p_noise = np.where(on[noise_pix], 1, -1).astype(np.int8)
                span = dt_us + 1
                key_sig = rep * span + (t_sig - t_prev)
                key_noise = noise_pix * span + (t_noise - t_prev)
                order = np.argsort(key_noise, kind="stable")
                at = np.searchsorted(key_sig, key_noise[order], side="right")
                rep = np.insert(rep, at, noise_pix[order])
                t_sig = np.insert(t_sig, at, t_noise[order])
                p_sig = np.insert(p_sig, at, p_noise[order])
        self._t_prev = t_us
        return self._refractory_and_pack(rep, t_sig, p_sig, t_prev)

    def _refractory_and_pack(
        self, pix: np.ndarray, t: np.ndarray, pol: np.ndarray, t_prev: int
    ) -> np.ndarray:
        """Apply the refractory period and sort by t.

        ``pix``/``t`` come in pixel-major order (by pixel, then time). An event is dropped when it
        lies within ``refractory_us`` of the pixel's last kept event (this or earlier frames).
        """
        if pix.size == 0:
            return np.empty(0, dtype=EVENT_DTYPE)
        last = self._last_t
        group_end = np.empty(pix.size, dtype=bool)
        group_end[-1] = True
        np.not_equal(pix[1:], pix[:-1], out=group_end[:-1])
        refr = self.params.refractory_us
        if refr > 0:
            prev_t = np.empty_like(t)
            prev_t[1:] = t[:-1]
            first = np.empty(pix.size, dtype=bool)
            first[0] = True
            first[1:] = group_end[:-1]
            prev_t[first] = last[pix[first]]
            bad = t - prev_t < refr
            if bad.any():
                keep = self._refractory_slow(pix, t, bad, first)
                pix, t, pol = pix[keep], t[keep], pol[keep]
                group_end = np.empty(pix.size, dtype=bool)
                if pix.size:
                    group_end[-1] = True
                    np.not_equal(pix[1:], pix[:-1], out=group_end[:-1])
        last[pix[group_end]] = t[group_end]
        t_rel = t - (t_prev + 1)
        if t_rel.size and t_rel.max() <= np.iinfo(np.uint16).max:
            order = np.argsort(t_rel.astype(np.uint16), kind="stable")  # radix sort
        else:
            order = np.argsort(t, kind="stable")
        out = np.empty(pix.size, dtype=EVENT_DTYPE)
        pix = pix[order]
        out["x"] = pix % self.width
        out["y"] = pix // self.width
        out["t"] = t[order]
        out["p"] = pol[order]
        return out

    def _refractory_slow(
        self, pix: np.ndarray, t: np.ndarray, bad: np.ndarray, first: np.ndarray
    ) -> np.ndarray:
        """Exact sequential refractory filter over the pixels with a too-close pair; keep mask."""
        refr = self.params.refractory_us
        group = np.cumsum(first) - 1
        group_bad = np.zeros(int(group[-1]) + 1, dtype=bool)
        group_bad[group[bad]] = True
        idx_all = np.flatnonzero(group_bad[group])
        keep = np.ones(pix.size, dtype=bool)
        keep[idx_all] = False
        sub_first = first[idx_all]
        starts = np.flatnonzero(sub_first)
        sizes = np.diff(np.append(starts, idx_all.size))
        last = self._last_t.copy()
        for r in range(int(sizes.max())):
            idx = idx_all[starts[sizes > r] + r]
            ok = t[idx] - last[pix[idx]] >= refr
            idx = idx[ok]
            keep[idx] = True
            last[pix[idx]] = t[idx]
        return keep


def emulate(
    frames: Iterable[np.ndarray],
    times_us: Sequence[int],
    width: int,
    height: int,
    params: V2EParams | None = None,
    seed: int = 0,
) -> np.ndarray:
    """Run the emulator over grayscale frames at ``times_us``; all events, sorted by t."""
    emu = V2EEmulator(width, height, params, seed)
    chunks = [emu.feed(frame, t) for frame, t in zip(frames, times_us, strict=False)]
    if len(chunks) != len(times_us):
        raise InputError(
            "frames", "", field="count", expected=f"{len(times_us)} frames", got=len(chunks)
        )
    return np.concatenate(chunks) if chunks else np.empty(0, dtype=EVENT_DTYPE)
