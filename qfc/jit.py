"""Compiled step kernels: the one place that says how the loop's hot arithmetic is compiled.

The companion flies N = 1 vehicle in real time, where numpy's per-call overhead (about 1 us per operation on
this project's 2-core machine, a few hundred operations per module) and not the arithmetic sets the cost of a
tick; batch flights fly N = 1,000 through the same code. A module's hot arithmetic is therefore written once, as
a loop over the leading vehicle axis, and compiled by numba (Lam, Pitrou and Seibert 2015) to machine code:
one implementation serves both (issue 13: no second scalar copy of the math).

:func:`kernel` compiles ahead of the first call and keeps the machine code in ``__pycache__`` beside the source
(``cache=True``: the first process after an edit compiles, the others load it), releases the GIL while it runs
(``nogil=True``: the telemetry publisher's thread is not held up by the loop, nor the loop by it), and keeps
IEEE semantics (no ``fastmath``: the sliding-mode laws' sign() terms must see the same numbers on every run).
``NUMBA_DISABLE_JIT=1`` in the environment runs the same kernels as plain Python (to debug them).

BLAS on one thread (:func:`limit_blas_threads`, on import): the loop's linear algebra is tiny ((N, 4) x (4, 4)
products, the fast estimator's 3 x 3 Riccati equations at start-up), and OpenBLAS's thread pool cost more than it
computed: on the shared 2-core machine a (1000, 4) @ (4, 4) product took 37 us of wall time (12 us of CPU) with
the pool and 16 us (4 us) without, and building the default companion 2.4 s instead of 0.2 s. OpenBLAS splits a
product over its output's rows and columns, never inside one dot product, so the numbers are the same
(docs/tuning/performance.md). An ``OPENBLAS_NUM_THREADS`` set by the user is kept.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, TypeVar

import numba
import numpy as np

F = TypeVar("F", bound=Callable[..., Any])

BLAS_THREADS_ENV = "OPENBLAS_NUM_THREADS"


def limit_blas_threads(threads: int = 1) -> list[str]:
    """Run BLAS on ``threads`` threads (module docstring), unless the user set ``OPENBLAS_NUM_THREADS``: the
    variable for the libraries loaded later and for child processes, and threadpoolctl's limit for the BLAS
    libraries already loaded (numpy's, scipy's). Returns the paths of the libraries limited; nothing where
    threadpoolctl finds none (quietly: a speed setting, not a requirement)."""
    if os.environ.get(BLAS_THREADS_ENV):
        return []
    os.environ[BLAS_THREADS_ENV] = str(threads)
    from threadpoolctl import threadpool_info, threadpool_limits

    threadpool_limits(limits=int(threads), user_api="blas")  # not used as a context: the limit stays
    return [str(info["filepath"]) for info in threadpool_info() if info.get("user_api") == "blas"]


limit_blas_threads()


def contiguous(x: Any, shape: tuple[int, ...]) -> np.ndarray:
    """``x`` (a number or an array) broadcast to ``shape`` as a C-contiguous float array: what a kernel takes
    (one compiled specialization per layout, so inputs are given one layout)."""
    if type(x) is np.ndarray and x.shape == shape and x.dtype == np.float64 and x.flags.c_contiguous:
        return x  # already what a kernel takes (the common case in the loop: no copy, no numpy call)
    return np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=float), shape))


def kernel(function: F) -> F:
    """Compile ``function`` (module docstring)."""
    return numba.njit(cache=True, nogil=True)(function)  # type: ignore[return-value]
