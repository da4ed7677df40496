"""How many cores this host gives a process right now: an embarrassingly parallel probe.

A shared machine (other jobs on the cores) gives a parallel region less than its thread count;
`eventad bench async` measures this probe in the same run as the runtime, so the runtime's
thread scaling can be read against what the host allowed (``host_parallel_speedup``).
"""

from __future__ import annotations

import time

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, parallel=True)
def busy_kernel(x: np.ndarray, out: np.ndarray, rounds: int) -> None:  # pragma: no cover
    """out[i] = ``rounds`` iterations of a logistic map from x[i] (float64 [N]): arithmetic
    only, every element on its own, so n threads can be n times as fast."""
    for i in numba.prange(x.shape[0]):
        v = x[i]
        for _ in range(rounds):
            v = 3.9 * v * (1.0 - v)
        out[i] = v


def host_parallel_speedup(n: int, size: int = 1 << 18, rounds: int = 64, repeats: int = 3) -> float:
    """Speedup of `busy_kernel` at ``n`` threads over 1 thread, best of ``repeats`` each (the
    two alternate); 1.0 for n <= 1."""
    from eventad.runtime.core import threads as graph_threads

    if n <= 1:
        return 1.0
    x = np.linspace(0.01, 0.99, size)
    out = np.empty_like(x)
    best: dict[int, float] = {}
    for _ in range(repeats):
        for k in (1, n):
            with graph_threads.use_threads(k):
                busy_kernel(x, out, 1)  # compiled, this count's threads started
                t0 = time.perf_counter()
                busy_kernel(x, out, rounds)
                dt = time.perf_counter() - t0
            best[k] = min(best.get(k, float("inf")), dt)
    return best[1] / best[n]
