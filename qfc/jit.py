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
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import numba
import numpy as np

F = TypeVar("F", bound=Callable[..., Any])


def contiguous(x: Any, shape: tuple[int, ...]) -> np.ndarray:
    """``x`` (a number or an array) broadcast to ``shape`` as a C-contiguous float array: what a kernel takes
    (one compiled specialization per layout, so inputs are given one layout)."""
    if type(x) is np.ndarray and x.shape == shape and x.dtype == np.float64 and x.flags.c_contiguous:
        return x  # already what a kernel takes (the common case in the loop: no copy, no numpy call)
    return np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=float), shape))


def kernel(function: F) -> F:
    """Compile ``function`` (module docstring)."""
    return numba.njit(cache=True, nogil=True)(function)  # type: ignore[return-value]
