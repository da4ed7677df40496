"""The export parity gate: every exported output against a float64 torch reference.

For each output ``o`` (CNN maps, head outputs, graph-branch outputs) the deployed float32 path
(onnxruntime for cnn.onnx / head.onnx, the numpy LUT graph network for graph.npz) must satisfy

    max |ours - ref| <= atol + rtol * max |ref|

where ``ref`` is the same model in float64 (``copy.deepcopy(model).double()``, inputs upcast),
i.e. an estimate of the exact function. The bound scales with the output's magnitude (the old
fixed 1e-4 failed outputs of size 145 at a relative error of 1e-6), like Polygraphy's
``--atol/--rtol`` (which compares ``|a-b| <= atol + rtol*|b|`` per element; we use ``max|ref|``
so an output's near-zero elements do not need absolute accuracy beyond its own scale).

Defaults, derived rather than tuned:
- ``rtol = 1024 * eps32 = 1.22e-4``: float32 rounding (eps32 = 2^-23 = 1.19e-7) accumulates
  roughly like ``sqrt(n)`` per reduction of n terms and adds up over the depth; the widest
  reductions are ~4.6k terms (3x3x512 convs, sqrt = 68) over ~15 dependent stages, about
  10^3 eps. Measured f32-vs-f64 gaps are 1e-6 relative (paper config: layer3/4 maps 1.3e-5 /
  3.0e-5 at max 15.5 / 25.2; graph outputs 8.6e-6 at max 11.5; shared/golden/README.md
  records <= 2e-6 relative for the published code), so this is about 100x the observed gap,
  room for onnxruntime's different kernels, and it still catches any real defect (a wrong
  weight or op moves outputs by percent).
- ``atol = 8 * eps32 = 9.5e-7``: the floor for outputs whose reference is ~0 everywhere.
Widen with ``eventad export --parity-rtol/--parity-atol``.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass

import numpy as np
import torch

from eventad.runtime.core.errors import EventADError

EPS32 = float(np.finfo(np.float32).eps)
PARITY_RTOL = 1024 * EPS32
PARITY_ATOL = 8 * EPS32


class ParityError(EventADError):
    """An exported model does not reproduce the PyTorch module within tolerance."""


@dataclass
class OutputParity:
    """One output's figures: ``max_abs_error <= bound = atol + rtol * max_abs_ref``."""

    name: str
    max_abs_error: float
    max_abs_ref: float
    bound: float
    ok: bool

    @property
    def relative(self) -> float:
        return self.max_abs_error / self.max_abs_ref if self.max_abs_ref > 0 else 0.0


def check_output(
    name: str, ours: np.ndarray, ref: np.ndarray, *, rtol: float, atol: float
) -> OutputParity:
    """Compare one output (any shape) with its float64 reference; shape differences fail."""
    ours = np.asarray(ours, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    scale = float(np.max(np.abs(ref), initial=0.0))
    bound = atol + rtol * scale
    if ours.shape != ref.shape:
        return OutputParity(name, float("inf"), scale, bound, False)
    err = float(np.max(np.abs(ours - ref), initial=0.0))
    return OutputParity(name, err, scale, bound, bool(err <= bound))  # NaN fails


class ParityReport:
    """All outputs' figures; `raise_if_failed` makes a failure an export error."""

    def __init__(self, rtol: float, atol: float) -> None:
        self.rtol, self.atol = rtol, atol
        self.outputs: list[OutputParity] = []

    def add(self, name: str, ours: np.ndarray, ref: np.ndarray) -> OutputParity:
        """Add ``name``; a repeated name keeps the worst case (largest error/bound ratio)."""
        new = check_output(name, ours, ref, rtol=self.rtol, atol=self.atol)
        for i, old in enumerate(self.outputs):
            if old.name == name:
                if _ratio(new) > _ratio(old):
                    self.outputs[i] = new
                return self.outputs[i]
        self.outputs.append(new)
        return new

    def worst(self, prefix: str) -> float:
        """Largest max-abs error among outputs named ``prefix.*``."""
        return max(
            (o.max_abs_error for o in self.outputs if o.name.startswith(prefix + ".")), default=0.0
        )

    def to_dict(self) -> dict:
        return {
            "reference": "float64 torch (model.double()), same inputs",
            "rule": "max|ours - ref| <= atol + rtol * max|ref| per output",
            "rtol": self.rtol,
            "atol": self.atol,
            "outputs": {
                o.name: {k: v for k, v in asdict(o).items() if k != "name"} for o in self.outputs
            },
        }

    def raise_if_failed(self) -> None:
        bad = [o for o in self.outputs if not o.ok]
        if not bad:
            return
        parts = [
            f"{o.name}: max abs error {o.max_abs_error:.3g} > {o.bound:.3g} = atol {self.atol:.3g}"
            f" + rtol {self.rtol:.3g} x max|ref| {o.max_abs_ref:.3g}"
            for o in bad
        ]
        raise ParityError(
            f"parity gate failed for {len(bad)} output(s): "
            + "; ".join(parts[:4])
            + " (float64 torch reference; widen with --parity-rtol / --parity-atol)"
        )


def _ratio(o: OutputParity) -> float:
    return o.max_abs_error / o.bound if o.bound > 0 else float("inf")


def double_model(model: torch.nn.Module) -> torch.nn.Module:
    """A float64 copy in eval mode; the graph branch's float32 basis weights are upcast too."""
    m64 = copy.deepcopy(model).double().eval()
    graph = getattr(m64, "graph", None)
    if graph is not None and hasattr(graph, "stage_inputs"):
        plain = type(graph).stage_inputs

        def stage_inputs64(graphs, _g=graph):
            return [(*t[:-1], t[-1].double()) for t in plain(_g, graphs)]

        graph.stage_inputs = stage_inputs64  # instance attribute: this copy only
    return m64
