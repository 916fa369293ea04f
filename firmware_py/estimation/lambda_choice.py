"""How a calibration chooses its ridge lambda: fixed, or by h-block cross-validation.

`lam="auto"` asks for cross-validation (ridge_cv.py). Which kind matters more than anything
else about it. Scored on the recordings that follow the calibration (`python -m
bench.bench_lambda`, docs/ridge.md "Which lambda holds on later recordings"):

- leave-one-frame-out (LOO), GCV and 1 s blocks all choose lambdas of 0.01-0.3 on the
  simulator, where every neighbouring frame is nearly the held-out one, and their models are
  about 50 % worse on the later trials than the fixed default's (summed over four seeds);
- h-block CV, which holds out a movement period (4 s) and also the period on each side of it,
  so that no held-out frame is predicted from its own cycle, chose 32-464 and came within
  3 % of the default (and of the best lambda on the test trials, within 10 %).

So "auto" is h-block CV. It needs a calibration of at least twice the held-out span (block
and both gaps: 24 s at the defaults), so that every fold still trains on half of it; the
real clips of ../shared/data calibrate on 2-6 s, where no criterion tried held up (each
summed 21-40 % worse than the default over twelve splits). A calibration that short gets the
scale's default lambda instead, and `LambdaChoice.how` says so.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from .ridge import RidgeModel, fit_ridge


@dataclass(frozen=True)
class LambdaChoice:
    model: RidgeModel
    how: str  # one line for reports: the criterion, or why the default was used


def cross_validation_span_s(block_s: float, gap_s: float) -> float:
    """The shortest calibration (s) h-block CV runs on: twice a block with both its gaps."""
    return 2.0 * (block_s + 2.0 * gap_s)


def choose_lambda(
    features: npt.ArrayLike,
    angles: npt.ArrayLike,
    lam: float | Literal["auto"],
    default_lam: float,
    fs_hz: float,
    *,
    block_s: float,
    gap_s: float,
    keep_downdate: bool,
    common_scale: bool,
    tick: Callable[[], None] | None = None,
) -> LambdaChoice:
    """Fit at `lam`, or for "auto" at the lambda h-block CV chooses (`default_lam` when the
    calibration is shorter than `cross_validation_span_s`). `tick` is called as the CV works
    through its blocks (it can take a minute): raise from it to cancel."""
    how = "fixed"
    if lam == "auto":
        n_frames = np.asarray(angles).shape[0]
        needed_s = cross_validation_span_s(block_s, gap_s)
        if n_frames / fs_hz >= needed_s:
            model = fit_ridge(
                features,
                angles,
                "auto",
                criterion="block",
                block_frames=max(1, round(block_s * fs_hz)),
                gap_frames=round(gap_s * fs_hz),
                keep_downdate=keep_downdate,
                common_scale=common_scale,
                tick=tick,
            )
            how = f"h-block cross-validation ({block_s:g} s blocks, {gap_s:g} s gaps each side)"
            return LambdaChoice(model, how)
        lam = default_lam
        how = (
            f"the scale's default; {n_frames / fs_hz:.1f} s of calibration is too short for "
            f"cross-validation in {block_s:g} s blocks with {gap_s:g} s gaps (needs "
            f"{needed_s:g} s)"
        )
    model = fit_ridge(features, angles, lam, keep_downdate=keep_downdate, common_scale=common_scale)
    return LambdaChoice(model, how)
