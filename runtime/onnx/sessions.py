"""The one place that creates onnxruntime sessions: execution providers + the CPU QDQ rewrite.

Providers: ``--providers tensorrt,cuda,cpu`` is an ordered preference list (short names below or
onnxruntime's own ``...ExecutionProvider`` names). `resolve_providers` keeps the ones this
onnxruntime build reports (``onnxruntime.get_available_providers()``), in the given order; if
none is available it is an `InputError` (exit 2) naming what onnxruntime reports; if some are
missing, `ProviderChoice.note` says which one is used. onnxruntime itself assigns every node to
the first provider in the session's list that supports it.

CPU QDQ rewrite: when the first provider used is the CPU one, an int8 QDQ file (TensorRT's
symmetric int8 activations, as `eventad quantize` writes it) is rewritten in memory to uint8
activations with zero point z + 128 (runtime/onnx/qdq_cpu_rewrite.py: the same grid, dequantized values
identical), which lets onnxruntime's x86/Arm integer kernels run it. On hosts whose u8 x s8
kernels are not exact (x86-64 without VNNI: runtime/core/host.py) the weights move to uint8 too
(w + 128, zero point 128), so onnxruntime runs its exact U8U8 kernels; ``integer_form``
(or ``EVENTAD_INT8_FORM``) forces either form. The file on disk is unchanged.
``cpu_qdq_rewrite=False`` (or ``EVENTAD_CPU_QDQ_REWRITE=0``) turns it off.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eventad.runtime.core.errors import InputError

CPU = "CPUExecutionProvider"
#: short names accepted by ``--providers`` -> onnxruntime execution provider names
ALIASES = {
    "tensorrt": "TensorrtExecutionProvider",
    "trt": "TensorrtExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "cpu": CPU,
    "openvino": "OpenVINOExecutionProvider",
    "dnnl": "DnnlExecutionProvider",
    "rocm": "ROCMExecutionProvider",
    "coreml": "CoreMLExecutionProvider",
    "dml": "DmlExecutionProvider",
    "xnnpack": "XnnpackExecutionProvider",
    "acl": "ACLExecutionProvider",
    "armnn": "ArmNNExecutionProvider",
    "qnn": "QNNExecutionProvider",
}
DEFAULT = (CPU,)
_REWRITE_ENV = "EVENTAD_CPU_QDQ_REWRITE"


@dataclass(frozen=True)
class ProviderChoice:
    """Requested providers (full names, in order), the ones used, and what onnxruntime has."""

    requested: tuple[str, ...]
    used: tuple[str, ...]
    available: tuple[str, ...]
    flag: str = "--providers"

    @property
    def missing(self) -> tuple[str, ...]:
        return tuple(p for p in self.requested if p not in self.available)

    @property
    def primary(self) -> str:
        return self.used[0]

    @property
    def note(self) -> str | None:
        """One line when a requested provider is not available (None otherwise)."""
        if not self.missing:
            return None
        return (
            f"{', '.join(self.missing)} not available (onnxruntime reports: "
            f"{', '.join(self.available)}); using {', '.join(self.used)}"
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "requested": list(self.requested),
            "used": list(self.used),
            "available": list(self.available),
            "note": self.note,
        }


def parse_providers(spec: str | Sequence[str] | None, flag: str = "--providers") -> tuple[str, ...]:
    """``"tensorrt,cuda,cpu"`` (or a list) -> onnxruntime provider names, order kept, duplicates
    dropped; None or empty -> ("CPUExecutionProvider",). An unknown name is an InputError."""
    if spec is None:
        return DEFAULT
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    out: list[str] = []
    for raw in items:
        name = raw.strip()
        if not name:
            continue
        full = ALIASES.get(name.lower(), name if name.endswith("ExecutionProvider") else None)
        if full is None:
            raise InputError(
                flag,
                f"unknown execution provider '{name}'",
                expected=f"a comma-separated list of {', '.join(sorted(ALIASES))} "
                "or onnxruntime provider names (...ExecutionProvider)",
            )
        if full not in out:
            out.append(full)
    return tuple(out) or DEFAULT


def available_providers() -> tuple[str, ...]:
    """What this onnxruntime build reports (``onnxruntime.get_available_providers()``)."""
    import onnxruntime as ort

    return tuple(ort.get_available_providers())


def resolve_providers(
    spec: str | Sequence[str] | None,
    available: Sequence[str] | None = None,
    flag: str = "--providers",
) -> ProviderChoice:
    """The requested providers that are available, in order (see the module doc); InputError
    naming onnxruntime's available providers when none of them is."""
    requested = parse_providers(spec, flag)
    avail = tuple(available) if available is not None else available_providers()
    used = tuple(p for p in requested if p in avail)
    if not used:
        raise InputError(
            flag,
            f"none of the requested execution providers is available ({', '.join(requested)})",
            expected=f"one of the providers onnxruntime reports: {', '.join(avail)}",
        )
    return ProviderChoice(requested, used, avail, flag)


_default: ProviderChoice | None = None


def set_default_providers(spec: str | Sequence[str] | ProviderChoice | None) -> ProviderChoice:
    """Set the providers every later `create_session` without ``providers`` uses (the CLI's
    ``--providers``); returns the resolved choice. None resets to CPU."""
    global _default
    _default = spec if isinstance(spec, ProviderChoice) else resolve_providers(spec)
    return _default


def default_providers() -> ProviderChoice:
    """The process-wide choice (CPU unless `set_default_providers` was called)."""
    global _default
    if _default is None:
        _default = resolve_providers(None)
    return _default


@dataclass
class SessionInfo:
    """How a session was made: its file, providers, and the CPU rewrite's report (or None)."""

    source: str
    providers: tuple[str, ...]
    rewrite: dict | None = None
    notes: list[str] = field(default_factory=list)
    integer_form: str | None = None  # "u8s8" / "u8u8" when the CPU rewrite ran


def cpu_rewrite_enabled(flag: bool | None = None) -> bool:
    """Whether int8 QDQ files get the CPU rewrite: ``flag`` if given, else on unless
    ``EVENTAD_CPU_QDQ_REWRITE`` is 0/false/no/off."""
    if flag is not None:
        return flag
    return os.environ.get(_REWRITE_ENV, "1").strip().lower() not in ("0", "false", "no", "off")


_rewrite_enabled = cpu_rewrite_enabled


def create_session(
    model: str | Path | bytes,
    *,
    threads: int | None = None,
    providers: str | Sequence[str] | ProviderChoice | None = None,
    cpu_qdq_rewrite: bool | None = None,
    optimize: bool = True,
    integer_form: str | None = None,
):
    """An ``onnxruntime.InferenceSession`` for ``model`` (a path or ModelProto bytes).

    ``threads``: intra-op threads (None: onnxruntime's default). ``providers``: a spec for
    `resolve_providers` or a ProviderChoice (None: `default_providers()`). ``cpu_qdq_rewrite``
    (None: on unless EVENTAD_CPU_QDQ_REWRITE=0): on the CPU provider, rewrite symmetric int8
    activation Q/DQ to uint8 in memory. ``optimize=False`` disables graph optimisations (the
    rewrite's exactness test). ``integer_form`` ("u8s8" | "u8u8"; None: `host.integer_form()`):
    the rewrite's weight form. The session carries ``eventad_info`` (SessionInfo).
    """
    import onnxruntime as ort

    from eventad.runtime.core.host import integer_form as choose_form
    from eventad.runtime.onnx.qdq_cpu_rewrite import rewrite_activation_qdq

    choice = (
        providers
        if isinstance(providers, ProviderChoice)
        else default_providers()
        if providers is None
        else resolve_providers(providers)
    )
    so = ort.SessionOptions()
    so.log_severity_level = 3
    if threads:
        so.intra_op_num_threads = threads
    # No spin-waiting between runs: the CNN overlaps the graph kernels (runtime/loops/batch.py),
    # and a spinning intra-op pool would keep the cores the numba kernels need.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if not optimize:
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    source = "<bytes>" if isinstance(model, bytes | bytearray) else str(model)
    payload: str | bytes = bytes(model) if isinstance(model, bytes | bytearray) else source
    info = SessionInfo(source, choice.used)
    if choice.primary == CPU and _rewrite_enabled(cpu_qdq_rewrite):
        data = payload if isinstance(payload, bytes) else Path(payload).read_bytes()
        form = choose_form(integer_form)
        new, report = rewrite_activation_qdq(data, weights_uint8=form == "u8u8")
        if report.rewritten or report.weights_rewritten:
            payload = new
            info.rewrite = report.as_dict()
            info.integer_form = form
            weights = (
                f", {report.weights_rewritten} weights as uint8 (+ 128, U8U8 kernels)"
                if report.weights_rewritten
                else ""
            )
            info.notes.append(
                f"{source}: {len(report.rewritten)} activation Q/DQ pairs run as uint8 "
                f"(zero point + 128, same values){weights} on the CPU provider"
            )
    sess = ort.InferenceSession(payload, so, providers=list(choice.used))
    sess.eventad_info = info
    return sess


def session_info(sess) -> SessionInfo | None:
    """The SessionInfo of a session made by `create_session` (None for any other)."""
    return getattr(sess, "eventad_info", None)
