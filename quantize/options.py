"""Options of `eventad quantize`, validated once (InputError names the flag)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from eventad.runtime.core.errors import InputError

METHODS = ("minmax", "entropy", "percentile")
DECIDE = ("auto", "end-to-end", "per-output")
MIN_CALIB_FRAMES = 2
MIN_RESAMPLES = 100


@dataclass(frozen=True)
class QuantOptions:
    """How a bundle is quantized.

    method: activation calibration (``minmax`` = observed range, ``entropy`` = TensorRT-style
      KL-divergence threshold, ``percentile`` = the ``percentile``-th percentile of |x|).
    per_channel: one weight scale per output channel (else one per tensor).
    symmetric: activations symmetric int8 with zero zero-points (TensorRT's rule); off:
      asymmetric uint8 activations (what onnxruntime's x86 kernels prefer; not TensorRT-ready).
    max_auc_drop: largest allowed object-AUC drop (fp32 - int8) on the held-out split.
    calib_frames: frames used for calibration (spread over the calibration clips).
    eval_split: the held-out split of a dataset used for the end-to-end comparison.
    probe_frames: frames per split recorded for the per-output comparisons and sensitivity.
    percentile: for method ``percentile``.
    max_float_layers: stop the fallback after this many layers (None: until every layer).
    seed: seeds the calibration subsampling and the bootstrap.
    decide: what decides the fallback. ``end-to-end``: the AUC drop on the held-out split;
      ``per-output``: every component's cosine (smallest over its outputs, probe inputs) >=
      ``min_cosine``; ``auto``: end to end when the bootstrap interval of the AUC drop is no
      wider than ``max_auc_drop``, else per output (the split cannot resolve the limit).
    min_cosine: the per-output criterion. cosine c and nmse relate as nmse ~ 2 (1 - c) for
      small errors: 0.99 ~ nmse 0.02 (17 dB signal to quantization noise). A heuristic.
    bootstrap: resamples of the bootstrap interval of the AUC drop (over clips, 95 %).
    """

    method: str = "minmax"
    per_channel: bool = True
    symmetric: bool = True
    max_auc_drop: float = 0.01
    calib_frames: int = 32
    eval_split: str = "test"
    probe_frames: int = 4
    percentile: float = 99.999
    max_float_layers: int | None = None
    seed: int = 0
    decide: str = "auto"
    min_cosine: float = 0.99
    bootstrap: int = 1000

    def __post_init__(self) -> None:
        if self.decide not in DECIDE:
            raise InputError("--decide", "", expected=" | ".join(DECIDE), got=repr(self.decide))
        mc = self.min_cosine
        if (
            isinstance(mc, bool)
            or not isinstance(mc, int | float)
            or not math.isfinite(mc)
            or not 0 < mc <= 1
        ):
            raise InputError("--min-cosine", "", expected="a number in (0, 1]", got=repr(mc))
        if self.method not in METHODS:
            raise InputError(
                "--method",
                "unknown calibration method",
                expected=" | ".join(METHODS),
                got=repr(self.method),
            )
        if (
            isinstance(self.max_auc_drop, bool)
            or not isinstance(self.max_auc_drop, int | float)
            or not math.isfinite(self.max_auc_drop)
            or not 0 <= self.max_auc_drop <= 1
        ):
            raise InputError(
                "--max-auc-drop", "", expected="a number in [0, 1]", got=repr(self.max_auc_drop)
            )
        for flag, value, low in (
            ("--calib-frames", self.calib_frames, MIN_CALIB_FRAMES),
            ("--probe-frames", self.probe_frames, 1),
            ("--bootstrap", self.bootstrap, MIN_RESAMPLES),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise InputError(flag, "", expected=f"an integer >= {low}", got=repr(value))
        if not 50.0 < float(self.percentile) <= 100.0:
            raise InputError("--percentile", "", expected="50 < p <= 100", got=self.percentile)
        mfl = self.max_float_layers
        if mfl is not None and (isinstance(mfl, bool) or not isinstance(mfl, int) or mfl < 0):
            raise InputError(
                "--max-float-layers",
                "",
                expected="an integer >= 0",
                got=repr(self.max_float_layers),
            )
        if not isinstance(self.eval_split, str) or not self.eval_split:
            raise InputError("--eval-split", "", expected="a split name", got=repr(self.eval_split))

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}
