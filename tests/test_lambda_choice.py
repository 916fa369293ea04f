"""How a calibration chooses lambda: h-block cross-validation, or the default when too short."""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np
import pytest

from firmware_py.estimation.estimator import (
    COMMON_SCALE_LAMBDA,
    Calibrator,
    EstimatorConfig,
)
from firmware_py.estimation.lambda_choice import (
    LambdaChoice,
    choose_lambda,
    cross_validation_span_s,
)
from firmware_py.estimation.ridge import fit_ridge
from firmware_py.estimation.tracking import TrackerConfig

from .synthetic_trials import trial

FS_HZ = 63.0


def _series(seconds: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Features that carry a 4 s sine, with noise correlated over neighbouring frames."""
    rng = np.random.default_rng(seed)
    n = round(seconds * FS_HZ)
    angle = 30.0 * np.sin(2 * np.pi * np.arange(n) / FS_HZ / 4.0)
    noise = np.cumsum(rng.standard_normal((n, 12)), axis=0) * 0.05
    features = np.outer(angle, rng.standard_normal(12)) + noise + rng.standard_normal((n, 12))
    return features, angle


def _choose(
    features: np.ndarray,
    angle: np.ndarray,
    lam: float | Literal["auto"] = "auto",
    tick: Callable[[], None] | None = None,
) -> LambdaChoice:
    return choose_lambda(
        features, angle, lam, COMMON_SCALE_LAMBDA, FS_HZ,
        block_s=4.0, gap_s=4.0, keep_downdate=True, common_scale=True, tick=tick,
    )  # fmt: skip


def _calibrator(lam: float | Literal["auto"], block_s: float) -> Calibrator:
    """Two 5 s synthetic trials tracked; "auto" with blocks and gaps of `block_s`."""
    config = EstimatorConfig(
        tracker=TrackerConfig(max_corners=100, min_points=20, win_size_px=13, max_level=1),
        lam=lam,
        cv_block_s=block_s,
        cv_gap_s=block_s,
    )
    calibrator = Calibrator(config)
    for recording in (trial(0), trial(1)):
        calibrator.add_recording(recording)
    return calibrator


def test_auto_is_h_block_cross_validation_with_the_period_as_block_and_gap() -> None:
    features, angle = _series(30.0)
    choice = _choose(features, angle)
    same = fit_ridge(
        features, angle, "auto", criterion="block", block_frames=252, gap_frames=252,
        keep_downdate=True, common_scale=True,
    )  # fmt: skip
    assert choice.model.cv is not None and choice.model.cv.criterion == "block"
    assert choice.model.lam == same.lam
    np.testing.assert_allclose(choice.model.cv.scores, same.cv.scores, rtol=1e-12)  # type: ignore[union-attr]
    assert choice.how == "h-block cross-validation (4 s blocks, 4 s gaps each side)"


def test_a_calibration_too_short_for_the_blocks_gets_the_default_and_says_why() -> None:
    assert cross_validation_span_s(4.0, 4.0) == 24.0
    features, angle = _series(23.0)
    choice = _choose(features, angle)
    assert choice.model.lam == COMMON_SCALE_LAMBDA and choice.model.cv is None
    assert choice.how == (
        "the scale's default; 23.0 s of calibration is too short for cross-validation in 4 s "
        "blocks with 4 s gaps (needs 24 s)"
    )
    # Just long enough: every fold still trains on at least half of the calibration.
    assert _choose(*_series(24.0)).model.cv is not None


def test_a_fixed_lambda_is_fitted_as_given() -> None:
    features, angle = _series(30.0)
    choice = _choose(features, angle, 42.0)
    assert choice.model.lam == 42.0 and choice.how == "fixed"


@pytest.mark.parametrize(
    ("lam", "block_s", "chose"),
    [("auto", 1.0, "h-block"), ("auto", 4.0, "the scale's default"), (300.0, 1.0, "fixed")],
)
def test_the_calibrator_reports_how_it_chose(
    lam: float | Literal["auto"], block_s: float, chose: str
) -> None:
    """10 s of calibration is enough for 1 s blocks and gaps, not for 4 s ones."""
    estimator = _calibrator(lam, block_s).fit(63.0)
    assert estimator.lambda_choice.startswith(chose)
    assert (estimator.model.cv is not None) == (chose == "h-block")


class _CancelledError(Exception):
    pass


def test_the_cross_validation_can_be_cancelled_from_its_tick() -> None:
    """The wizard cancels training by raising from its progress callback; block CV on a long
    calibration runs a minute without frames to count, so it calls back as it goes."""
    features, angle = _series(30.0)
    ticks: list[int] = []
    _choose(features, angle, tick=lambda: ticks.append(1))
    assert ticks

    def cancel() -> None:
        raise _CancelledError

    with pytest.raises(_CancelledError):
        _choose(features, angle, tick=cancel)


def test_the_calibrator_passes_its_progress_to_the_cross_validation() -> None:
    counts: list[int] = []
    estimator = _calibrator("auto", 1.0).fit(63.0, progress=counts.append)
    assert estimator.lambda_choice.startswith("h-block") and counts and set(counts) == {0}
