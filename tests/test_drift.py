"""Probe slip and drift: relative features ignore a common translation of the view.

A probe that slides over the skin moves every tracked point the same way, slowly; absolute
coordinates read that as angle (README, "Open problems"; docs/drift.md). Relative features
(`EstimatorConfig(relative_features=True)`, off by default) do not. These tests check the
invariance itself, with and without lost points, that it holds end to end on a clip whose view
slides after calibration, and that the model file keeps what it needs.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.estimation.estimator import Calibrator, EstimatorConfig, relative_points
from firmware_py.estimation.model_file import SavedModel, load_model, save_model
from firmware_py.estimation.tracking import TrackerConfig
from hal.video import open_clip

from .synthetic import moving_clip

# Point features without the field cleaning (on by default): these tests are about what the
# relative option does to the coordinates themselves.
CONFIG = EstimatorConfig(tracker=TrackerConfig(max_corners=200, min_points=20), field=None)
ABSOLUTE = dataclasses.replace(CONFIG, relative_features=False)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    dx=st.floats(-50, 50),
    dy=st.floats(-50, 50),
    n_lost=st.integers(0, 15),
)
def test_relative_points_ignore_a_common_translation(
    seed: int, dx: float, dy: float, n_lost: int
) -> None:
    rng = np.random.default_rng(seed)
    reference = rng.uniform(0, 256, (20, 2))
    points = reference + rng.normal(0, 5, (20, 2))
    healthy = np.ones(20, dtype=bool)
    healthy[rng.choice(20, n_lost, replace=False)] = False
    shifted = points + np.array([dx, dy])
    # Lost points keep their last (untranslated) place, as the tracker freezes them.
    shifted[~healthy] = points[~healthy]
    np.testing.assert_allclose(
        relative_points(shifted, healthy, reference)[healthy],
        relative_points(points, healthy, reference)[healthy],
        atol=1e-9,
    )


def test_relative_points_with_every_point_healthy_are_the_calibration_features() -> None:
    rng = np.random.default_rng(1)
    reference = rng.uniform(0, 256, (30, 2))
    points = reference + rng.normal(0, 3, (30, 2))
    expected = points - points.mean(axis=0)
    np.testing.assert_allclose(relative_points(points, np.ones(30, bool), reference), expected)


def _slid(frame: npt.NDArray[np.uint8], dx: float) -> npt.NDArray[np.uint8]:
    """The view moved dx px along the muscle (x), as a probe slipping over the skin moves it."""
    matrix = np.array([[1.0, 0.0, dx], [0.0, 1.0, 0.0]])
    h, w = frame.shape
    return np.asarray(
        cv2.warpAffine(frame, matrix, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT),
        dtype=np.uint8,
    )


def _errors_under_slip(tmp_path: Path, relative: bool) -> tuple[float, float]:
    """Mean |error| (deg) on a replay of the calibration clip without and with a slid view."""
    clip = open_clip(moving_clip(tmp_path, f"cal{relative}", n=130))
    frames = list(clip.frames())
    calibrator = Calibrator(dataclasses.replace(CONFIG, relative_features=relative))
    for frame, t, angle in zip(frames, clip.t_s, clip.angle_deg, strict=True):
        calibrator.add(frame, float(t), float(angle))
    estimator = calibrator.fit(63.0)
    # Replay the same movement while the view slides by up to 6 px (0.05 px a frame).
    errors = []
    for i, (frame, angle) in enumerate(zip(frames, clip.angle_deg, strict=True)):
        estimate = estimator.step(_slid(frame, 0.05 * i)).angle_deg
        errors.append(abs(estimate - angle))
    return float(np.mean(errors[:20])), float(np.mean(errors[-20:]))


def test_slid_view_moves_the_absolute_estimate_but_not_the_relative_one(tmp_path: Path) -> None:
    early_abs, late_abs = _errors_under_slip(tmp_path, relative=False)
    early_rel, late_rel = _errors_under_slip(tmp_path, relative=True)
    # The clip slides 1/6 px per deg, so ~6 px of slip reads as tens of degrees in absolute
    # coordinates; relative features stay as good as at the start.
    assert late_abs > 10.0 > 3 * early_abs
    assert late_rel < 2.0 and late_rel < early_rel + 1.0
    assert late_rel < late_abs / 5


def test_relative_reference_survives_the_round_trip(tmp_path: Path) -> None:
    clip = open_clip(moving_clip(tmp_path, "ref", n=70))
    calibrator = Calibrator(dataclasses.replace(CONFIG, relative_features=True))
    for frame, t, angle in zip(clip.frames(), clip.t_s, clip.angle_deg, strict=True):
        calibrator.add(frame, float(t), float(angle))
    estimator = calibrator.fit(63.0)
    assert estimator.relative_features and estimator.relative_reference is not None
    assert estimator.relative_reference.shape == (int(estimator.kept.sum()), 2)
    path = tmp_path / "m.npz"
    save_model(path, SavedModel.from_estimator(estimator, {}))
    restored = load_model(path).to_estimator()
    assert restored.relative_features
    assert restored.relative_reference is not None
    np.testing.assert_array_equal(restored.relative_reference, estimator.relative_reference)


def test_models_fitted_from_one_calibration_share_its_tracker(tmp_path: Path) -> None:
    """`Calibrator.fit(fs, config)` + `Estimator.estimate()` (bench_drift's comparison) give
    what a calibration of its own with that configuration gives: the models that share the
    tracker estimate between its `observe` and its `settle` (the drift control)."""
    clip = open_clip(moving_clip(tmp_path, "share", n=90))
    frames = list(clip.frames())
    relative = dataclasses.replace(CONFIG, relative_features=True, lam=100.0)
    shared = Calibrator(ABSOLUTE)
    alone = Calibrator(relative)
    for frame, t, angle in zip(frames[:60], clip.t_s, clip.angle_deg, strict=False):
        shared.add(frame, float(t), float(angle))
        alone.add(frame, float(t), float(angle))
    absolute_model = shared.fit(63.0)
    relative_model = shared.fit(63.0, relative)
    reference = alone.fit(63.0)
    assert relative_model.tracker is absolute_model.tracker
    assert relative_model.relative_features and not absolute_model.relative_features
    for frame, t in zip(frames[60:], clip.t_s[60:], strict=True):
        absolute_model.observe(frame, float(t))
        expected = reference.step(frame, float(t)).angle_deg
        assert relative_model.estimate().angle_deg == expected
        absolute_model.settle()
