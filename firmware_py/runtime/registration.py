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
    # Start-up and every recovery after an interruption alike (runtime/loop.py). Measured on
    # the real clips (docs/decisions/trusted-output.md): over 246 re-acquisitions the share fell
    # to 0.27 and the median error rose to 8 px while the angle stayed within 2.3 deg of an
    # uninterrupted run's; 60 % and 1 px refused 10 of 22 test clips at start-up.
    min_healthy_share: float = 0.25  # of the model's kept points, found and consistent
    max_fb_error_px: float = 4.0  # median forward-backward error of the found points
    fb_point_px: float = 2.0  # a point whose own error is above this is not counted as found


@dataclass(frozen=True, slots=True)
class Registration:
    n_kept: int  # points the model uses
    n_found: int  # of those, found by LK and consistent forward-backward
    healthy_share: float
    fb_error_px: float  # median over the points LK found (inf if none)
    keyframe: int
    passed: bool = True  # met the configuration's share and error limits

    def as_dict(self) -> dict[str, float | int]:
        return {
            "n_kept": self.n_kept,
            "n_found": self.n_found,
            "healthy_share": self.healthy_share,
            "fb_error_px": self.fb_error_px,
            "keyframe": self.keyframe,
            "passed": self.passed,
        }


def reacquire_verified(
    estimator: Estimator, image: GreyImage, config: RegistrationConfig | None = None
) -> Registration:
    """Re-acquire `estimator`'s points on `image` and check each one forward-backward.

    Points found inconsistently are marked unhealthy. `Registration.passed` says whether the
    result meets `config`: the start-up registration raises if not, the loop's recovery after
    an interruption (runtime/loop.py) keeps the angle not valid and tries again next frame."""
    config = config or RegistrationConfig()
    tracker = estimator.tracker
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
    share = n_found / max(n_kept, 1)
    passed = share >= config.min_healthy_share and fb <= config.max_fb_error_px
    return Registration(n_kept, n_found, share, fb, step.keyframe, passed)


def register(
    estimator: Estimator, image: GreyImage, config: RegistrationConfig | None = None
) -> Registration:
    """Re-acquire `estimator`'s points on `image`; measure; raise if too poor."""
    config = config or RegistrationConfig()
    expected = estimator.tracker.keyframes.images[0].shape
    if image.shape != expected:  # LK cannot compare images of two sizes (a cv2 assertion)
        raise RegistrationError(
            f"live frames are {image.shape[1]}x{image.shape[0]} px, the model was calibrated on "
            f"{expected[1]}x{expected[0]}: use the same probe settings and crop (--roi)"
        )
    result = reacquire_verified(estimator, image, config)
    if not result.passed:
        raise RegistrationError(
            f"start-up registration too poor: {result.n_found} of {result.n_kept} model points "
            f"found ({100 * result.healthy_share:.0f} %, need "
            f"{100 * config.min_healthy_share:.0f} %), median forward-backward error "
            f"{result.fb_error_px:.2f} px (limit {config.max_fb_error_px:.2f}): "
            "check probe placement and gel, or recalibrate"
        )
    return result
