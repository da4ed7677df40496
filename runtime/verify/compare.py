"""Stage-by-stage comparison of a bundle with outputs recorded from the training framework.

This is Polygraphy's ``--load-outputs`` for this model: a reference folder holds, per stage, the
inputs the published code received and the outputs it produced (the format of
``shared/golden/<set>/seed<N>/``, defined in docs/verify.md). Each stage runs the bundle's own
runtime path (onnxruntime sessions, the numpy graph layers) on the reference's inputs of that
stage, so a difference is located where it arises, not wherever it first shows.

Comparisons:
- structural outputs (edges as sets, pooling assignments, node counts, which objects are scored)
  must match exactly;
- float outputs pass when ``max|ours - ref| <= factor * gap + 4 eps32 max|ref|`` where ``gap`` is
  the recorded float32-vs-float64 distance of the reference itself for that array
  (``meta.json`` -> ``files.<npz>.f32_vs_f64.<array>.max_abs``): a float32 implementation that
  sums in another order lands within a small multiple of the reference's own float32 error.
  ``factor`` defaults to 10 (the fixture README's suggestion); the 4 eps32 term only matters for
  arrays the reference computes exactly (a recorded gap of 0).
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from eventad.runtime.core.errors import InputError

EPS32 = float(np.finfo(np.float32).eps)
REFERENCE_FILES = ("cnn", "graph", "objects", "head", "e2e")


@dataclass
class Reference:
    """A reference folder: ``meta.json`` plus any of cnn/graph/objects/head/e2e ``.npz``."""

    path: Path
    meta: dict[str, Any]
    files: dict[str, Path]

    def arrays(self, name: str) -> dict[str, np.ndarray]:
        """All arrays of ``<name>.npz`` (no pickles)."""
        path = self.files[name]
        try:
            with np.load(path, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except (ValueError, OSError, zipfile.BadZipFile) as exc:
            raise InputError(path, f"not a readable npz archive ({exc})") from None

    def gap(self, name: str, array: str) -> float | None:
        """Recorded max|f32 - f64| of ``array`` in ``<name>.npz`` (None if not recorded)."""
        entry = self.meta.get("files", {}).get(f"{name}.npz", {}).get("f32_vs_f64", {})
        value = entry.get(array, {}).get("max_abs")
        return None if value is None else float(value)


def open_reference(path: str | Path) -> Reference:
    """Read a reference folder; InputError (exit 2) when it is not one."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(path, "no such reference folder")
    mpath = path / "meta.json"
    if not mpath.is_file():
        raise InputError(mpath, "missing (a reference folder has meta.json; see docs/verify.md)")
    try:
        meta = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(mpath, f"not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise InputError(mpath, "", expected="a JSON object", got=type(meta).__name__)
    files = {n: path / f"{n}.npz" for n in REFERENCE_FILES if (path / f"{n}.npz").is_file()}
    if not files:
        raise InputError(
            path, f"no reference arrays (expected any of {', '.join(REFERENCE_FILES)} .npz)"
        )
    return Reference(path, meta, files)


def need(arrays: dict[str, np.ndarray], source: Path, *names: str) -> list[np.ndarray]:
    """The named arrays, or InputError naming the first missing one."""
    out = []
    for n in names:
        if n not in arrays:
            raise InputError(source, "missing array", field=n)
        out.append(arrays[n])
    return out


@dataclass
class Check:
    """One compared array (or structure)."""

    name: str
    passed: bool
    max_abs: float = 0.0
    max_rel: float = 0.0
    tolerance: float = 0.0
    detail: str = ""

    def to_dict(self) -> dict[str, Any]:
        d = {
            "pass": self.passed,
            "max_abs": self.max_abs,
            "max_rel": self.max_rel,
            "tolerance": self.tolerance,
        }
        if self.detail:
            d["detail"] = self.detail
        return d


@dataclass
class StageResult:
    """All checks of one stage; passes when every check does."""

    name: str
    checks: list[Check] = field(default_factory=list)
    error: str | None = None

    @property
    def passed(self) -> bool:
        return self.error is None and all(c.passed for c in self.checks)

    def to_dict(self) -> dict[str, Any]:
        finite = [c for c in self.checks]
        d: dict[str, Any] = {
            "pass": self.passed,
            "max_abs": max((c.max_abs for c in finite), default=0.0),
            "max_rel": max((c.max_rel for c in finite), default=0.0),
            "checks": {c.name: c.to_dict() for c in self.checks},
        }
        if self.error:
            d["error"] = self.error
        return d


def compare_float(
    name: str, ours: np.ndarray, ref: np.ndarray, gap: float | None, factor: float
) -> Check:
    """Float comparison with the tolerance of the module docstring."""
    ours = np.asarray(ours)
    ref = np.asarray(ref)
    if ours.shape != ref.shape:
        return Check(
            name, False, float("inf"), float("inf"), 0.0, f"shape {ours.shape} vs {ref.shape}"
        )
    scale = float(np.max(np.abs(ref))) if ref.size else 0.0
    tol = factor * (gap or 0.0) + 4 * EPS32 * scale
    diff = np.abs(ours.astype(np.float64) - ref.astype(np.float64))
    max_abs = float(diff.max()) if diff.size else 0.0
    max_rel = max_abs / scale if scale > 0 else max_abs
    detail = "" if gap is not None else "no recorded f32-vs-f64 gap: tolerance 4 eps32 max|ref|"
    return Check(name, bool(max_abs <= tol), max_abs, max_rel, tol, detail)


def compare_exact(name: str, ours: np.ndarray, ref: np.ndarray) -> Check:
    """Exact equality of integer/bool structure (shape and every element)."""
    ours = np.asarray(ours)
    ref = np.asarray(ref)
    if ours.shape != ref.shape:
        return Check(
            name, False, float("inf"), float("inf"), 0.0, f"shape {ours.shape} vs {ref.shape}"
        )
    bad = int(np.count_nonzero(ours != ref))
    detail = f"{bad} of {ref.size} differ" if bad else ""
    return Check(name, bad == 0, float(bad), bad / max(ref.size, 1), 0.0, detail)


def compare_edge_sets(name: str, src: np.ndarray, dst: np.ndarray, ref: np.ndarray) -> Check:
    """Edges (src -> dst) as sets against ``ref`` [2, E]; order is reported, not required."""
    ours = np.stack([np.asarray(src, np.int64), np.asarray(dst, np.int64)])
    ref = np.asarray(ref, np.int64)
    width = int(max(ours.max(initial=0), ref.max(initial=0))) + 1
    a = np.unique(ours[0] * width + ours[1])
    b = np.unique(ref[0] * width + ref[1])
    missing = np.setdiff1d(b, a).size
    extra = np.setdiff1d(a, b).size
    same_order = ours.shape == ref.shape and bool(np.array_equal(ours, ref))
    detail = (
        f"{ref.shape[1]} reference edges, {ours.shape[1]} ours; missing {missing}, extra {extra}"
    )
    detail += "; same order" if same_order else "; order differs"
    return Check(name, missing == 0 and extra == 0, float(missing + extra), 0.0, 0.0, detail)


Stage = Callable[[Any, Reference, float, str], StageResult | None]


def verify_bundle(
    bundle: Any,
    reference: Reference,
    *,
    factor: float = 10.0,
    stages: dict[str, Stage],
    graph_engine: str = "numba",
) -> dict[str, Any]:
    """Run every stage whose reference file is present. JSON: {"stages": {...}, "pass": bool}.

    ``graph_engine``: the graph features' engine ("numba" or "onnx": graph.onnx in
    onnxruntime); the structure is the numpy one either way."""
    results: dict[str, Any] = {}
    for name, stage in stages.items():
        res = stage(bundle, reference, factor, graph_engine)
        if res is None:  # the stage's reference file is absent
            continue
        results[name] = res.to_dict()
    return {
        "reference": str(reference.path),
        "factor": factor,
        "graph_engine": graph_engine,
        "stages": results,
        "pass": bool(results) and all(r["pass"] for r in results.values()),
    }
