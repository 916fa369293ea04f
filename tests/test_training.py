"""Training from recorded trials: both protocols, the saved model, and each kind of refusal."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from firmware_py.calibration.training import (
    ModelRefused,
    TrainingReport,
    TrainingThresholds,
    on_one_clock,
    train,
)
from firmware_py.estimation.estimator import EstimatorConfig
from firmware_py.estimation.ridge import default_lambda_grid
from firmware_py.estimation.tracking import TrackerConfig
from hal.errors import InputError
from sonojoint.simulation import simulated_session

from .synthetic_trials import PERIOD_S, trial

# Fewer points, a smaller LK window and pyramid than the defaults: the texture moves under a
# pixel a frame, and the tests stay quick.
CONFIG = EstimatorConfig(
    tracker=TrackerConfig(max_corners=100, min_points=20, win_size_px=13, max_level=1)
)


def _train(recordings: list, **kwargs: object) -> TrainingReport:  # type: ignore[type-arg]
    return train(recordings, config=CONFIG, period_s=PERIOD_S, **kwargs)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def good() -> TrainingReport:
    return _train([trial(0), trial(1), trial(2)])


def test_calibrates_on_all_but_the_last_trial_and_validates_on_it(good: TrainingReport) -> None:
    # The paper's table: one within-trial row per trial.
    assert [row.name for row in good.rows] == ["trial1", "trial2", "trial3"]
    assert all(row.frames == 315 and row.rmse_deg < 2.0 and row.r2 > 0.9 for row in good.rows)
    # The model: stream protocol, calibrated on trials 1-2, trial 3 estimated causally.
    assert good.n_calibrate == 2 and good.trained_on == ["trial1", "trial2"]
    assert [(c.name, c.role) for c in good.stream.clips] == [
        ("trial1+trial2", "calibration"),
        ("trial3", "test"),
    ]
    assert good.validation_rmse_deg < 2.0 and good.validation_r2 > 0.98
    assert good.refusal is None and good.accepted
    assert good.accept() is good.model
    assert good.points_kept == int(good.model.kept.sum()) >= 50
    # Lambda chosen by cross-validation, from the default grid (10 would be the fixed default).
    assert good.model.ridge.lam in default_lambda_grid()
    assert good.summary()["lambda"] == good.model.ridge.lam == good.stream.lam
    # The paper's table is fitted at the model's lambda (one cross-validation, the model's).
    assert good.within_trial is not None and good.within_trial.lam == good.model.ridge.lam


def test_training_results_travel_with_the_model_as_json(good: TrainingReport) -> None:
    stored = json.loads(json.dumps(good.model.metadata))
    training = stored["training"]
    assert training["n_calibrate"] == 2
    assert [t["name"] for t in training["within_trial"]["trials"]] == ["trial1", "trial2", "trial3"]
    assert training["stream"]["rmse_deg"] == pytest.approx(good.validation_rmse_deg)
    assert training["points_kept"] == good.points_kept and training["refusal"] is None


def test_trials_on_their_own_clocks_become_one_stream_with_a_pause() -> None:
    trials = on_one_clock([trial(0), trial(1)])
    first, second = trials[0].t_s, trials[1].t_s
    assert second[0] - first[-1] == pytest.approx(1.0)  # longer than the tracker's 0.1 s gap
    assert np.all(np.diff(second) > 0) and trials[1].n_frames == 315


def test_n_calibrate_chooses_the_calibration_trials() -> None:
    report = _train([trial(i, n_cycles=4) for i in range(3)], n_calibrate=1)
    assert [c.role for c in report.stream.clips] == ["calibration", "test", "test"]
    assert report.trained_on == ["trial1"]
    with pytest.raises(InputError, match="1 <= N < the number of trials"):
        _train([trial(0), trial(1)], n_calibrate=2)
    with pytest.raises(InputError, match="1 <= N < the number of trials"):
        _train([trial(0), trial(1)], n_calibrate=0)


def test_one_trial_uses_the_within_trial_split() -> None:
    report = _train([trial(0)])
    assert report.n_calibrate == 0
    calibration, validation = report.stream.clips
    # 5 cycles of 63 frames, 2 + 1 dropped: 126 kept, 4/5 calibrate, the last 1/5 validates.
    assert (calibration.n_frames, validation.n_frames) == (101, 25)
    assert validation.role == "test" and validation.name == "trial1 (last 1/5)"
    assert report.refusal is None
    with pytest.raises(InputError, match="one trial"):
        _train([trial(0)], n_calibrate=1)


def test_too_few_points_is_refused() -> None:
    report = _train([trial(0)], thresholds=TrainingThresholds(min_points=10_000))
    assert report.refusal is not None and "points were tracked" in report.refusal
    assert "RMSE" not in report.refusal and "R^2" not in report.refusal
    with pytest.raises(ModelRefused, match=r"model refused: only \d+ points"):
        report.accept()


def test_a_large_validation_error_is_refused() -> None:
    # The goniometer shifted by 8 deg in the last trial: the shape still fits (R^2 > 0.8).
    report = _train([trial(0), trial(1, angle_offset_deg=8.0)])
    assert report.validation_rmse_deg > 5.0 and report.validation_r2 > 0.8
    assert report.refusal is not None
    assert "validation RMSE" in report.refusal and "R^2" not in report.refusal
    with pytest.raises(ModelRefused, match="above the 5 deg threshold"):
        report.accept()


def test_a_poor_validation_fit_is_refused() -> None:
    # Small movements buried in goniometer noise: small RMSE, but most variance unexplained.
    trials = [trial(0), trial(1, image_scale=0.05, angle_noise_deg=2.5)]
    report = _train(trials)
    assert report.validation_rmse_deg < 5.0 and report.validation_r2 < 0.8
    assert report.refusal is not None and "validation R^2" in report.refusal
    assert "RMSE" not in report.refusal


def test_a_stuck_goniometer_is_refused_and_named() -> None:
    report = _train([trial(0), trial(1, stuck_goniometer=True)])
    # The within-trial protocol cannot fit trial 2; trial 1's row is still there.
    assert report.rows[0].error is None and report.rows[0].rmse_deg < 2.0
    assert report.rows[1].error is not None and np.isnan(report.rows[1].rmse_deg)
    assert report.refusal is not None
    assert "trial2: the angle does not vary" in report.refusal
    assert "R^2 is undefined" in report.refusal
    assert np.isnan(report.summary()["stream"]["r2"])
    assert report.model.metadata["training"]["stream"]["r2"] is None  # strict JSON in the file


def test_thresholds_must_make_sense() -> None:
    with pytest.raises(InputError, match="thresholds"):
        TrainingThresholds(min_points=0)
    with pytest.raises(InputError, match="thresholds"):
        TrainingThresholds(max_rmse_deg=-1)


def test_no_trials_is_an_error() -> None:
    with pytest.raises(InputError, match="no trials"):
        train([])


def test_a_simulated_trial_trains_a_usable_model() -> None:
    """The simulated participant and phantom (speckle, probe slip): one short trial."""
    session = simulated_session(1, seed=0, n_cycles=4, size_px=128)
    tracker = dataclasses.replace(CONFIG.tracker, max_corners=150)
    report = train(session, config=dataclasses.replace(CONFIG, tracker=tracker), period_s=4.0)
    assert report.n_calibrate == 0 and len(report.rows) == 1
    assert report.validation_rmse_deg < 5.0, report.summary()
    assert report.refusal is None
