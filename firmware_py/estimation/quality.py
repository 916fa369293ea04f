"""How far to trust one estimate: each frame measured against what calibration looked like.

The angle frame's `Quality` (0 none, 1 as good as at calibration) is the product of three
shares, each 1 at calibration:

- points: the healthy share of the model's kept points (a lost point no longer informs the
  estimate; the model in use is refit without it);
- residual: how well LK matched this frame, as the calibration's typical frame-to-frame LK
  residual over this frame's (each capped at 1). LK's residual is the mean absolute grey-level
  difference between a point's window in the two frames; the frame's is the median over its
  healthy points. Speckle decorrelating, noise, lost contact and out-of-plane motion raise it;
- range: the share of the features in use that lie within the range the calibration saw,
  widened on each side by a tenth of that range (at least `MIN_MARGIN`, in the features' unit:
  pixels). A posture beyond the calibrated range, or points drifted off their tissue, are
  extrapolation for the regression.

It is a report, not a gate: the state machine's conditions (too few points, a blank or frozen
image, an angle out of range) decide validity. The reference is a few numbers and two arrays
of the feature count, stored in the model file (docs/formats.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

MARGIN_SHARE = 0.1  # of each feature's calibration range, on each side
MIN_MARGIN = 0.5  # px: a feature that barely moved in calibration may still jitter this much


@dataclass(frozen=True, slots=True)
class Quality:
    """One frame's three shares (each 0-1, 1 as at calibration) and their product."""

    points: float
    residual: float
    range: float

    @property
    def overall(self) -> float:
        return self.points * self.residual * self.range


@dataclass(frozen=True)
class QualityReference:
    """The calibration's typical LK residual and each feature's range, with the margins."""

    lk_residual: float
    feature_low: FloatArray  # the calibration's minimum of each feature, less the margin
    feature_high: FloatArray  # its maximum, plus the margin

    @classmethod
    def from_calibration(cls, lk_residuals: FloatArray, features: FloatArray) -> QualityReference:
        """`lk_residuals`: each calibration frame's residual (NaN where none was measured);
        `features`: (frames, features), the calibration's."""
        finite = lk_residuals[np.isfinite(lk_residuals)]
        residual = float(np.median(finite)) if finite.size else float("nan")
        low, high = features.min(axis=0), features.max(axis=0)
        margin = np.maximum(MARGIN_SHARE * (high - low), MIN_MARGIN)
        return cls(residual, low - margin, high + margin)

    def judge(
        self,
        n_healthy: int,
        n_kept: int,
        lk_residual: float,
        features: FloatArray,
        in_use: BoolArray | None = None,
    ) -> Quality:
        """This frame's quality. `in_use`: the features the model in use reads (None: all)."""
        points = n_healthy / n_kept if n_kept else 0.0
        if not math.isfinite(lk_residual):
            residual = 0.0  # nothing tracked this frame
        elif lk_residual <= self.lk_residual or not math.isfinite(self.lk_residual):
            residual = 1.0
        else:
            residual = self.lk_residual / lk_residual
        inside = (features >= self.feature_low) & (features <= self.feature_high)
        if in_use is not None:
            inside = inside[in_use]
        share = float(np.count_nonzero(inside)) / inside.size if inside.size else 0.0
        return Quality(points, residual, share)
