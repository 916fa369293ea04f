"""Start-up registration: false matches are dropped, and a few of them do not refuse a start."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from firmware_py.estimation.estimator import Calibrator, Estimator, EstimatorConfig
from firmware_py.estimation.model_file import SavedModel, load_model, save_model
from firmware_py.estimation.tracking import TrackerConfig
from firmware_py.runtime.registration import RegistrationError, register
from hal.video import open_clip

from ..synthetic import moving_clip

CONFIG = EstimatorConfig(tracker=TrackerConfig(max_corners=200, min_points=20))


def _restored(tmp_path: Path) -> tuple[Estimator, list[np.ndarray]]:
    """A model calibrated on a clip, saved and loaded as the firmware does."""
    clip = open_clip(moving_clip(tmp_path, "reg", n=90))
    frames = list(clip.frames())
    calibrator = Calibrator(CONFIG)
    for frame, t, angle in zip(frames, clip.t_s, clip.angle_deg, strict=True):
        calibrator.add(frame, float(t), float(angle))
    path = tmp_path / "m.npz"
    save_model(path, SavedModel.from_estimator(calibrator.fit(63.0), {}))
    return load_model(path).to_estimator(), frames


def test_points_found_inconsistently_are_marked_lost(tmp_path: Path) -> None:
    estimator, frames = _restored(tmp_path)
    live = frames[40].copy()
    # A strip of the image no longer shows that tissue (a bubble in the gel, say).
    rng = np.random.default_rng(3)
    live[:, :40] = rng.integers(0, 255, (live.shape[0], 40), dtype=np.uint8)
    result = register(estimator, live)
    kept = estimator.kept
    healthy = estimator.tracker.healthy & kept
    x = estimator.tracker.keyframes.points[result.keyframe][:, 0]
    # The view moves up to 6 px, LK's window reaches 10 px: x < 20 is noise, x > 60 intact.
    in_strip, intact = kept & (x < 20), kept & (x > 60)
    assert in_strip.sum() >= 5
    assert result.n_found == int(healthy.sum())  # exactly the consistent points stay healthy
    assert healthy[in_strip].mean() < 0.5  # a few false matches are consistent by chance
    assert healthy[intact].mean() >= 0.9
    assert result.fb_error_px < 0.5  # the median: the intact part registers well


def test_a_blank_image_is_refused(tmp_path: Path) -> None:
    estimator, frames = _restored(tmp_path)
    with pytest.raises(RegistrationError, match="registration too poor"):
        register(estimator, np.full_like(frames[0], 128))
