"""The estimate's quality: healthy points, LK residual and the features' calibration range."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from firmware_py.estimation.estimator import Calibrator, Estimator, EstimatorConfig
from firmware_py.estimation.quality import MIN_MARGIN, QualityReference
from firmware_py.estimation.tracking import TrackerConfig
from hal.video import open_clip

from .synthetic import moving_clip


def test_the_reference_widens_each_range_and_judges_each_part() -> None:
    calibration = np.array([[0.0, 5.0], [10.0, 5.2], [4.0, 5.1]])  # (frames, features)
    reference = QualityReference.from_calibration(np.array([math.nan, 2.0, 2.0, 3.0]), calibration)
    assert reference.lk_residual == 2.0  # the median of the frames that measured one
    np.testing.assert_allclose(reference.feature_low, [0.0 - 1.0, 5.0 - MIN_MARGIN])
    np.testing.assert_allclose(reference.feature_high, [10.0 + 1.0, 5.2 + MIN_MARGIN])

    inside = np.array([10.9, 5.6])
    q = reference.judge(90, 100, 1.5, inside)
    assert (q.points, q.residual, q.range) == (0.9, 1.0, 1.0)
    assert q.overall == pytest.approx(0.9)
    q = reference.judge(100, 100, 4.0, np.array([11.1, 5.6]))  # twice the residual, one out
    assert (q.residual, q.range) == (0.5, 0.5)
    assert reference.judge(100, 100, 2.0, np.array([11.1, 5.6]), np.array([False, True])).range == 1
    assert reference.judge(0, 100, math.nan, inside).overall == 0.0  # nothing tracked


def _calibrate(folder: Path, config: EstimatorConfig) -> tuple[Estimator, list[np.ndarray]]:
    clips = [open_clip(moving_clip(folder, f"q{i}", n=130, t0_s=i * 130 / 63)) for i in range(2)]
    calibrator = Calibrator(config)
    calibrator.add_recording(clips[0])
    return calibrator.fit(63.0), list(clips[1].frames())


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Estimator, list[np.ndarray]]:
    config = EstimatorConfig(tracker=TrackerConfig(max_corners=150, min_points=20))
    return _calibrate(tmp_path_factory.mktemp("clips"), config)


def test_quality_is_high_on_the_calibrated_movement_and_falls_with_noise_and_strays(
    calibrated: tuple[Estimator, list[np.ndarray]],
) -> None:
    """The next clip of the same movement is judged as calibration was; the same frames with
    strong noise raise LK's residual; points moved off their calibrated range leave it."""
    estimator, frames = calibrated
    estimator.tracker.reacquire(frames[0])
    clean = [estimator.step(frame).quality for frame in frames[1:60]]
    assert all(q is not None for q in clean)
    overall = np.array([q.overall for q in clean if q is not None])
    assert np.median(overall) > 0.9

    rng = np.random.default_rng(1)
    noisy = []
    for frame in frames[60:120]:
        speckled = np.clip(frame + rng.normal(0.0, 25.0, frame.shape), 0, 255).astype(np.uint8)
        q = estimator.step(speckled).quality
        assert q is not None
        noisy.append(q.residual)
    assert np.median(noisy) < 0.5 * min(1.0, float(np.median([q.residual for q in clean if q])))

    # Half the kept points 30 px to the right, still healthy: with the common translation
    # taken out, those sit 15 px right of where calibration had them and the others 15 px
    # left, so every x feature is out of its range (6 px of stretch each way) and no y one.
    tracker = estimator.tracker
    kept = np.flatnonzero(estimator.kept & tracker.healthy)
    before = estimator.estimate().quality
    assert before is not None and before.range > 0.95
    tracker.points[kept[::2], 0] += 30.0
    q = estimator.estimate().quality
    assert q is not None and q.points == 1.0
    assert q.range == pytest.approx(0.5, abs=0.03)


def test_lost_points_do_not_count_against_the_range(tmp_path: Path) -> None:
    """A lost point's frozen coordinates are not read by the model in use (it is refit
    without them), so wherever they lie they leave the range share alone; the points share
    falls. Without the field cleaning, which would pull them back towards the field anyway."""
    config = EstimatorConfig(tracker=TrackerConfig(max_corners=150, min_points=20), field=None)
    estimator, frames = _calibrate(tmp_path, config)
    estimator.tracker.reacquire(frames[0])
    estimator.step(frames[1])
    tracker = estimator.tracker
    kept = np.flatnonzero(estimator.kept & tracker.healthy)
    lost = kept[1::3]
    tracker.healthy[lost] = False
    tracker.points[lost, 0] += 30.0
    q = estimator.estimate().quality
    assert q is not None and q.range > 0.95
    assert q.points == pytest.approx(1 - len(lost) / estimator.kept.sum(), abs=0.01)
