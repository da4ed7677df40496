"""The kernel and thread tests again, with numba compiling for other CPUs than this host.

The same-bits guarantees (any thread count, serial = parallel, pair layout = int64 brute force)
must not hold only for the vector width and features of the CPU they were written on. A child
pytest re-runs the kernel test modules with ``NUMBA_CPU_NAME`` set, so every numba kernel is
compiled for that CPU instead of the host:

- ``generic``: baseline x86-64 (SSE2; the <16 x float> tiles become four xmm chains and the
  FMAs library calls), on every host;
- ``haswell`` (AVX2 + FMA, 256-bit vectors: the AMD EPYC hosts' own width), on hosts with
  AVX-512, where it is a different code path from the host's own.

With NUMBA_CPU_NAME set, ``int8_kernels.HAS_VNNI`` is false, so the int16-pair layout runs (the
path of every CPU without VNNI, Orin's included). Cross-compilation for aarch64 is in
tests/test_cross_target.py.
"""

from __future__ import annotations

import os

import llvmlite.binding as llvm
import pytest

from tests.child_pytest import run_child_pytest

MODULES = ("tests/test_threads.py", "tests/test_int8_kernels.py",
           "tests/test_incremental_fast_paths.py", "tests/test_exact_any_threads.py")  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("cpu", ["generic", "haswell"])
def test_kernel_tests_pass_when_numba_compiles_for(cpu, tmp_path):
    if cpu == "haswell" and not llvm.get_host_cpu_features().get("avx512f"):
        pytest.skip("haswell's 256-bit vectors are this host's own code path (no AVX-512)")
    if os.environ.get("NUMBA_CPU_NAME"):
        pytest.skip("already inside a NUMBA_CPU_NAME run")
    env = dict(os.environ, NUMBA_CPU_NAME=cpu)
    env.pop("NUMBA_CPU_FEATURES", None)
    counts = run_child_pytest(list(MODULES), env, tmp_path / "junit.xml", timeout=1200)
    ran = counts["tests"] - counts["skipped"]
    assert ran >= 20 and counts["failures"] == counts["errors"] == 0, counts  # really ran
