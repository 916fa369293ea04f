"""Cycle trimming, splits, and both protocols end to end on synthetic clips."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from firmware_py.estimation.estimator import EstimatorConfig
from firmware_py.estimation.protocols import (
    split_train_validation,
    stream,
    trim_cycles,
    within_trial,
)
from firmware_py.estimation.tracking import TrackerConfig
from hal.errors import InputError
from hal.video import open_clip

from .synthetic import moving_clip


def test_trim_drops_first_two_and_last_cycle() -> None:
    t = 10.0 + np.arange(0, 18 * 4.0, 1 / 63)  # 18 cycles of 4 s, not starting at 0
    keep = trim_cycles(t, 4.0)
    kept = t[keep] - 10.0
    assert kept.min() >= 8.0 - 1e-9 and kept.max() < 68.0
    assert abs(keep.sum() - 15 * 4 * 63) <= 1


def test_trim_without_period_keeps_everything() -> None:
    assert trim_cycles(np.arange(10.0), None).all()


def test_trim_of_a_too_short_trial_is_an_error() -> None:
    with pytest.raises(InputError, match="no frames left"):
        trim_cycles(np.arange(0, 8, 0.1), 4.0)


def test_split_is_first_four_fifths_then_the_rest() -> None:
    train, validation = split_train_validation(100)
    assert (train.start, train.stop, validation.start, validation.stop) == (0, 80, 80, 100)
    with pytest.raises(InputError):
        split_train_validation(2)


CONFIG = EstimatorConfig(tracker=TrackerConfig(max_corners=200, min_points=20))


def test_stream_protocol_estimates_later_clips(tmp_path: Path) -> None:
    # Three clips of one continuous stream; the texture position encodes the angle.
    # The first covers a whole movement cycle (0.5 Hz), so tests stay within its range.
    lengths = [130, 60, 60]
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]) / 63
    paths = [
        moving_clip(tmp_path, f"s{i}", n=n, seed=0, t0_s=t0)
        for i, (n, t0) in enumerate(zip(lengths, starts, strict=True))
    ]
    clips = [open_clip(p) for p in paths]
    result, estimator = stream(clips, 1, CONFIG)
    assert [c.role for c in result.clips] == ["calibration", "test", "test"]
    assert result.rmse_deg < 1.0  # 30 deg amplitude
    assert result.r2 > 0.99
    assert result.points_kept <= result.points_found
    assert estimator.tracker.learning is False


def test_stream_needs_fewer_calibration_clips_than_clips(tmp_path: Path) -> None:
    clips = [open_clip(moving_clip(tmp_path, "one", n=10))]
    with pytest.raises(InputError, match="calibrate"):
        stream(clips, 1, CONFIG)


def test_within_trial_reports_each_trial(tmp_path: Path) -> None:
    clips = [open_clip(moving_clip(tmp_path, f"w{i}", n=200, seed=i)) for i in range(2)]
    result = within_trial(clips, CONFIG, period_s=None)
    assert [c.role for c in result.clips] == ["validation", "validation"]
    assert all(c.n_frames == 200 for c in result.clips)
    assert len(result.clips[0].measured_deg) == 40  # the last 1/5 of 200 frames
    assert result.rmse_deg < 1.5


def test_within_trial_fits_on_the_configured_scale(tmp_path: Path) -> None:
    """At one lambda, the common scale and the per-feature one are different fits (the
    within-trial fit used to z-score each feature by its own whatever the config said)."""
    clip = open_clip(moving_clip(tmp_path, "s0", n=200, seed=0))
    estimates = {}
    for common in (True, False):
        config = dataclasses.replace(CONFIG, lam=300.0, common_scale=common)
        result = within_trial([clip], config, period_s=None)
        assert result.lam == 300.0
        estimates[common] = result.clips[0].estimated_deg
    assert np.max(np.abs(estimates[True] - estimates[False])) > 1e-3


def test_within_trial_auto_chooses_lambda_as_the_calibration_does(tmp_path: Path) -> None:
    """ "auto" inside each trial is the calibration's h-block CV (lambda_choice.py), not
    leave-one-frame-out; a training span too short for its blocks gets the scale's default,
    and the result says which happened. The CV ticks the progress callback (to cancel)."""
    clip = open_clip(moving_clip(tmp_path, "a0", n=200, seed=0))  # 160 training frames
    short_blocks = dataclasses.replace(CONFIG, lam="auto", cv_block_s=0.3, cv_gap_s=0.3)
    ticks: list[int] = []
    chosen = within_trial([clip], short_blocks, period_s=None, progress=ticks.append)
    assert str(chosen.extra["lambda_choice"]).startswith("h-block cross-validation (0.3 s")
    assert 0 in ticks
    default = within_trial([clip], dataclasses.replace(CONFIG, lam="auto"), period_s=None)
    assert str(default.extra["lambda_choice"]).startswith("the scale's default")
    assert default.lam == CONFIG.default_lambda
    fixed = within_trial([clip], dataclasses.replace(CONFIG, lam=30.0), period_s=None)
    assert fixed.extra["lambda_choice"] == "fixed" and fixed.lam == 30.0


def test_slip_compensator_removes_a_slow_translation_and_keeps_fast_motion() -> None:
    from firmware_py.estimation.estimator import SlipCompensator

    rng = np.random.default_rng(0)
    base = rng.uniform(0, 200, (50, 2))
    fs, tau_s = 63.0, 20.0
    slip = SlipCompensator(base.mean(axis=0), tau_s * fs)
    t = np.arange(0, 180, 1 / fs)
    errors = []
    for tk in t:
        motion = 3.0 * np.sin(2 * np.pi * 0.25 * tk)  # the movement: fast, about the centre
        drift = 0.05 * tk  # the slip: 3 px a minute
        corrected = slip.correct(base + motion + drift)
        errors.append(float(np.abs(corrected - (base + motion)).max()))
    # A first-order low-pass lags a ramp by slope * tau = 1 px; without it the error is 9 px.
    assert errors[-1] < 0.05 * tau_s * 1.2
    assert errors[-1] < 0.15 * (0.05 * t[-1])


@pytest.mark.parametrize("common_scale", [False, True])
@pytest.mark.parametrize("relative", [False, True])
def test_lost_points_give_the_estimate_of_the_model_refit_without_them(
    tmp_path: Path, relative: bool, common_scale: bool
) -> None:
    """Issue 4: the exact ridge downdate, checked against a real refit on the calibration data.

    With relative features the refit is on the calibration's relative features of the points
    that are left, and the live frame's common translation comes from the healthy points. On
    the common scale the refit keeps the calibration's scale s (the model's penalty is
    lam * s^2 * |w_raw|^2): it is solved directly, in raw units, with that s."""
    from firmware_py.estimation.estimator import Calibrator, point_features, relative_points
    from firmware_py.estimation.ridge import fit_ridge

    # Without the field cleaning, so that the refit below is on the raw point features.
    config = dataclasses.replace(
        CONFIG, relative_features=relative, field=None, common_scale=common_scale
    )
    clip = open_clip(moving_clip(tmp_path, "cal", n=130))
    calibrator = Calibrator(config)
    for frame, t, angle in zip(clip.frames(), clip.t_s, clip.angle_deg, strict=True):
        calibrator.add(frame, float(t), float(angle))
    estimator = calibrator.fit(63.0)
    kept = estimator.kept
    frames = list(clip.frames())

    # Lose five of the kept points: LK can no longer follow them.
    lost_points = np.flatnonzero(kept)[[1, 4, 9, 16, 25]]
    estimate = estimator.step(frames[5]).angle_deg
    assert estimator.tracker.healthy[lost_points].all()
    estimator.tracker.healthy[lost_points] = False
    # observe: the estimate from the tracked points, before this frame's registration moves
    # some of them (Estimator.step settles after the estimate).
    with_loss = estimator.observe(frames[6])
    assert with_loss.n_healthy == int(kept.sum()) - 5

    still = np.ones(len(estimator.tracker.points), dtype=bool)
    still[lost_points] = False
    survivors = np.repeat(still[kept], 2)
    features = np.stack([point_features(p, kept, relative)[survivors] for p in calibrator.points])
    angles = np.asarray(calibrator.angles)
    live = estimator.tracker.points[kept].astype(np.float64)
    if relative:
        assert estimator.relative_reference is not None
        live = relative_points(live, still[kept], estimator.relative_reference)
    x = live.ravel()[survivors]
    lam = config.ridge_lambda
    assert isinstance(lam, float)
    if common_scale:
        full = estimator.model
        (scale,) = set(full.feature_std[~full.constant])  # one scale for every varying feature
        centred = features - features.mean(axis=0)
        penalty = lam * scale**2 * np.eye(features.shape[1])
        w = np.linalg.solve(centred.T @ centred + penalty, centred.T @ (angles - angles.mean()))
        expected = float(angles.mean() + (x - features.mean(axis=0)) @ w)
    else:
        expected = float(fit_ridge(features, angles, lam).predict(x))
    assert with_loss.angle_deg == pytest.approx(expected, abs=1e-8)
    assert np.isfinite(estimate)


def test_the_default_lambda_follows_the_feature_scale() -> None:
    """lam None is the scale's own: 300 on the common scale, the paper's 10 per feature, also
    when the scale is changed by `dataclasses.replace`; a lambda given is kept."""
    from firmware_py.estimation.estimator import COMMON_SCALE_LAMBDA, PAPER_LAMBDA

    assert EstimatorConfig().ridge_lambda == COMMON_SCALE_LAMBDA == 300.0
    assert EstimatorConfig(common_scale=False).ridge_lambda == PAPER_LAMBDA == 10.0
    assert dataclasses.replace(CONFIG, common_scale=False).ridge_lambda == PAPER_LAMBDA
    assert EstimatorConfig(common_scale=False, lam=30.0).ridge_lambda == 30.0
    assert EstimatorConfig.for_session(100, default_lam="auto").ridge_lambda == "auto"
    assert EstimatorConfig.for_session(100, common_scale=False).ridge_lambda == PAPER_LAMBDA
