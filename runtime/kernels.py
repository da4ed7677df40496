"""Numba message kernels of the spline convolutions (one place; used by the batch and async runtimes).

``csr_messages``: destination-row CSR form. Row i of the output accumulates, in edge order,
feats[src[e]] @ table[widx[e]] for e in [ptr[i], ptr[i+1]).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, fastmath=True)
def csr_messages(feats, src, widx, ptr, table, out):  # pragma: no cover - compiled
    """out[i] += sum over e in [ptr[i], ptr[i+1]) of feats[src[e]] @ table[widx[e]] (float32).

    Zero inputs (ReLU outputs) are skipped; rows are split into chunks run in parallel.
    """
    c_in = feats.shape[1]
    c_out = out.shape[1]
    n = ptr.shape[0] - 1
    n_chunks = min(n, 64)
    for ch in range(n_chunks):
        acc = np.zeros(c_out, np.float32)
        for i in range(ch * n // n_chunks, (ch + 1) * n // n_chunks):
            acc[:] = 0.0
            for e in range(ptr[i], ptr[i + 1]):
                s = src[e]
                w = widx[e]
                for c in range(c_in):
                    v = feats[s, c]
                    if v != 0.0:
                        for o in range(c_out):
                            acc[o] += v * table[w, c, o]
            for o in range(c_out):
                out[i, o] += acc[o]
