"""`quantize_bundle`: an fp32 bundle + real clips -> an int8 bundle that stays accurate, and proof.

1. Check the inputs (an fp32 bundle, calibration clips of the bundle's sensor, enough frames,
   a held-out split that is not the calibration split) before any work or output.
2. Calibrate: run the fp32 runtime loop over ``calib_frames`` frames of the calibration clips,
   keeping the CNN frames, the head steps and the graph layers' input ranges
   (`eventad.quantize.calibration`). Record probe inputs the same way on the held-out split.
3. Quantize every layer (cnn.onnx, head.onnx in QDQ; graph.npz int8, graph.onnx in QDQ) into a
   candidate bundle.
4. Compare per output on the probe inputs and end to end on the held-out split
   (`eventad.runtime.eval.evaluate.evaluate_bundle`, fp32 and int8 alike).
5. If the AUC drop exceeds ``max_auc_drop``: rank the layers by sensitivity and return them to
   float one at a time until it holds (`eventad.quantize.accuracy.fallback_search`); if it never
   holds, AccuracyError (exit 2) and no output.
6. Write the chosen candidate as the output bundle (temporary folder + rename, manifest last)
   with quant_report.json / .md inside it (not listed in the manifest: not a model file).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from eventad.export.graph_onnx import GRAPH_QDQ_OPS
from eventad.quantize.accuracy import (
    AccuracyError,
    FallbackResult,
    FallbackStep,
    bisect_search,
    end_to_end_delta,
    rank_by_sensitivity,
)
from eventad.quantize.bootstrap import DropInterval, auc_drop_interval
from eventad.quantize.builder import FILES, GRAPH_ONNX, Int8Builder
from eventad.quantize.calibration import DataSource, open_data, read_clips, record, slices
from eventad.quantize.eval_cache import cache_key, cached_evaluation
from eventad.quantize.head_int8 import gate_report
from eventad.quantize.options import QuantOptions
from eventad.quantize.report import _default, cpu_features, write_report
from eventad.quantize.trt_check import all_profiles, check_onnx, trtexec_commands
from eventad.runtime.core.errors import InputError
from eventad.runtime.core.progress import Progress
from eventad.runtime.eval.worker_pool import EngineOptions, open_engine
from eventad.runtime.model.bundle import MANIFEST, Bundle, load_bundle, new_bundle


def check_fp32(bundle: Bundle) -> None:
    """InputError unless every file of the bundle is fp32 and it is not a quantized bundle."""
    src = bundle.path / MANIFEST
    for name, prec in bundle.precision.items():
        if prec != "fp32":
            raise InputError(
                src,
                "quantize needs an fp32 bundle",
                field=f"precision.{name}",
                expected="'fp32'",
                got=repr(prec),
            )
    if "quantization" in bundle.manifest:
        raise InputError(
            src,
            "quantize needs an fp32 bundle (this one was written by `eventad quantize`)",
            field="quantization",
        )


def _eval_paths(data: DataSource, split: str) -> list[Path] | None:
    if data.kind != "dataset":
        return None
    if split not in data.splits or not data.splits[split]:
        raise InputError(
            data.path / "dataset.json",
            "no such (or empty) held-out split",
            field="--eval-split",
            expected=" | ".join(sorted(k for k, v in data.splits.items() if v)),
            got=repr(split),
        )
    if split == data.calib_split:
        raise InputError(
            "--eval-split",
            "the held-out split must not be the calibration split",
            expected=f"a split other than {data.calib_split!r}",
            got=repr(split),
        )
    return list(data.splits[split])


def _evaluate(
    bundle_dir: Path,
    data: DataSource,
    split: str,
    progress: Callable[[int, int, str], None] | None = None,
    engine: Any = None,
) -> dict[str, Any]:
    """`evaluate_bundle` on ``split`` on ``engine`` (the open engine of the `quantize_bundle`
    call; None = serial). Every clip must be scored: candidates are compared
    on the same clips, so a failed clip is an InputError naming it (not a partial metric)."""
    from eventad.runtime.eval.evaluate import evaluate_bundle

    try:
        ev = evaluate_bundle(bundle_dir, data.path, split, progress=progress, engine=engine)
    except InputError as exc:
        raise InputError(
            data.path, f"split {split!r} cannot be evaluated ({exc})", field="--eval-split"
        ) from None
    if ev["clips_failed"]:
        first = ev["clips_failed"][0]
        raise InputError(
            data.path,
            f"split {split!r}: {len(ev['clips_failed'])} clip(s) failed, first {first['clip']} "
            f"({first['error']}); the fallback loop compares bundles on every clip",
            field="--eval-split",
        )
    return ev


def _step_text(st: FallbackStep | None) -> str:
    if st is None:
        return "not checked"
    if st.auc_drop is not None and "min_cosine" not in st.metrics:
        return f"AUC drop {st.auc_drop:+.4f}"
    return f"min cosine {st.metrics.get('min_cosine', float('nan')):.5f}"


def _layer_rows(
    builder: Int8Builder,
    float_layers: tuple[str, ...],
    sensitivity: dict[str, float] | None,
    result: FallbackResult | None,
    criterion: str,
) -> list[dict[str, Any]]:
    """Every quantizable layer: precision, sensitivity and why it has that precision."""
    steps = result.steps if result is not None else ()
    k = len(float_layers)
    at = {len(st.float_layers): st for st in steps}
    rows = []
    for comp in ("cnn", "head", "graph"):
        for name in builder.layers[comp]:
            sens = None if sensitivity is None else sensitivity.get(name)
            row: dict[str, Any] = {"name": name, "component": comp, "sensitivity": sens}
            if name in float_layers:
                row.update(
                    precision="fp32",
                    reason=f"fp32: among the {k} most sensitive layers, the fewest with which "
                    f"{criterion} holds ({k - 1} float: {_step_text(at.get(k - 1))}; {k} "
                    f"float: {_step_text(at.get(k))})",
                )
            elif result is not None:
                row.update(
                    precision="int8",
                    reason=f"int8: {criterion} holds with it in int8 ({_step_text(result.final)})",
                )
            else:
                row.update(
                    precision="int8", reason="int8 (no held-out split: end to end not checked)"
                )
            rows.append(row)
    return rows


def _metrics(d: dict[str, Any]) -> dict[str, Any]:
    return {"auc_int8": d["auc_int8"], "ap_drop": d["ap_drop"], "mtta_delta_s": d["mtta_delta_s"]}


class _Candidates:
    """Candidate bundles by float layers, keeping on disk only the default and the best one.

    A failing check's bundle is deleted at once; a holding one replaces the previous holding
    one (bisection only ever finds smaller holding sets after a holding one).
    """

    def __init__(self, default: Path) -> None:
        self.items: dict[tuple[str, ...], dict[str, Any]] = {(): {"path": default}}
        self.best: tuple[str, ...] | None = None

    def get(self, floats: tuple[str, ...]) -> dict[str, Any]:
        return self.items.setdefault(floats, {})

    def settle(self, floats: tuple[str, ...], holds: bool) -> None:
        if not floats:
            return
        if not holds:
            shutil.rmtree(self.items[floats].pop("path"), ignore_errors=True)
            return
        if self.best is not None and self.best != floats:
            old = self.items[self.best].pop("path", None)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        self.best = floats


def quantize_bundle(
    bundle_path: str | Path,
    calib: str | Path,
    out: str | Path,
    opts: QuantOptions | None = None,
    *,
    force: bool = False,
    log: Callable[[str], None] | None = None,
    progress: Progress | None = None,
    eval_cache: str | Path | None = None,
    engine: EngineOptions | None = None,
) -> dict[str, Any]:
    """Quantize ``bundle_path`` with calibration data ``calib`` into ``out``; returns the report.

    ``progress``: bars and log lines on stderr (default on; `Progress.off()` for none);
    ``log``: log lines (default ``progress.write``). The report's ``elapsed_s`` holds the
    wall seconds of every stage. ``eval_cache``: a folder caching the fp32 evaluation across
    runs (`eventad.quantize.eval_cache`). ``engine``: where every end-to-end evaluation runs
    (`eventad.runtime.eval.worker_pool`; default serial): one pool for the whole run, reused by every
    fallback check. Calibration recording stays in this process (docs/scale.md).
    """
    with open_engine(engine) as eng:
        report = _quantize_bundle(
            bundle_path,
            calib,
            out,
            opts,
            force=force,
            log=log,
            progress=progress,
            eval_cache=eval_cache,
            engine=eng,
        )
    report["engine"] = {"engine": eng.name, "workers": eng.workers, "startup_s": eng.startup_s}
    return report


def _quantize_bundle(
    bundle_path: str | Path,
    calib: str | Path,
    out: str | Path,
    opts: QuantOptions | None,
    *,
    force: bool,
    log: Callable[[str], None] | None,
    progress: Progress | None,
    eval_cache: str | Path | None,
    engine: Any,
) -> dict[str, Any]:
    """`quantize_bundle` with an open engine."""
    opts = opts or QuantOptions()
    prog = dataclasses.replace(progress or Progress(), elapsed={})
    log = log or prog.write
    out = Path(out)
    t_start = time.perf_counter()
    limit = opts.max_auc_drop

    with prog.stage("read"):
        fp32 = load_bundle(bundle_path)
        check_fp32(fp32)
        if out.exists() and not force:
            raise InputError(out, "already exists (use --force to replace it)", field="--out")
        if out.resolve() == fp32.path.resolve():
            raise InputError(out, "the output must not be the input bundle", field="--out")
        cfg = fp32.config
        data = open_data(calib)
        calib_clips = read_clips(data.calib_paths, cfg.sensor.width, cfg.sensor.height)
        eval_paths = _eval_paths(data, opts.eval_split)
        calib_slices = slices(calib_clips, opts.calib_frames, data.path)
        eval_clips = (
            read_clips(eval_paths, cfg.sensor.width, cfg.sensor.height) if eval_paths else []
        )

    with prog.stage("calibration"):
        log(f"calibrating on {opts.calib_frames} frames of {len(calib_slices)} clip(s) ...")
        rec = record(
            fp32,
            calib_slices,
            observe_graph=True,
            keep_windows=opts.probe_frames,
            seed=opts.seed,
            graph_shapes=True,
            progress=prog.callback("calibration", "frame"),
        )
        if not rec.head_feeds:
            raise InputError(
                data.path,
                "the calibration frames hold no objects (boxes): the head cannot be calibrated",
                field="--calib-frames",
            )
        ranges = {
            k: o.value_range(opts.method, opts.symmetric, opts.percentile)
            for k, o in rec.observers.items()
        }
    with prog.stage("probe"):
        if eval_clips:
            n_probe = min(opts.probe_frames, sum(len(c.frame_times_us) for c in eval_clips))
            probe = record(
                fp32,
                slices(eval_clips, n_probe, data.path, "--probe-frames"),
                keep_windows=n_probe,
                progress=prog.callback("probe", "frame"),
            )
            probe_source = f"split {opts.eval_split!r} ({n_probe} frames)"
        else:
            probe, probe_source = rec, "calibration frames (in-sample: no held-out split)"
        if not probe.head_feeds:  # the probe frames hold no objects: compare the head in-sample
            probe.head_feeds = rec.head_feeds[: max(1, opts.probe_frames)]
            probe_source += "; head: calibration steps (no objects in the probe frames)"

    with tempfile.TemporaryDirectory(prefix=".eventad-quantize-") as tmp:
        scratch = Path(tmp)
        with prog.stage("quantize"):
            builder = Int8Builder(fp32, opts, rec, scratch, ranges)
            log(f"quantizing {len(builder.all_layers)} layers ...")
            cand = builder.build(())
        fp32_eval = int8_eval = delta = ci = ci_first = result = None
        fp32_cached = False
        sensitivity = None
        float_layers: tuple[str, ...] = ()
        decided_by = None
        outputs = None
        n_e2e = 0
        if eval_paths:
            with prog.stage("evaluate_fp32"):
                log(f"evaluating fp32 on split {opts.eval_split!r} ...")

                def fp32_run() -> dict[str, Any]:
                    return _evaluate(
                        fp32.path,
                        data,
                        opts.eval_split,
                        prog.callback("eval fp32", "clip"),
                        engine=engine,
                    )

                if eval_cache is None:
                    fp32_eval = fp32_run()
                else:
                    key = cache_key(
                        fp32.path / MANIFEST,
                        data.path / "dataset.json",
                        opts.eval_split,
                        eval_paths,
                    )
                    fp32_eval, fp32_cached = cached_evaluation(eval_cache, key, fp32_run, _default)
                    if fp32_cached:
                        log(f"  fp32 evaluation from the cache ({eval_cache}/{key[:12]}...)")
            with prog.stage("evaluate_int8"):
                log("evaluating int8 ...")
                int8_eval = _evaluate(
                    cand, data, opts.eval_split, prog.callback("eval int8", "clip"), engine=engine
                )
                n_e2e += 1
                delta = end_to_end_delta(fp32_eval, int8_eval)
                ci = ci_first = auc_drop_interval(
                    fp32_eval, int8_eval, resamples=opts.bootstrap, seed=opts.seed
                )
            log(
                f"  AUC fp32 {delta['auc_fp32']:.4f}, int8 {delta['auc_int8']:.4f}, drop "
                f"{delta['auc_drop']:+.4f} (limit {limit}); {_ci_text(ci)}"
            )
            decided_by = opts.decide
            if decided_by == "auto":
                decided_by = "end-to-end" if ci.resolves(limit) else "per-output"
                if decided_by == "per-output":
                    log(
                        f"  the interval is wider than the limit {limit}: {ci.n_clips} clip(s) "
                        "cannot resolve it; deciding on the per-output errors (every "
                        f"component's cosine >= {opts.min_cosine})"
                    )
            cands = _Candidates(cand)
            cands.get(())["eval"], cands.get(())["delta"] = int8_eval, delta
            n_checks = {"n": 0}

            def path_of(floats: tuple[str, ...]) -> Path:
                item = cands.get(floats)
                if "path" not in item:
                    item["path"] = builder.build(floats)
                return item["path"]

            def e2e_check(floats: tuple[str, ...]) -> tuple[bool, float | None, dict[str, Any]]:
                n_checks["n"] += 1
                path = path_of(floats)
                ev = _evaluate(
                    path,
                    data,
                    opts.eval_split,
                    prog.callback(f"check {n_checks['n']}: {len(floats)} float", "clip"),
                    engine=engine,
                )
                d = end_to_end_delta(fp32_eval, ev)
                cands.get(floats).update(eval=ev, delta=d)
                holds = d["auc_drop"] <= limit
                cands.settle(floats, holds)
                return holds, d["auc_drop"], _metrics(d)

            def output_check(floats: tuple[str, ...]) -> tuple[bool, float | None, dict[str, Any]]:
                n_checks["n"] += 1
                outs = builder.compare(path_of(floats), probe)
                cos = {c: outs[c]["cosine"] for c in ("cnn", "head", "graph")}
                holds = min(cos.values()) >= opts.min_cosine
                cands.get(floats)["outputs"] = outs
                d = cands.get(floats).get("delta")
                cands.settle(floats, holds)
                return (
                    holds,
                    None if d is None else d["auc_drop"],
                    {
                        "cosine": cos,
                        "min_cosine": min(cos.values()),
                    },
                )

            check = e2e_check if decided_by == "end-to-end" else output_check
            with prog.stage("check"):
                first = (
                    (delta["auc_drop"] <= limit, delta["auc_drop"], _metrics(delta))
                    if decided_by == "end-to-end"
                    else output_check(())
                )
            order: list[str] = []
            if not first[0] and opts.max_float_layers != 0:
                log("criterion not met: measuring per-layer sensitivity ...")
                with prog.stage("sensitivity"):
                    sensitivity = builder.sensitivity(
                        probe, log, prog.callback("sensitivity", "layer")
                    )
                order = rank_by_sensitivity(sensitivity)
                log(
                    f"bisecting the sensitivity order ({len(order)} layers, at most "
                    f"{_max_checks(len(order), opts.max_float_layers)} more checks) ..."
                )
            with prog.stage("fallback"):
                result = bisect_search(
                    check, order, max_layers=opts.max_float_layers, first=first, log=log
                )
            if decided_by == "end-to-end":
                n_e2e += n_checks["n"]
            criterion = _criterion(decided_by, opts)
            if not result.met:
                tried = "; ".join(
                    f"{len(s.float_layers)} float: {_step_text(s)}" for s in result.steps
                )
                raise AccuracyError(
                    f"{criterion} never held with any layer left in int8 (AUC fp32 "
                    f"{delta['auc_fp32']:.4f}; {tried}); nothing written"
                )
            float_layers = result.final.float_layers
            chosen = cands.get(float_layers)
            cand = chosen["path"]
            if "eval" not in chosen:  # decided per output: confirm the choice end to end
                with prog.stage("confirm"):
                    log(f"confirming {len(float_layers)} float layer(s) end to end ...")
                    chosen["eval"] = _evaluate(
                        cand,
                        data,
                        opts.eval_split,
                        prog.callback("eval chosen", "clip"),
                        engine=engine,
                    )
                    chosen["delta"] = end_to_end_delta(fp32_eval, chosen["eval"])
                    n_e2e += 1
            int8_eval, delta = chosen["eval"], chosen["delta"]
            if float_layers:
                ci = auc_drop_interval(
                    fp32_eval, int8_eval, resamples=opts.bootstrap, seed=opts.seed
                )
            outputs = chosen.get("outputs")
            log(
                f"  chosen: {len(float_layers)} float layer(s); AUC drop "
                f"{delta['auc_drop']:+.4f}; {_ci_text(ci)}"
            )
        else:
            log("no held-out split (the calibration data is one clip): end-to-end not measured")

        with prog.stage("compare"):
            log("comparing outputs and timing ...")
            if outputs is None:
                outputs = builder.compare(cand, probe)
            timings = builder.timings(cand, probe)
        cand_bundle = load_bundle(cand)
        trt = {}
        for name in ("cnn.onnx", "head.onnx", GRAPH_ONNX):
            if cand_bundle.precision.get(name) == "int8":
                chk = check_onnx(
                    cand_bundle.file(name),
                    allowed_ops=GRAPH_QDQ_OPS if name == GRAPH_ONNX else None,
                )
                trt[name] = {**chk.as_dict(), "problems": chk.problems()}
        report = _report(
            fp32,
            cand_bundle,
            out,
            opts,
            data,
            rec,
            probe_source,
            builder,
            outputs,
            timings,
            trt,
            fp32_eval,
            int8_eval,
            delta,
            result,
            float_layers,
            sensitivity,
            "the criterion" if decided_by is None else _criterion(decided_by, opts),
        )
        report["auc_drop_ci"] = None if ci is None else ci.as_dict()
        report["fallback"].update(
            decided_by=decided_by,
            criterion=None if decided_by is None else _criterion(decided_by, opts),
            min_cosine=opts.min_cosine,
            resolvable=None if ci_first is None else ci_first.resolves(limit),
            auc_drop_ci_first=None if ci_first is None else ci_first.as_dict(),
            end_to_end_evaluations=n_e2e + (1 if fp32_eval is not None and not fp32_cached else 0),
            fp32_cached=fp32_cached,
        )
        if ci_first is not None and not ci_first.resolves(limit):
            report["warnings"].append(
                f"the held-out split ({ci_first.n_clips} clip(s)) cannot resolve an AUC drop "
                f"of {limit}: {_ci_text(ci_first)}"
                + (
                    f"; decided on the per-output errors (cosine >= {opts.min_cosine})"
                    if decided_by == "per-output"
                    else ""
                )
            )
        with prog.stage("write"), new_bundle(out, overwrite=force) as draft:
            for name, prec in cand_bundle.precision.items():
                shutil.copyfile(cand_bundle.file(name), draft.path(name, prec))
            draft.manifest.update(
                {
                    k: copy.deepcopy(v)
                    for k, v in cand_bundle.manifest.items()
                    if k not in ("files", "precision", "created", "format", "format_version")
                }
            )
            draft.manifest["quantization"]["report"] = {
                "auc_drop": report["auc_drop"],
                "auc_drop_ci": None if ci is None else [ci.lo, ci.hi],
                "cosine": report["cosine"],
                "trt_ready": report["trt_ready"],
            }
            report["elapsed_s"] = {
                **prog.elapsed,
                "total": round(time.perf_counter() - t_start, 3),
            }
            write_report(report, draft.dir)
    report["elapsed_s"]["write"] = prog.elapsed["write"]
    report["elapsed_s"]["total"] = round(time.perf_counter() - t_start, 3)
    log(f"wrote {out} in {report['elapsed_s']['total']:.1f} s")
    return report


def _ci_text(ci: DropInterval | None) -> str:
    if ci is None:
        return "no interval"
    if ci.lo is None or ci.hi is None:
        return f"no bootstrap interval ({ci.n_clips} clip(s))"
    return (
        f"{100 * ci.level:.0f}% bootstrap interval over {ci.n_clips} clips "
        f"[{ci.lo:+.4f}, {ci.hi:+.4f}] (width {ci.width:.4f})"
    )


def _criterion(decided_by: str, opts: QuantOptions) -> str:
    if decided_by == "end-to-end":
        return f"AUC drop <= {opts.max_auc_drop}"
    return f"every component's cosine >= {opts.min_cosine}"


def _max_checks(n: int, max_layers: int | None) -> int:
    k_max = n - 1 if max_layers is None else min(max_layers, n - 1)
    return 1 + (math.ceil(math.log2(k_max)) if k_max > 1 else 0) if k_max >= 1 else 0


def _report(
    fp32: Bundle,
    cand: Bundle,
    out: Path,
    opts: QuantOptions,
    data: DataSource,
    rec,
    probe_source: str,
    builder: Int8Builder,
    outputs,
    timings,
    trt,
    fp32_eval,
    int8_eval,
    delta,
    result,
    float_layers,
    sensitivity,
    criterion: str = "the criterion",
) -> dict[str, Any]:
    steps = result.steps if result is not None else ()
    d = delta or {}
    warnings = []
    src = fp32.manifest.get("source") or {}
    if src.get("checkpoint") is None:
        warnings.append(
            f"the fp32 bundle is a random init (seed {src.get('random_init_seed')}): "
            "its AUC is near chance; every number here is still computed on the "
            "real scores of both bundles"
        )
    if not opts.symmetric:
        warnings.append(
            "asymmetric activations (--no-symmetric): uint8 zero points, so the ONNX "
            "files are not TensorRT-ready"
        )
    if fp32_eval is None:
        warnings.append(
            "no held-out split: end-to-end metrics not measured and --max-auc-drop "
            "not checked; per-output numbers are in-sample"
        )
    from eventad.runtime.onnx.sessions import cpu_rewrite_enabled

    cpu = cpu_features()
    if opts.symmetric and not cpu_rewrite_enabled():
        warnings.append(
            "symmetric int8 QDQ (TensorRT's form) runs on onnxruntime's slow s8 x s8 CPU "
            "kernels because the runtime's CPU rewrite to uint8 activations is switched off "
            "(EVENTAD_CPU_QDQ_REWRITE=0; docs/quantize.md)"
        )
    evaluation = None
    if fp32_eval is not None:
        c = fp32_eval["counts"]
        evaluation = {
            "data": str(data.path),
            "split": opts.eval_split,
            "n_clips": c["n_clips"],
            "n_frames": c["n_frames"],
            "n_objects": c["n_objects"],
            "n_positive_objects": c["n_positive_objects"],
            "fp32": _table(fp32_eval),
            "int8": _table(int8_eval),
        }
    sizes = {
        name: [fp32.file(name).stat().st_size, cand.file(name).stat().st_size]
        for name in (*FILES.values(), GRAPH_ONNX)
        if name in fp32.precision and name in cand.precision
    }
    gx = cand.manifest.get("graph_onnx") or {}
    report = {
        "format": "eventad-quant-report",
        "format_version": 1,
        "bundle": {"fp32": str(fp32.path), "int8": str(out)},
        "config": fp32.config.name,
        "precision": cand.precision,
        "auc_fp32": d.get("auc_fp32"),
        "auc_int8": d.get("auc_int8"),
        "auc_drop": d.get("auc_drop"),
        "ap_fp32": d.get("ap_fp32"),
        "ap_int8": d.get("ap_int8"),
        "ap_drop": d.get("ap_drop"),
        "auc_frame_drop": d.get("auc_frame_drop"),
        "mtta_fp32_s": d.get("mtta_s_fp32"),
        "mtta_int8_s": d.get("mtta_s_int8"),
        "mtta_delta_s": d.get("mtta_delta_s"),
        "mresponse_delta_s": d.get("mresponse_delta_s"),
        "cosine": {c: outputs[c]["cosine"] for c in ("cnn", "head", "graph")},
        "size_bytes": sizes,
        "speedup": {k: v["speedup"] for k, v in timings.items()},
        "float_layers": list(float_layers),
        "end_to_end": delta,
        "evaluation": evaluation,
        "outputs": outputs,
        "timings": timings,
        "layers": _layer_rows(builder, tuple(float_layers), sensitivity, result, criterion),
        "fallback": {
            "needed": len(steps) > 1,
            "met": True if result is None else result.met,
            "max_auc_drop": opts.max_auc_drop,
            "method": None if result is None else result.method,
            "checks": len(steps),
            "chosen": None if result is None else result.chosen % len(steps),
            "steps": [
                {
                    "float_layers": list(s.float_layers),
                    "k": len(s.float_layers),
                    "auc_drop": s.auc_drop,
                    "holds": s.holds,
                    **s.metrics,
                }
                for s in steps
            ],
        },
        "trt": trt,
        "trt_ready": bool(trt) and all(v["ok"] for v in trt.values()),
        "trtexec": trtexec_commands(cand.manifest, all_profiles(), bundle=str(out)),
        "graph_onnx": {
            "precision": cand.precision.get(GRAPH_ONNX),
            "int8_parts": len(gx.get("int8_parts", [])),
            "shapes": gx.get("shapes"),
            "shape_stats": gx.get("shape_stats"),
        },
        "head_gates": gate_report(cand.file("head.onnx"))
        if cand.precision["head.onnx"] == "int8"
        else None,
        "calibration": {
            "data": str(data.path),
            "kind": data.kind,
            "split": data.calib_split,
            "method": opts.method,
            "frames": rec.n_frames,
            "head_steps": len(rec.head_feeds),
            "clips": rec.clips,
            "graph_ranges": {k: list(v) for k, v in builder.ranges.items()},
            "probe": probe_source,
        },
        "cpu": cpu,
        "options": opts.as_dict(),
        "warnings": warnings,
    }
    return report


def _table(ev: dict[str, Any]) -> dict[str, Any]:
    return {
        k: ev.get(k)
        for k in ("auc", "ap", "auc_frame", "mtta_s", "mresponse_s", "fps", "events_per_s")
    }
