"""What this host's CPU can do, and which integer path each int8 consumer takes on it.

One place decides every host-dependent int8 choice (docs/threads.md, "What each host runs"):

- onnxruntime's integer form (`integer_form`), used by the CNN/head int8 sessions
  (runtime/onnx/sessions.py, the CPU QDQ rewrite) and by the graph's ``MatMulInteger``
  (runtime/graph/int8_layers.py):
  * ``"u8s8"`` (uint8 activations x int8 weights) where the host's kernels sum u8 x s8 products
    exactly: x86-64 with AVX-512 VNNI or AVX-VNNI (``vpdpbusd`` accumulates into int32), and
    every non-x86 CPU (aarch64 NEON ``sdot``/``udot`` and widening multiply-adds accumulate into
    int32 too);
  * ``"u8u8"`` (weights shifted by +128 to uint8, zero point 128: the same grid) on x86-64
    without VNNI. There onnxruntime's U8S8 GEMM uses ``vpmaddubsw``, whose int16 pair sums
    saturate (90 % of a full-range product wrong, measured); its U8U8 kernel widens to int16
    first (``vpmaddwd``) and is exact.
  ``EVENTAD_INT8_FORM=u8s8|u8u8`` overrides the choice (tests force both on any host).
- the graph's own int8 kernel layout (runtime/graph/int8_kernels.py ``HAS_VNNI``): VNNI quads on
  avx512vnni hosts when numba compiles for the host, else the portable int16-pair IR.

Features come from LLVM's view of the host (``llvmlite.binding.get_host_cpu_features``), the
same view numba compiles for, so no ``/proc/cpuinfo`` parsing is needed.
"""

from __future__ import annotations

import functools
import os
import platform
from dataclasses import dataclass

INTEGER_FORMS = ("u8s8", "u8u8")
FORM_ENV = "EVENTAD_INT8_FORM"
_X86 = ("x86_64", "amd64", "i686", "i386")


@dataclass(frozen=True)
class HostCPU:
    """The host's architecture (``platform.machine()``, lower case) and int8-relevant features."""

    arch: str
    cpu_name: str
    avx2: bool = False
    avx512f: bool = False
    avx512vnni: bool = False
    avxvnni: bool = False
    amx_int8: bool = False
    neon: bool = False
    dotprod: bool = False

    @property
    def is_x86(self) -> bool:
        return self.arch in _X86

    @property
    def vnni(self) -> bool:
        """A u8 x s8 -> int32 dot product instruction (AVX-512 VNNI or AVX-VNNI)."""
        return self.avx512vnni or self.avxvnni

    def native_integer_form(self) -> str:
        """The exact and fastest onnxruntime integer form here (module doc)."""
        return "u8u8" if self.is_x86 and not self.vnni else "u8s8"


@functools.cache
def host_cpu() -> HostCPU:
    """This host's CPU as LLVM sees it (cached; features unknown read as absent)."""
    import llvmlite.binding as llvm

    try:
        feats = dict(llvm.get_host_cpu_features())
    except RuntimeError:  # LLVM could not read the features
        feats = {}
    arch = platform.machine().lower()
    return HostCPU(
        arch=arch,
        cpu_name=llvm.get_host_cpu_name(),
        avx2=bool(feats.get("avx2")),
        avx512f=bool(feats.get("avx512f")),
        avx512vnni=bool(feats.get("avx512vnni")),
        avxvnni=bool(feats.get("avxvnni")),
        amx_int8=bool(feats.get("amx-int8")),
        neon=bool(feats.get("neon")) or arch in ("aarch64", "arm64"),
        dotprod=bool(feats.get("dotprod")),
    )


def integer_form(form: str | None = None) -> str:
    """The onnxruntime integer form to use: ``form`` if given, else ``EVENTAD_INT8_FORM``, else
    the host's `HostCPU.native_integer_form`. Raises ValueError for an unknown name."""
    chosen = form if form is not None else os.environ.get(FORM_ENV, "").strip().lower() or None
    if chosen is None:
        return host_cpu().native_integer_form()
    if chosen not in INTEGER_FORMS:
        source = "integer form" if form is not None else FORM_ENV
        raise ValueError(f"{source} {chosen!r}; expected one of {', '.join(INTEGER_FORMS)}")
    return chosen
