"""The benches' common yardstick: one n x n Cholesky factorisation, timed in the same run."""

from __future__ import annotations

import time

import numpy as np


def cholesky_ms(n: int = 1000, repeats: int = 5, clock=time.perf_counter) -> float:
    """Median ms of one Cholesky factorisation of an n x n SPD matrix by `clock` (wall by
    default; `time.thread_time` for CPU), with this process's BLAS threads."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n))
    spd = a @ a.T + n * np.eye(n)
    times = []
    for _ in range(repeats):
        c0 = clock()
        np.linalg.cholesky(spd)
        times.append(1e3 * (clock() - c0))
    return float(np.median(times))
