"""Build int8 candidate bundles from an fp32 bundle and its calibration, with any layers float.

`Int8Builder` prepares once (quant_pre_process of cnn.onnx and head.onnx, calibration ranges
cached per model, graph activation ranges from the observers, graph.onnx's input sizes on the
calibration windows) and then writes a complete, checksummed bundle for any set of float
layers (`build`: cnn.onnx, head.onnx, graph.npz and its QDQ graph.onnx), measures per-output
agreement (`compare`), per-layer sensitivity (`sensitivity`) and fp32 vs int8 times (`timings`).
"""

from __future__ import annotations

import copy
import hashlib
import math
import shutil
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from eventad.export.graph_onnx import write_graph_onnx
from eventad.quantize.accuracy import (
    OutputStats,
    compare_runs,
    component_summary,
    graph_outputs,
    onnx_outputs,
)
from eventad.quantize.calibration import FeedReader, Recording, frame_reader, head_reader
from eventad.quantize.graph_int8 import graph_layer_names, quantize_graph
from eventad.quantize.graph_qdq import build_qdq_graph_onnx
from eventad.quantize.graph_shapes import profile_shapes, shape_stats
from eventad.quantize.head_int8 import HEAD_OP_TYPES, head_spec
from eventad.quantize.onnx_int8 import QdqSpec, preprocess, quantize_qdq, weighted_layers
from eventad.quantize.options import QuantOptions
from eventad.runtime.graph.network import GraphNetwork
from eventad.runtime.model.bundle import MANIFEST, Bundle, load_bundle, new_bundle

COMPONENTS = ("cnn", "head", "graph")
FILES = {"cnn": "cnn.onnx", "head": "head.onnx", "graph": "graph.npz"}
GRAPH_ONNX = "graph.onnx"  # the graph's feature path for TensorRT (quantize/graph_qdq.py)
_COPIED_KEYS = ("config", "sensor", "frame", "cnn", "head", "parity", "macs", "tools", "source")


def cnn_spec(opts: QuantOptions) -> QdqSpec:
    """QDQ settings for cnn.onnx: onnxruntime's default op set (Conv, Add, MaxPool, ...)."""
    return QdqSpec(
        method=opts.method,
        per_channel=opts.per_channel,
        symmetric=opts.symmetric,
        percentile=opts.percentile,
    )


def session(path: str | Path, threads: int | None = None) -> ort.InferenceSession:
    """A CPU onnxruntime session (``threads``: intra-op threads, None: onnxruntime's default),
    made as the runtime makes it (runtime/onnx/sessions.py: int8 QDQ gets the uint8 CPU rewrite)."""
    from eventad.runtime.onnx.sessions import create_session

    return create_session(path, threads=threads, providers="cpu")


def best_time_s(fn: Callable[[Any], Any], inputs: Sequence[Any], reps: int) -> float:
    """Seconds per input: the best of ``reps`` passes over ``inputs`` (after one warm-up call).

    The best pass, not the mean: on a shared machine other work only ever adds time.
    """
    if not inputs:
        return float("nan")
    fn(inputs[0])
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        for x in inputs:
            fn(x)
        best = min(best, (time.perf_counter() - t0) / len(inputs))
    return best


def _feeds(comp: str, probe: Recording) -> list[dict[str, np.ndarray]]:
    return [{"frame": f} for f in probe.frames] if comp == "cnn" else probe.head_feeds


class Int8Builder:
    """Quantized variants of one fp32 bundle (see the module docstring)."""

    def __init__(
        self,
        fp32: Bundle,
        opts: QuantOptions,
        calib: Recording,
        scratch: Path,
        ranges: dict[str, tuple[float, float]],
    ) -> None:
        self.fp32, self.opts, self.calib, self.scratch = fp32, opts, calib, Path(scratch)
        self.ranges = ranges
        self.specs = {"cnn": cnn_spec(opts), "head": head_spec(opts)}
        self.readers: dict[str, FeedReader] = {
            "cnn": frame_reader(calib),
            "head": head_reader(calib),
        }
        self.pre = {
            c: preprocess(fp32.file(FILES[c]), self.scratch / f"{c}.pre.onnx")
            for c in ("cnn", "head")
        }
        self.cache = {c: self.scratch / f"{c}.calibration.json" for c in ("cnn", "head")}
        self.nodes = {
            "cnn": weighted_layers(self.pre["cnn"], "cnn"),
            "head": weighted_layers(self.pre["head"], "head", HEAD_OP_TYPES),
        }
        self.arrays = fp32.graph_arrays()
        self.graph_meta = fp32.manifest["graph"]
        self.shape_stats = shape_stats(calib.graph_dims)  # graph.onnx's, calibration windows
        self.layers = {
            "cnn": list(self.nodes["cnn"]),
            "head": list(self.nodes["head"]),
            "graph": graph_layer_names(self.graph_meta),
        }
        self._fp32_sessions = {c: session(fp32.file(FILES[c])) for c in ("cnn", "head")}
        self._fp32_net = fp32.graph_network()
        self._count = 0
        self._refs: dict[tuple[str, int], list[dict[str, np.ndarray]]] = {}
        self._built: dict[str, tuple[frozenset, Path]] = {}

    # ---- layers ----------------------------------------------------------------------------

    @property
    def all_layers(self) -> list[str]:
        return [name for c in COMPONENTS for name in self.layers[c]]

    def component(self, layer: str) -> str:
        for c in COMPONENTS:
            if layer in self.layers[c]:
                return c
        raise KeyError(layer)

    # ---- writing ---------------------------------------------------------------------------

    def _onnx(
        self, comp: str, out: Path, float_layers: set[str], only: Sequence[str] | None = None
    ) -> Path:
        if not self.cache[comp].is_file() and (float_layers or only is not None):
            # calibrate every tensor first: later variants read the ranges from the cache
            self._onnx(comp, self.scratch / f"{comp}.full.onnx", set()).unlink()
        reader = None if self.cache[comp].is_file() else self.readers[comp]
        exclude = [self.nodes[comp][n] for n in self.layers[comp] if n in float_layers]
        if only is not None:  # every other weighted node float
            keep = {self.nodes[comp][n] for n in only}
            exclude = [v for v in self.nodes[comp].values() if v not in keep]
        return quantize_qdq(
            self.pre[comp],
            out,
            reader,
            self.specs[comp],
            exclude_nodes=exclude,
            cache=self.cache[comp],
        )

    def graph_int8(self, float_layers: Iterable[str]) -> tuple[dict[str, np.ndarray], dict]:
        return quantize_graph(
            self.arrays,
            self.graph_meta,
            self.ranges,
            per_channel=self.opts.per_channel,
            symmetric=self.opts.symmetric,
            float_layers=float_layers,
        )

    def build(
        self,
        float_layers: Iterable[str],
        out: Path | None = None,
        extra_manifest: dict[str, Any] | None = None,
        overwrite: bool = False,
    ) -> Path:
        """Write the int8 bundle with ``float_layers`` in fp32; returns its folder."""
        floats = set(float_layers)
        if out is None:
            self._count += 1
            out = self.scratch / f"candidate-{self._count}"
        with new_bundle(out, overwrite=overwrite) as draft:
            for comp in ("cnn", "head"):
                name = FILES[comp]
                mine = frozenset(n for n in self.layers[comp] if n in floats)
                if len(mine) == len(self.layers[comp]):
                    shutil.copyfile(self.fp32.file(name), draft.path(name, "fp32"))
                    continue
                last = self._built.get(comp)  # same float layers as last time: reuse it
                if last is None or last[0] != mine:
                    if last is not None:
                        last[1].unlink(missing_ok=True)
                    self._count += 1
                    path = self._onnx(
                        comp, self.scratch / f"{comp}-{self._count}.int8.onnx", floats
                    )
                    self._built[comp] = last = (mine, path)
                shutil.copyfile(last[1], draft.path(name, "int8"))
            arrays, meta = self.graph_int8(floats)
            with open(draft.path("graph.npz", meta["precision"]), "wb") as fh:
                np.savez(fh, **arrays)
            model, section, _ = build_qdq_graph_onnx(arrays, meta)  # QDQ where graph.npz is int8
            section["shapes"] = profile_shapes(model, self.shape_stats)
            section["shape_stats"] = self.shape_stats
            write_graph_onnx(model, draft.path("graph.onnx", section["precision"]))
            fm = self.fp32.manifest
            draft.manifest.update({k: copy.deepcopy(fm[k]) for k in _COPIED_KEYS if k in fm})
            draft.manifest["graph"] = meta
            draft.manifest["graph_onnx"] = section
            digest = hashlib.sha256((self.fp32.path / MANIFEST).read_bytes()).hexdigest()
            draft.manifest["source"] = {
                **copy.deepcopy(fm.get("source") or {}),
                "quantized_from": {"bundle": str(self.fp32.path), "manifest_sha256": digest},
            }
            draft.manifest["tools"] = {
                **draft.manifest.get("tools", {}),
                "onnxruntime": ort.__version__,
            }
            draft.manifest["quantization"] = {
                **self.opts.as_dict(),
                "float_layers": sorted(floats),
                "cnn": "onnxruntime quantize_static, QDQ",
                "head": "onnxruntime quantize_static, QDQ on Gemm/MatMul, gates float",
                "graph": "eventad int8 LUT/kernels",
                "graph_onnx": "QDQ: per-tensor activations (the graph kernels' scales), int8 "
                "weights per output column (axis 1), float where graph.npz is float",
            }
            draft.manifest.update(extra_manifest or {})
        return out

    # ---- measuring -------------------------------------------------------------------------

    def _reference(self, comp: str, probe: Recording) -> list[dict[str, np.ndarray]]:
        """fp32 outputs of a component on the probe inputs (computed once per probe)."""
        key = (comp, id(probe))
        if key not in self._refs:
            if comp == "graph":
                self._refs[key] = graph_outputs(self._fp32_net, probe.windows)
            else:
                self._refs[key] = onnx_outputs(self._fp32_sessions[comp], _feeds(comp, probe))
        return self._refs[key]

    def _onnx_stats(self, comp: str, path: Path, probe: Recording) -> dict[str, OutputStats]:
        test = onnx_outputs(session(path), _feeds(comp, probe))
        return compare_runs(zip(self._reference(comp, probe), test, strict=True))

    def _graph_stats(self, net: GraphNetwork, probe: Recording) -> dict[str, OutputStats]:
        test = graph_outputs(net, probe.windows)
        return compare_runs(zip(self._reference("graph", probe), test, strict=True))

    def compare(self, bundle_dir: Path, probe: Recording) -> dict[str, dict[str, Any]]:
        """Per-output agreement of a candidate with fp32 on the probe inputs."""
        b = load_bundle(bundle_dir)
        out: dict[str, dict[str, Any]] = {}
        for comp in ("cnn", "head"):
            stats = self._onnx_stats(comp, b.file(FILES[comp]), probe)
            out[comp] = {
                "outputs": {k: s.as_dict() for k, s in stats.items()},
                **component_summary(stats),
            }
        stats = self._graph_stats(b.graph_network(), probe)
        out["graph"] = {
            "outputs": {k: s.as_dict() for k, s in stats.items()},
            **component_summary(stats),
        }
        return out

    def sensitivity(
        self,
        probe: Recording,
        log: Callable[[str], None] = lambda s: None,
        progress: Callable[[int, int, str], None] | None = None,
    ) -> dict[str, float]:
        """nmse of each layer's component outputs with only that layer int8 (probe inputs).

        ``progress(done, total, layer)`` after each layer.
        """
        out: dict[str, float] = {}
        work = self.scratch / "sensitivity"
        work.mkdir(exist_ok=True)
        total = len(self.all_layers)

        def tick(layer: str) -> None:
            if progress is not None:
                progress(len(out), total, layer)

        for comp in ("cnn", "head"):
            for i, layer in enumerate(self.layers[comp]):
                path = self._onnx(comp, work / f"{comp}-{i}.onnx", set(), only=[layer])
                out[layer] = component_summary(self._onnx_stats(comp, path, probe))["nmse"]
                path.unlink()
                tick(layer)
            log(f"  sensitivity: {comp} {len(self.layers[comp])} layers")
        graph_layers = self.layers["graph"]
        for layer in graph_layers:
            arrays, meta = self.graph_int8(set(graph_layers) - {layer})
            net = GraphNetwork.from_arrays(arrays, meta)
            out[layer] = component_summary(self._graph_stats(net, probe))["nmse"]
            tick(layer)
        log(f"  sensitivity: graph {len(graph_layers)} parts")
        return out

    def timings(self, bundle_dir: Path, probe: Recording, reps: int = 5) -> dict[str, Any]:
        """Seconds per call (`best_time_s`), fp32 vs int8: cnn per frame, head per step, gnn per
        window (graph layers only: the graph structure is built once, outside the timing)."""
        b = load_bundle(bundle_dir)
        out: dict[str, Any] = {}
        for comp in ("cnn", "head"):
            feeds = _feeds(comp, probe)
            s32, s8 = self._fp32_sessions[comp], session(b.file(FILES[comp]))
            out[comp] = {
                "fp32_s": best_time_s(lambda f, s=s32: s.run(None, f), feeds, reps),
                "int8_s": best_time_s(lambda f, s=s8: s.run(None, f), feeds, reps),
            }
        net8 = b.graph_network()
        wins = [(ev, maps, self._fp32_net.structure(ev)) for ev, maps in probe.windows]
        out["gnn"] = {
            "fp32_s": best_time_s(lambda w: self._fp32_net.run(w[0], w[1], w[2]), wins, reps),
            "int8_s": best_time_s(lambda w: net8.run(w[0], w[1], w[2]), wins, reps),
        }
        for v in out.values():
            ok = math.isfinite(v["fp32_s"]) and math.isfinite(v["int8_s"]) and v["int8_s"] > 0
            v["speedup"] = v["fp32_s"] / v["int8_s"] if ok else None
            for k in ("fp32_s", "int8_s"):
                v[k] = v[k] if math.isfinite(v[k]) else None
        return out
