"""quant_report.json and quant_report.md: what was quantized, how well it agrees, how fast.

The JSON holds at least (docs/quantize.md): ``auc_fp32``, ``auc_int8``, ``auc_drop``,
``ap_drop``, ``mtta_delta_s``, ``cosine {cnn, head, graph}``, ``size_bytes {file: [fp32,
int8]}``, ``speedup {cnn, head, gnn}`` (fp32 time / int8 time), ``float_layers``, plus
``layers`` (every quantizable layer with its precision and why), ``fallback``, ``trt``,
``trtexec``, ``graph_onnx`` (precision, int8 parts, trtexec shapes, window-size statistics),
``calibration``, ``evaluation``, ``cpu`` and ``warnings``. The Markdown is a
readable rendering of the same numbers.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from eventad.runtime.core.host import host_cpu, integer_form

REPORT_JSON = "quant_report.json"
REPORT_MD = "quant_report.md"


def cpu_features() -> dict[str, Any]:
    """CPU model from ``lscpu`` (else /proc/cpuinfo); int8-relevant flags and the onnxruntime
    integer form from runtime/core/host.py (LLVM's view of the host, the one place that decides
    the int8 paths)."""
    text, source = "", None
    if shutil.which("lscpu"):
        try:
            text = subprocess.run(
                ["lscpu"], capture_output=True, text=True, timeout=10, check=False
            ).stdout
            source = "lscpu"
        except (OSError, subprocess.SubprocessError):
            text = ""
    if not text and Path("/proc/cpuinfo").is_file():
        text, source = Path("/proc/cpuinfo").read_text(errors="replace"), "/proc/cpuinfo"
    model = re.search(r"^(?:Model name|model name)\s*:\s*(.+)$", text, re.M)
    cpu = host_cpu()
    out: dict[str, Any] = {"model": model.group(1).strip() if model else None, "source": source}
    out.update(
        avx512_vnni=cpu.avx512vnni,
        avx_vnni=cpu.avxvnni,
        amx_int8=cpu.amx_int8,
        avx512f=cpu.avx512f,
        avx2=cpu.avx2,
    )
    out["vnni"] = cpu.vnni
    out["integer_form"] = integer_form()  # u8u8 where onnxruntime's u8s8 saturates
    return out


def _fmt(v: Any, spec: str = ".4f") -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def format_markdown(r: Mapping[str, Any]) -> str:
    """The report as Markdown."""
    lines = [
        f"# int8 quantization report: `{r['bundle']['int8']}`",
        "",
        f"From `{r['bundle']['fp32']}` (config `{r['config']}`), calibration "
        f"`{r['calibration']['method']}`, weights "
        f"{'per channel' if r['options']['per_channel'] else 'per tensor'}, activations "
        f"{'symmetric int8' if r['options']['symmetric'] else 'asymmetric uint8'}.",
        "",
    ]
    for w in r.get("warnings", []):
        lines.append(f"> **Note.** {w}")
    if r.get("warnings"):
        lines.append("")
    ev = r.get("evaluation")
    lines += ["## End to end (held-out split)", ""]
    if ev:
        lines += [
            f"`{ev['data']}` split `{ev['split']}`: {ev['n_clips']} clips, "
            f"{ev['n_frames']} frames, {ev['n_objects']} objects "
            f"({ev['n_positive_objects']} positive).",
            "",
            "| metric | fp32 | int8 | change |",
            "|---|---|---|---|",
        ]
        d = r["end_to_end"]
        for k, label in (("auc", "AUC"), ("ap", "AP"), ("auc_frame", "AUC-Frame")):
            lines.append(
                f"| {label} | {_fmt(d[f'{k}_fp32'])} | {_fmt(d[f'{k}_int8'])} | "
                f"drop {_fmt(d[f'{k}_drop'], '+.4f')} |"
            )
        lines.append(
            f"| mTTA (s) | {_fmt(d['mtta_s_fp32'])} | {_fmt(d['mtta_s_int8'])} | "
            f"{_fmt(d['mtta_delta_s'], '+.4f')} |"
        )
        lines.append(
            f"| mResponse (s) | {_fmt(d['mresponse_s_fp32'])} | "
            f"{_fmt(d['mresponse_s_int8'])} | {_fmt(d['mresponse_delta_s'], '+.4f')} |"
        )
        s = d["score"]
        lines += [
            "",
            f"Per-object score change: mean |d| {s['mean_abs']:.2e}, max |d| "
            f"{s['max_abs']:.2e} over {s['n_objects']} objects. "
            f"AUC drop {_ci_md(r.get('auc_drop_ci'))}. AUC drop limit "
            f"{r['options']['max_auc_drop']}: "
            f"{'met' if (d['auc_drop'] or 0.0) <= r['options']['max_auc_drop'] else 'NOT met'}"
            f" on this split; decided {r['fallback'].get('decided_by') or 'end-to-end'}"
            f" ({r['fallback'].get('criterion') or 'AUC drop'}): "
            f"{'met' if r['fallback']['met'] else 'NOT met'}.",
            "",
        ]
    else:
        lines += [
            "Not measured: the calibration data is a single clip, with no held-out split.",
            "",
        ]
    lines += [
        "## Per output (fp32 inputs, held-out probe frames)",
        "",
        "| component | output | cosine | max abs | nmse |",
        "|---|---|---|---|---|",
    ]
    for comp, c in r["outputs"].items():
        for name, s in c["outputs"].items():
            lines.append(
                f"| {comp} | {name} | {s['cosine']:.6f} | {s['max_abs']:.3e} | {s['nmse']:.3e} |"
            )
    lines += [
        "",
        "## Size and speed",
        "",
        "Speed: the probe inputs on this machine while "
        "quantizing (best of 5, library default threads); `eventad bench quantize` is "
        "the benchmark.",
        "",
        "| file | fp32 bytes | int8 bytes | ratio |",
        "|---|---|---|---|",
    ]
    for name, (a, b) in r["size_bytes"].items():
        lines.append(f"| {name} | {a} | {b} | {a / b:.2f}x |")
    lines += ["", "| component | fp32 ms | int8 ms | speedup |", "|---|---|---|---|"]
    for comp, t in r["timings"].items():
        ms = [_fmt(None if v is None else v * 1e3, ".3f") for v in (t["fp32_s"], t["int8_s"])]
        lines.append(f"| {comp} | {ms[0]} | {ms[1]} | {_fmt(t['speedup'], '.2f')}x |")
    cpu = r["cpu"]
    lines += [
        "",
        f"CPU: {cpu['model']}; AVX-512 VNNI: {'yes' if cpu['avx512_vnni'] else 'no'}, "
        f"AVX-VNNI: {'yes' if cpu['avx_vnni'] else 'no'} (LLVM host features; model from "
        f"{cpu['source']}); "
        f"onnxruntime integer form: {cpu.get('integer_form', 'u8s8')}.",
        "",
    ]
    lines += [
        "## Layers",
        "",
        f"{len(r['float_layers'])} of {len(r['layers'])} quantizable layers in float.",
        "",
        "| layer | precision | sensitivity (nmse) | why |",
        "|---|---|---|---|",
    ]
    for layer in r["layers"]:
        lines.append(
            f"| {layer['name']} | {layer['precision']} | "
            f"{_fmt(layer.get('sensitivity'), '.3e')} | {layer['reason']} |"
        )
    fb = r["fallback"]
    if fb.get("decided_by"):
        lines += [
            "",
            f"Decided {fb['decided_by']}: {fb.get('criterion')} "
            f"({fb.get('method')}, {fb.get('checks')} check(s), "
            f"{fb.get('end_to_end_evaluations')} end-to-end evaluations with fp32's).",
        ]
    if fb["steps"] and len(fb["steps"]) > 1:
        lines += ["", "Fallback checks (in the order they ran):", ""]
        for i, st in enumerate(fb["steps"]):
            what = (
                f"min cosine {st['min_cosine']:.5f}"
                if "min_cosine" in st
                else f"AUC drop {_fmt(st['auc_drop'], '+.4f')}"
            )
            lines.append(
                f"{i}. {st['k']} layer(s) float: {what}{' (holds)' if st['holds'] else ''}"
                f"{' <- chosen' if fb.get('chosen') == i else ''}"
            )
    el = r.get("elapsed_s") or {}
    if el:
        lines += [
            "",
            "Wall time per stage (s): " + ", ".join(f"{k} {v:.1f}" for k, v in el.items()) + ".",
        ]
    lines += ["", "## TensorRT", ""]
    for name, chk in r["trt"].items():
        state = "ready" if chk["ok"] else "NOT ready: " + "; ".join(chk.get("problems", []))
        lines.append(
            f"- `{name}`: {state} ({chk['quantize_nodes']} Q, {chk['dequantize_nodes']} DQ)"
        )
    lines += _graph_onnx_md(r.get("graph_onnx"))
    lines += ["", "`trtexec` per chip profile:", "", "```"]
    for c in r["trtexec"]:
        lines.append(
            f"# {c['profile']} ({c['file']}, {c['device']})"
            + (f": {c['note']}" if c.get("note") else "")
        )
        lines.append(c["command"])
    lines += ["```", ""]
    return "\n".join(lines)


def _graph_onnx_md(g: Mapping[str, Any] | None) -> list[str]:
    """graph.onnx's precision and its input sizes on the calibration windows (trtexec shapes)."""
    if not g:
        return []
    out = ["", f"graph.onnx: {g.get('precision')} ({g.get('int8_parts', 0)} int8 parts)."]
    st = g.get("shape_stats") or {}
    if not st.get("windows"):
        return [*out, "No calibration window: no trtexec shapes."]
    out += [
        "",
        f"Its dynamic input sizes on {st['windows']} calibration windows (trtexec's "
        "`--minShapes` 1, `--optShapes` p50, `--maxShapes` max):",
        "",
        "| dim | p50 | p99 | max |",
        "|---|---|---|---|",
    ]
    for d in st["max"]:  # per level: N, S, R, P
        out.append(f"| {d} | {st['p50'][d]} | {st['p99'][d]} | {st['max'][d]} |")
    return out


def _ci_md(ci: Mapping[str, Any] | None) -> str:
    if not ci or ci.get("lo") is None:
        return "interval: none (fewer than 2 clips)"
    return (
        f"{100 * ci['level']:.0f}% bootstrap interval over {ci['n_clips']} clips: "
        f"[{ci['lo']:+.4f}, {ci['hi']:+.4f}]"
    )


def write_report(report: Mapping[str, Any], folder: str | Path) -> tuple[Path, Path]:
    """Write quant_report.json and quant_report.md into ``folder`` (a bundle being written)."""
    folder = Path(folder)
    jpath, mpath = folder / REPORT_JSON, folder / REPORT_MD
    jpath.write_text(json.dumps(report, indent=1, default=_default) + "\n")
    mpath.write_text(format_markdown(report))
    return jpath, mpath


def _default(obj: object) -> object:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
