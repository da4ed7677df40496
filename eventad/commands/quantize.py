"""`eventad quantize BUNDLE --calib DATA --out DIR`: an int8 bundle that stays accurate.

The work is `eventad.quantize.quantizer.quantize_bundle`; docs/quantize.md.
"""

from __future__ import annotations

import argparse

HELP = "quantize an fp32 bundle to int8 (calibrated on real clips, checked end to end)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundle", help="fp32 bundle folder (written by `eventad export`)")
    p.add_argument(
        "--calib",
        required=True,
        metavar="DATA",
        help="simulated clip folder or dataset folder (calibrates on its train split)",
    )
    p.add_argument("--out", required=True, help="int8 bundle folder to write")
    p.add_argument(
        "--method",
        default="minmax",
        help="activation calibration: minmax | entropy | percentile (default minmax)",
    )
    p.add_argument(
        "--percentile",
        type=float,
        default=99.999,
        help="percentile for --method percentile (default 99.999)",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--per-channel",
        dest="per_channel",
        action="store_true",
        default=True,
        help="one weight scale per output channel (default)",
    )
    g.add_argument(
        "--per-tensor", dest="per_channel", action="store_false", help="one weight scale per tensor"
    )
    p.add_argument(
        "--symmetric",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="symmetric int8 activations, zero zero-points: TensorRT's rule "
        "(default on; --no-symmetric: uint8 activations, onnxruntime's x86 form)",
    )
    p.add_argument(
        "--max-auc-drop",
        type=float,
        default=0.01,
        help="largest allowed object-AUC drop on the held-out split (default 0.01)",
    )
    p.add_argument(
        "--calib-frames",
        type=int,
        default=32,
        help="calibration frames, spread over the clips (default 32)",
    )
    p.add_argument(
        "--eval-split",
        default="test",
        help="held-out split of a dataset for the end-to-end check (default test)",
    )
    p.add_argument(
        "--probe-frames",
        type=int,
        default=4,
        help="held-out frames for the per-output comparison and sensitivity (default 4)",
    )
    p.add_argument(
        "--max-float-layers",
        type=int,
        default=None,
        help="give up after returning this many layers to float (default: no limit)",
    )
    p.add_argument(
        "--decide",
        default="auto",
        help="what decides the fallback: auto (end to end when the bootstrap interval of the "
        "AUC drop is no wider than --max-auc-drop, else per output) | end-to-end | per-output",
    )
    p.add_argument(
        "--min-cosine",
        type=float,
        default=0.99,
        help="per-output criterion: every component's cosine >= this (default 0.99)",
    )
    p.add_argument(
        "--bootstrap",
        type=int,
        default=1000,
        help="resamples of the bootstrap interval of the AUC drop, over clips (default 1000)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the calibration and bootstrap")
    p.add_argument(
        "--eval-cache",
        metavar="DIR",
        default=None,
        help="folder caching the fp32 bundle's end-to-end evaluation across runs",
    )
    p.add_argument("--force", action="store_true", help="replace an existing --out folder")
    from eventad.commands.eval import add_engine_arguments

    add_engine_arguments(p)  # --engine/--workers/--address/--retries: every e2e evaluation


def run(args: argparse.Namespace) -> dict:
    from eventad.runtime.core.errors import require_module

    require_module("onnx", "quantize")
    require_module("onnxruntime.quantization", "quantize")
    from eventad.commands.eval import engine_options
    from eventad.quantize.options import QuantOptions
    from eventad.quantize.quantizer import quantize_bundle
    from eventad.runtime.core.progress import from_args

    opts = QuantOptions(
        method=args.method,
        per_channel=args.per_channel,
        symmetric=args.symmetric,
        max_auc_drop=args.max_auc_drop,
        calib_frames=args.calib_frames,
        eval_split=args.eval_split,
        probe_frames=args.probe_frames,
        percentile=args.percentile,
        max_float_layers=args.max_float_layers,
        seed=args.seed,
        decide=args.decide,
        min_cosine=args.min_cosine,
        bootstrap=args.bootstrap,
    )
    prog = from_args(args)  # stderr in every output mode, --json included; off with --quiet
    report = quantize_bundle(
        args.bundle,
        args.calib,
        args.out,
        opts,
        force=args.force,
        progress=prog,
        eval_cache=args.eval_cache,
        engine=engine_options(args),
    )
    keys = (
        "bundle",
        "precision",
        "auc_fp32",
        "auc_int8",
        "auc_drop",
        "auc_drop_ci",
        "ap_drop",
        "mtta_delta_s",
        "cosine",
        "size_bytes",
        "speedup",
        "float_layers",
        "trt_ready",
        "warnings",
    )
    result = {k: report[k] for k in keys}
    result["engine"] = report["engine"]
    fb = report["fallback"]
    result["fallback"] = {
        k: fb.get(k) for k in ("needed", "met", "decided_by", "criterion", "resolvable", "checks")
    }
    result["fallback"]["end_to_end_evaluations"] = fb.get("end_to_end_evaluations")
    result["elapsed_s"] = report["elapsed_s"]
    result["report"] = {
        "json": f"{args.out}/quant_report.json",
        "markdown": f"{args.out}/quant_report.md",
    }
    result["cpu_vnni"] = {k: report["cpu"][k] for k in ("avx512_vnni", "avx_vnni")}
    return result


def _f(v, spec: str = ".4f") -> str:
    return "n/a" if v is None else format(v, spec)


def format_human(r: dict) -> str:
    lines = [
        f"int8 bundle {r['bundle']['int8']} (from {r['bundle']['fp32']})",
        f"  AUC fp32 {_f(r['auc_fp32'])}  int8 {_f(r['auc_int8'])}  drop "
        f"{_f(r['auc_drop'], '+.4f')}  AP drop {_f(r['ap_drop'], '+.4f')}  mTTA change "
        f"{_f(r['mtta_delta_s'], '+.3f')} s",
        "  cosine " + ", ".join(f"{k} {v:.5f}" for k, v in r["cosine"].items()),
        "  speedup " + ", ".join(f"{k} {_f(v, '.2f')}x" for k, v in r["speedup"].items()),
        "  size "
        + ", ".join(
            f"{k} {a / 1e6:.2f} -> {b / 1e6:.2f} MB" for k, (a, b) in r["size_bytes"].items()
        ),
        f"  AUC drop interval: {_ci(r.get('auc_drop_ci'))}",
        f"  float layers: {', '.join(r['float_layers']) or 'none'}"
        + _decided(r.get("fallback") or {}),
        f"  TensorRT-ready: {'yes' if r['trt_ready'] else 'no'}",
        f"  report: {r['report']['markdown']}",
    ]
    el = r.get("elapsed_s") or {}
    lines.append(
        "  wall time: "
        + ", ".join(f"{k} {v:.1f} s" for k, v in el.items() if k != "total")
        + (f"; total {el['total']:.1f} s" if "total" in el else "")
    )
    lines += [f"  note: {w}" for w in r["warnings"]]
    return "\n".join(lines)


def _ci(ci) -> str:
    if not ci:
        return "n/a"
    if ci.get("lo") is None:
        return f"none ({ci['n_clips']} clip(s))"
    return (
        f"[{ci['lo']:+.4f}, {ci['hi']:+.4f}] ({100 * ci['level']:.0f}%, "
        f"{ci['n_clips']} clips, {ci['resamples']} resamples)"
    )


def _decided(fb: dict) -> str:
    if not fb.get("decided_by"):
        return ""
    return (
        f" (decided {fb['decided_by']}: {fb['criterion']}; {fb['checks']} check(s), "
        f"{fb['end_to_end_evaluations']} end-to-end evaluations)"
    )
