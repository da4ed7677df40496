"""Every kernel written as LLVM IR also compiles for an Orin's CPU (aarch64, NEON + dotprod).

The product runs on 12 Cortex-A78AE cores; this machine is x86-64. The kernels whose rows are
LLVM IR of our own (runtime/graph/message_kernels.py register tiles,
runtime/graph/int8_kernels.py int16 pairs) must
not depend on x86: each is compiled here afresh (no cache), the IR modules numba generates for
it are captured before LLVM optimises them for the host, retargeted to
``aarch64-unknown-linux-gnu`` (triple and data layout; host cpu/feature attributes dropped),
optimised at O3 and turned into assembly by llvmlite's AArch64 backend for ``cortex-a78ae``
with ``+neon,+dotprod``. The only x86-only kernel, the VNNI quad layout (``vpdpbusd``), is
used behind ``int8_kernels.HAS_VNNI``, which reads the host's avx512vnni and is never true on
aarch64; its portable path is the pair layout compiled here.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import llvmlite.binding as llvm
import numba
import numpy as np
import pytest
from numba.core import codegen

from eventad.runtime.graph import int8_kernels
from eventad.runtime.graph import int8_layers as int8
from eventad.runtime.graph import message_kernels as kernels

TRIPLE = "aarch64-unknown-linux-gnu"
CPU, FEATURES = "cortex-a78ae", "+neon,+dotprod"


@pytest.fixture(scope="module")
def target_machine():
    llvm.initialize_all_targets()
    llvm.initialize_all_asmprinters()
    return llvm.Target.from_triple(TRIPLE).create_target_machine(cpu=CPU, features=FEATURES, opt=3)


@contextmanager
def captured_ir(monkeypatch, module, names: tuple[str, ...]) -> Iterator[list[str]]:
    """Replace ``module.<name>`` by uncached copies of those dispatchers for the block and
    collect the IR text of every module numba adds to a code library meanwhile (before LLVM's
    host optimisation and code generation)."""
    texts: list[str] = []
    for name in names:
        disp = getattr(module, name)
        opts = {k: v for k, v in disp.targetoptions.items() if k not in ("cache", "nopython")}
        monkeypatch.setattr(module, name, numba.njit(**opts)(disp.py_func))
    original = codegen.CPUCodeLibrary.add_ir_module

    def record(self, ir_module):
        texts.append(str(ir_module))
        return original(self, ir_module)

    monkeypatch.setattr(codegen.CPUCodeLibrary, "add_ir_module", record)
    yield texts
    monkeypatch.setattr(codegen.CPUCodeLibrary, "add_ir_module", original)


def compile_for_aarch64(texts: list[str], tm) -> tuple[str, str]:
    """(optimised IR, assembly) of the captured modules linked and built for TRIPLE."""
    assert texts, "nothing was compiled: the kernel was already compiled in this process"

    def retarget(text: str) -> str:
        text = re.sub(r'target triple = "[^"]*"', f'target triple = "{TRIPLE}"', text)
        text = re.sub(
            r'target datalayout = "[^"]*"', f'target datalayout = "{tm.target_data}"', text
        )
        return re.sub(r'"target-(cpu|features)"="[^"]*"', "", text)

    mods = [llvm.parse_assembly(retarget(t)) for t in texts]
    linked = mods[0]
    for m in mods[1:]:
        linked.link_in(m)
    linked.verify()
    pb = llvm.create_pass_builder(tm, llvm.create_pipeline_tuning_options(speed_level=3))
    pb.getModulePassManager().run(linked, pb)
    return str(linked), tm.emit_assembly(linked)


def _csr_inputs(rng, c_out: int, n: int = 24, c_in: int = 9):
    feats = rng.standard_normal((n, c_in)).astype(np.float32)
    src = rng.integers(0, n, 3 * n).astype(np.int64)
    dst = np.sort(rng.integers(0, n, 3 * n)).astype(np.int64)
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(dst, minlength=n), out=ptr[1:])
    widx = rng.integers(0, 4, 3 * n).astype(np.int64)
    table = rng.standard_normal((4, c_in, c_out)).astype(np.float32)
    return feats, src, widx, ptr, table, np.zeros((n, c_out), np.float32)


def _float_kernels(rng) -> None:
    """csr_messages (tiles 64/32/16 and the generic row) and basis_messages (float and int32 z),
    on small inputs (the prange kernels inline the same row functions)."""
    for c_out in (64, 32, 16, 5):
        args = _csr_inputs(rng, c_out)
        kernels.csr_messages_serial(*args, 0, args[3].shape[0] - 1)
    n, kk, e = 24, 9, 60
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(np.sort(rng.integers(0, n, e)), minlength=n), out=ptr[1:])
    src = rng.integers(0, n, e).astype(np.int64)
    index = rng.integers(0, kk, (e, 4)).astype(np.int64)
    weight = rng.random((e, 4)).astype(np.float32)
    for z in (rng.standard_normal((n * kk, 32)).astype(np.float32),
              rng.integers(-99, 99, (n * kk, 32)).astype(np.int32)):  # fmt: skip
        out = np.zeros((n, 32), np.float32)
        kernels.basis_messages_serial(z, src, index, weight, ptr, np.int64(kk), out, 0, n)


def _int8_pair_kernels(rng) -> None:
    """The int8 LUT conv in the portable pair layout (quantize_pairs + conv_rows_serial)."""
    n, c_in, c_out, radius = 40, 7, 16, 2
    act = int8.ActQuant(0.02, 0, "int8")
    rq, rs = int8.quantize_weight(rng.standard_normal((c_in, c_out)).astype(np.float32))
    lut = rng.standard_normal(((2 * radius + 1) ** 2, c_in, c_out)).astype(np.float32)
    tq, ts = int8.quantize_weight(lut)
    _, a = int8_kernels.quantize_pairs(
        rng.uniform(-1, 1, (n, c_in)).astype(np.float32),
        *act._clip_args(),
        np.int32(act.code_zero_point),
    )
    t = int8_kernels.pair_table(tq, rq).reshape(-1)
    ptr = np.arange(n + 1, dtype=np.int64)
    src = rng.integers(0, n, n).astype(np.int64)
    rows = rng.integers(0, tq.shape[0], n).astype(np.int64)
    out = np.empty((n, c_out), np.float32)
    vecs = [np.ascontiguousarray(np.broadcast_to(v, (c_out,)), np.float32) for v in (rs, rs, ts)]
    groups, blocks = (0,) * ((c_in + 1) // 2), (0,)
    int8_kernels.conv_rows_serial(a, t, src, rows, ptr, out, *vecs, 0, n, groups, blocks)


CASES: dict[str, tuple[object, tuple[str, ...], Callable, tuple[str, ...]]] = {
    # name: (module, dispatchers recompiled, driver, instructions the A78AE code must contain)
    "float tiles": (
        kernels,
        ("csr_messages_serial", "basis_messages_serial"),
        _float_kernels,
        ("fmla",),  # the tiles' explicit llvm.fma -> NEON fused multiply-add
    ),
    "int8 pairs": (
        int8_kernels,
        ("quantize_pairs", "conv_rows_serial"),
        _int8_pair_kernels,
        (),
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_ir_kernels_compile_for_aarch64_neon_dotprod(case, monkeypatch, target_machine):
    module, names, drive, instructions = CASES[case]
    with captured_ir(monkeypatch, module, names) as texts:
        drive(np.random.default_rng(0))
    ir_text, asm = compile_for_aarch64(texts, target_machine)
    assert "llvm.x86" not in ir_text and "x86" not in target_machine.triple
    for name in names:  # every kernel is defined (compiled), not only declared
        assert re.search(rf"define [^\n]*{name}", ir_text), name
    assert re.search(r"\bv\d+\.(4s|8h|16b)\b", asm), "no NEON vector code"
    for ins in instructions:
        assert re.search(rf"\b{ins}\b", asm), ins


def test_x86_only_path_is_behind_the_vnni_flag():
    """The one x86 intrinsic (vpdpbusd) is reachable only with HAS_VNNI, which needs avx512vnni
    on the host and numba compiling for it; the pair layout (above) serves every other CPU."""
    import inspect

    src = inspect.getsource(int8_kernels)
    assert src.count("llvm.x86.") == 1 and "llvm.x86.avx512.vpdpbusd.512" in src
    features = llvm.get_host_cpu_features()
    compiling_for_host = not (numba.config.CPU_NAME or numba.config.CPU_FEATURES)
    has_vnni = int8_kernels.HAS_VNNI
    assert has_vnni == (bool(features.get("avx512vnni")) and compiling_for_host)
