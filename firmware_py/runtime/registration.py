"""Start-up registration: find the model's points in the live image, and judge how well it went.

The probe may have been taken off and put back since calibration, so before the first estimate
the tracker re-acquires every point from the stored keyframe that looks most like the live frame
(`PointTracker.reacquire`). Its own health mask says which points LK found; it cannot say whether
they were found in the right place. So each found point is tracked back from the live frame to
that keyframe (a forward-backward check, once, at start-up, where its cost does not matter):
a point that lands where it started was found consistently. Too few consistent points, or a
large median back-tracking error, is a refusal to run (`RegistrationError`), never a silent
start on a bad registration. Points found inconsistently are marked unhealthy, so the estimator
leaves them out (the ridge downdate) instead of starting from a false match.

The median, not the mean: the share of consistent points already counts the gross failures,
and a mean over the found points is dominated by them. On the full-size demo's trial 2 (72 s
into the phantom's session) 77 % of the points were consistent while a handful of false matches
put the mean at 2.17 px, a refusal the rest of the registration did not deserve.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from firmware_py.estimation.estimator import Estimator
from firmware_py.estimation.tracking import LK_EPSILON_PX
from hal.errors import SonojointError
from hal.types import GreyImage


class RegistrationError(SonojointError):
    """The model's points could not be found reliably in the live image."""


@dataclass(frozen=True, slots=True)
class RegistrationConfig:
    min_healthy_share: float = 0.6  # of the model's kept points, found and consistent
    max_fb_error_px: float = 1.0  # median forward-backward error of the found points
    fb_point_px: float = 2.0  # a point whose own error is above this is not counted as found


@dataclass(frozen=True, slots=True)
class Registration:
    n_kept: int  # points the model uses
    n_found: int  # of those, found by LK and consistent forward-backward
    healthy_share: float
    fb_error_px: float  # median over the points LK found (inf if none)
    keyframe: int

    def as_dict(self) -> dict[str, float | int]:
        return {
            "n_kept": self.n_kept,
            "n_found": self.n_found,
            "healthy_share": self.healthy_share,
            "fb_error_px": self.fb_error_px,
            "keyframe": self.keyframe,
        }


def register(
    estimator: Estimator, image: GreyImage, config: RegistrationConfig | None = None
) -> Registration:
    """Re-acquire `estimator`'s points on `image`; measure; raise if too poor."""
    config = config or RegistrationConfig()
    tracker = estimator.tracker
    expected = tracker.keyframes.images[0].shape
    if image.shape != expected:  # LK cannot compare images of two sizes (a cv2 assertion)
        raise RegistrationError(
            f"live frames are {image.shape[1]}x{image.shape[0]} px, the model was calibrated on "
            f"{expected[1]}x{expected[0]}: use the same probe settings and crop (--roi)"
        )
    step = tracker.reacquire(image)
    source = tracker.keyframes.images[step.keyframe]
    start = tracker.keyframes.points[step.keyframe]
    tc = tracker.config
    back, status, _ = cv2.calcOpticalFlowPyrLK(
        image,
        source,
        tracker.points,
        None,
        winSize=(tc.win_size_px, tc.win_size_px),
        maxLevel=tc.max_level,
        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, LK_EPSILON_PX),
    )
    back = np.asarray(back, dtype=np.float32).reshape(-1, 2)
    error = np.linalg.norm(back - start, axis=1)
    found = tracker.healthy & estimator.kept & status.ravel().astype(bool)
    n_kept = int(estimator.kept.sum())
    fb = float(np.median(error[found])) if found.any() else float("inf")
    consistent = found & (error <= config.fb_point_px)
    tracker.healthy &= consistent | ~estimator.kept  # a false match is not a start
    n_found = int(consistent.sum())
    result = Registration(n_kept, n_found, n_found / max(n_kept, 1), fb, step.keyframe)
    if result.healthy_share < config.min_healthy_share or not fb <= config.max_fb_error_px:
        raise RegistrationError(
            f"start-up registration too poor: {n_found} of {n_kept} model points found "
            f"({100 * result.healthy_share:.0f} %, need {100 * config.min_healthy_share:.0f} %), "
            f"median forward-backward error {fb:.2f} px (limit {config.max_fb_error_px:.2f}): "
            "check probe placement and gel, or recalibrate"
        )
    return result
