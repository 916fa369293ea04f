"""Who gets the cores in a per-frame loop: OpenCV's LK passes, not BLAS.

OpenCV runs each LK pass on every core. numpy, SciPy and OpenCV each carry an OpenBLAS, which
threads any product above a size threshold and whose workers then spin for a while after the
call. A frame's products are small (the field fit's 1000 x 64, the keyframe search), so a
second BLAS thread buys next to nothing, and its spinning worker takes a core from the next LK
pass. Measured on the real frames at 512 px with 1000 points (2026-12-17): 397 offline steps
back to back took 2.61-2.92 s with one BLAS thread against 3.06-3.41 s with two (four runs
each, alternating), and `evaluate` ran at 144 against 138 frames/s. So the protocols and the
runtime loop run BLAS on one thread while they track frames (`one_blas_thread`). The stream
protocol's calibration fit, between its two loops, keeps the library's threads: "auto"'s
h-block cross-validation is one large job (10.6 s on two threads against 15.5 s on one, two
trials at 1000 points, docs/ridge.md).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import ParamSpec, TypeVar

from threadpoolctl import threadpool_limits

P = ParamSpec("P")
R = TypeVar("R")


def one_blas_thread() -> AbstractContextManager[object]:
    """Every BLAS loaded so far (numpy's, SciPy's, OpenCV's) on one thread, until the block
    ends; the counts before are then restored."""
    limits: AbstractContextManager[object] = threadpool_limits(limits=1, user_api="blas")
    return limits


def with_one_blas_thread(func: Callable[P, R]) -> Callable[P, R]:
    """`func` runs inside `one_blas_thread()` (the libraries are looked up at each call, so
    that one loaded after import is covered too)."""

    @functools.wraps(func)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        with one_blas_thread():
            return func(*args, **kwargs)

    return wrapper
