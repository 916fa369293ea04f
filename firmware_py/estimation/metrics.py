"""Accuracy of an angle estimate, in degrees, as the paper reports it (RMSE and R^2).

Both take raw angles (degrees), never z-scores: the paper's 1.82 deg and 0.985 are on the
goniometer's scale, and an RMSE in z units would depend on how much the participant moved.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from hal.errors import InputError

__all__ = ["MetricInputError", "r2", "rmse"]


class MetricInputError(InputError, ValueError):
    """The true and estimated angles cannot be compared (shape, emptiness, NaN)."""


def _pair(
    y_true: npt.ArrayLike, y_pred: npt.ArrayLike
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Both series as 1-D float64 of one length, finite, non-empty."""
    t = np.asarray(y_true, dtype=np.float64).reshape(-1)
    p = np.asarray(y_pred, dtype=np.float64).reshape(-1)
    if t.shape != p.shape:
        raise MetricInputError(f"true and estimated angles differ in length: {t.size} vs {p.size}")
    if t.size == 0:
        raise MetricInputError("no angles to compare")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
        raise MetricInputError("angles contain NaN or infinity; drop or fill those frames first")
    return t, p


def rmse(y_true: npt.ArrayLike, y_pred: npt.ArrayLike) -> float:
    """Root-mean-square error in degrees."""
    t, p = _pair(y_true, y_pred)
    return float(np.sqrt(np.mean((t - p) ** 2)))


def r2(y_true: npt.ArrayLike, y_pred: npt.ArrayLike) -> float:
    """Coefficient of determination, 1 - SS_res / SS_tot (can be negative for a bad estimate).

    Undefined when the true angle does not vary, so that raises rather than returning a number
    that looks like a result.
    """
    t, p = _pair(y_true, y_pred)
    if t.size < 2:
        raise MetricInputError(f"R^2 needs at least 2 frames, got {t.size}")
    ss_tot = float(np.sum((t - t.mean()) ** 2))
    if ss_tot == 0.0:
        raise MetricInputError("R^2 is undefined: the true angle does not vary")
    return 1.0 - float(np.sum((t - p) ** 2)) / ss_tot
