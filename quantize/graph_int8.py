"""Int8 graph layers: activation ranges from the fp32 layers on real windows, int8 weights.

Each of the five stages has three quantizable parts, named ``graph.<stage>.<part>``:
``conv_a`` (input: the stage input x_in), ``conv_b`` (input: h = relu(S_a(x_in))) and ``skip``
(input: x_in, so it shares conv_a's activation scale). Per part:
- weights: root, LUT (mode "lut") or folded kernels (mode "kernel"), skip weight: symmetric int8
  with one scale per output channel (``per_channel``) or per tensor, s = max |w| / 127;
- activations: one scale per part input from calibration (`ActivationObserver`): symmetric
  int8 (s = a / 127, zero point 0) or asymmetric uint8 (s = (hi - lo) / 255, z = rint(-lo / s)),
  where the range comes from the calibration method:
    minmax      a = max |x|, or [min x, max x]
    percentile  a = P_p(|x|), or [P_(100-p)(x), P_p(x)]  (p = 99.999 by default)
    entropy     a = the threshold T minimising KL(P_T || Q_T) over a 2048-bin histogram of |x|
                (P_T: the histogram clipped at T, outliers added to the last bin; Q_T: P_T merged
                into 128 levels and spread back over its non-empty bins; TensorRT's calibration)
Biases stay float32. The detection heads (a per-node 2-layer MLP on stage 4/5, well under 1% of
the graph MACs) stay float32. Array names: docs/quantize.md.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from eventad.runtime.graph.int8_layers import PARTS, ActQuant, quantize_weight
from eventad.runtime.graph.network import GraphNetwork, SplineWeights, spline_conv

HIST_BINS = 2048
ENTROPY_LEVELS = 128
SAMPLE_PER_UPDATE = 1 << 16


def part_name(stage: str, part: str) -> str:
    """Report name of a graph part: ``graph.<stage>.<part>``."""
    return f"graph.{stage}.{part}"


def graph_layer_names(meta: Mapping[str, Any]) -> list[str]:
    """Every quantizable graph part of a bundle's ``graph`` section, in execution order."""
    return [part_name(layer["name"], p) for layer in meta["layers"] for p in PARTS]


# --------------------------------------------------------------------------------------------
# calibration: observe the inputs of the fp32 layers
# --------------------------------------------------------------------------------------------


class ActivationObserver:
    """Running min / max of a tensor and a seeded subsample of its values (for histograms)."""

    def __init__(self, seed: int = 0, per_update: int = SAMPLE_PER_UPDATE) -> None:
        self.lo = np.inf
        self.hi = -np.inf
        self.count = 0
        self._samples: list[np.ndarray] = []
        self._rng = np.random.default_rng(seed)
        self._per_update = per_update

    def update(self, x: np.ndarray) -> None:
        v = np.asarray(x, dtype=np.float32).ravel()
        if v.size == 0:
            return
        self.lo = min(self.lo, float(v.min()))
        self.hi = max(self.hi, float(v.max()))
        self.count += int(v.size)
        if v.size > self._per_update:
            v = v[self._rng.choice(v.size, self._per_update, replace=False)]
        self._samples.append(v.copy())

    @property
    def samples(self) -> np.ndarray:
        return np.concatenate(self._samples) if self._samples else np.zeros(0, np.float32)

    def value_range(
        self, method: str, symmetric: bool, percentile: float = 99.999
    ) -> tuple[float, float]:
        """(lo, hi) to quantize with; symmetric ranges are (-a, a). Empty: (0, 0)."""
        if self.count == 0:
            return 0.0, 0.0
        lo, hi = min(self.lo, 0.0), max(self.hi, 0.0)
        if method == "minmax":
            a = max(-lo, hi)
            return (-a, a) if symmetric else (lo, hi)
        s = self.samples
        if method == "percentile":
            if symmetric:
                a = float(np.percentile(np.abs(s), percentile))
                return -a, a
            return (
                min(float(np.percentile(s, 100 - percentile)), 0.0),
                max(float(np.percentile(s, percentile)), 0.0),
            )
        if method == "entropy":
            t = entropy_threshold(np.abs(s))
            return (-t, t) if symmetric else (max(lo, -t), min(hi, t))
        raise ValueError(f"unknown calibration method {method!r}")


def entropy_threshold(
    abs_values: np.ndarray, bins: int = HIST_BINS, levels: int = ENTROPY_LEVELS
) -> float:
    """Clipping threshold T of |x| minimising KL(P_T || Q_T) (see the module docstring)."""
    a = np.asarray(abs_values, dtype=np.float64)
    amax = float(a.max(initial=0.0))
    if amax <= 0:
        return 0.0
    hist, edges = np.histogram(a, bins=bins, range=(0.0, amax))
    hist = hist.astype(np.float64)
    best_kl, best_i = np.inf, bins
    for i in range(levels, bins + 1):
        p = hist[:i].copy()
        p[-1] += hist[i:].sum()
        nonzero = p > 0
        # merge i bins into `levels` groups, spread each group's mass over its non-empty bins
        group = (np.arange(i) * levels) // i
        mass = np.bincount(group, weights=hist[:i], minlength=levels)
        filled = np.bincount(group, weights=nonzero.astype(np.float64), minlength=levels)
        q = np.where(nonzero, mass[group] / np.maximum(filled[group], 1.0), 0.0)
        ps, qs = p.sum(), q.sum()
        if qs <= 0:
            continue
        pn, qn = p[nonzero] / ps, q[nonzero] / qs
        with np.errstate(divide="ignore"):
            kl = float(np.sum(pn * np.log(pn / np.where(qn > 0, qn, 1e-12))))
        if kl < best_kl:
            best_kl, best_i = kl, i
    return float(edges[best_i])


@dataclasses.dataclass(frozen=True, eq=False)
class _ObservedConv:
    """A float spline conv that records its input (gnn.spline_conv dispatches to ``apply``)."""

    inner: SplineWeights
    observer: ActivationObserver

    def apply(self, x, pos, src, dst, width, height):
        self.observer.update(x)
        return spline_conv(x, pos, src, dst, self.inner, width, height)


def observed_network(
    network: GraphNetwork, seed: int = 0
) -> tuple[GraphNetwork, dict[str, ActivationObserver]]:
    """A copy of the fp32 ``network`` whose spline convs record their inputs.

    Returns (network, observers) with observers keyed ``<stage>.conv_a`` (= the skip input too)
    and ``<stage>.conv_b``.
    """
    observers: dict[str, ActivationObserver] = {}
    stages = []
    for i, st in enumerate(network.stages):
        wrapped = {}
        for j, part in enumerate(("conv_a", "conv_b")):
            conv = getattr(st, part)
            if not isinstance(conv, SplineWeights):
                raise ValueError(f"{st.name}.{part} is not an fp32 layer")
            obs = ActivationObserver(seed=seed * 1009 + 10 * i + j)
            observers[f"{st.name}.{part}"] = obs
            wrapped[part] = _ObservedConv(conv, obs)
        stages.append(dataclasses.replace(st, **wrapped))
    net = copy.copy(network)
    net.stages = stages
    return net, observers


# --------------------------------------------------------------------------------------------
# quantization of graph.npz
# --------------------------------------------------------------------------------------------


def act_quant_from_range(lo: float, hi: float, symmetric: bool) -> ActQuant:
    """Activation quantiser for the range [lo, hi] (see the module docstring)."""
    if symmetric:
        a = max(abs(lo), abs(hi))
        return ActQuant(a / 127.0 if a > 0 else 1.0, 0, "int8")
    lo, hi = min(lo, 0.0), max(hi, 0.0)
    if hi - lo <= 0:
        return ActQuant(1.0, 0, "uint8")
    scale = (hi - lo) / 255.0
    return ActQuant(scale, int(np.clip(np.rint(-lo / scale), 0, 255)), "uint8")


def quantize_graph(
    arrays: Mapping[str, np.ndarray],
    meta: Mapping[str, Any],
    ranges: Mapping[str, tuple[float, float]],
    *,
    per_channel: bool = True,
    symmetric: bool = True,
    float_layers: Iterable[str] = (),
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """int8 graph.npz arrays and ``graph`` manifest section from fp32 ones.

    ``ranges``: calibrated (lo, hi) per ``<stage>.conv_a`` / ``<stage>.conv_b`` input.
    ``float_layers``: part names (``graph.<stage>.<part>``) kept in fp32.
    Each layer entry gains ``precision {part: "int8" | "fp32"}`` and ``quant {part: {act_scale,
    act_zero_point, act_dtype, weights}}``; the section gains ``precision`` ("int8" when any part
    is int8) and ``quantization``.
    """
    keep_float = set(float_layers)
    out: dict[str, np.ndarray] = {}
    new_meta = copy.deepcopy(dict(meta))
    any_int8 = False
    taken: set[str] = set()
    for layer in new_meta["layers"]:
        name, mode = layer["name"], layer["mode"]
        table_key = "lut" if mode == "lut" else "kernel"
        precision, quant = {}, {}
        for part in PARTS:
            key = f"{name}.{part}"
            pname = part_name(name, part)
            src = f"{name}.conv_a" if part == "skip" else key
            if pname in keep_float:
                precision[part] = "fp32"
                continue
            act = act_quant_from_range(*ranges[src], symmetric=symmetric)
            if part == "skip":
                wq, ws = quantize_weight(arrays[f"{key}.weight"], per_channel)
                out[f"{key}.weight_q"], out[f"{key}.weight_scale"] = wq, ws
            else:
                rq, rs = quantize_weight(arrays[f"{key}.root"], per_channel)
                tq, ts = quantize_weight(arrays[f"{key}.{table_key}"], per_channel)
                out[f"{key}.root_q"], out[f"{key}.root_scale"] = rq, rs
                out[f"{key}.{table_key}_q"], out[f"{key}.table_scale"] = tq, ts
                out[f"{key}.bias"] = np.asarray(arrays[f"{key}.bias"], np.float32)
            taken.update(k for k in arrays if k.startswith(f"{key}.") and k != f"{name}.skip.bias")
            precision[part] = "int8"
            quant[part] = {
                "act_scale": float(act.scale),
                "act_zero_point": int(act.zero_point),
                "act_dtype": act.dtype,
                "weights": "int8 symmetric, per output channel"
                if per_channel
                else "int8 symmetric, per tensor",
            }
            any_int8 = True
        layer["precision"] = precision
        layer["quant"] = quant
    for k, v in arrays.items():  # fp32 parts, skip biases, detection heads
        if k not in taken and k not in out:
            out[k] = v
    new_meta["precision"] = "int8" if any_int8 else "fp32"
    return out, new_meta


def int8_nbytes(arrays: Mapping[str, np.ndarray]) -> int:
    """Total bytes of the arrays (what graph.npz holds, before zip overhead)."""
    return int(sum(np.asarray(v).nbytes for v in arrays.values()))
