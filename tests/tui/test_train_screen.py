"""The train screen on a recorded session: a refused model shows why, and cannot be saved.

The session is written through the real `SessionWriter` from small synthetic trials
(tests/synthetic_trials.py, 128 px, 5 one-second cycles) whose last trial's goniometer is 8 deg
off: the model fits its shape but misses its level, and training refuses it on RMSE. Training
runs in the screen's worker thread, as in the wizard.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from textual.pilot import Pilot

from firmware_py.calibration.guided import GuidedPlan
from firmware_py.calibration.session_file import SessionWriter
from firmware_py.estimation.tracking import TrackerConfig
from tui.app import CalibrationApp
from tui.screens.train import TrainScreen
from tui.state import WizardOptions, WizardState

from ..synthetic_trials import trial, write_session
from .snapshot import screen_text

pytestmark = pytest.mark.asyncio


async def _trained(app: CalibrationApp, pilot: Pilot[int]) -> None:
    """Wait (at most 60 s) for the screen's training thread to report, then for the redraw."""
    deadline = time.monotonic() + 60
    while app.state.report is None:
        assert time.monotonic() < deadline, "training did not finish"
        await pilot.pause(0.1)
    await pilot.pause(0.2)


async def test_a_refused_model_shows_its_reason_and_is_not_saved(tmp_path: Path) -> None:
    session = write_session(tmp_path / "session", [trial(0), trial(1, angle_offset_deg=8.0)])
    state = WizardState(session_path=session)
    options = WizardOptions(sim=True, store=tmp_path / "store", max_points=150)
    app = CalibrationApp(options, state, start_at=4)
    async with app.run_test(size=(80, 24)) as pilot:
        await _trained(app, pilot)
        text = screen_text(app)
        assert "Model refused" in text and "validation RMSE" in text
        # "auto" on a 5 s calibration: the default lambda, and why.
        assert "lambda 300 (the scale's default" in " ".join(text.split())
        assert "trial1" in text and "trial2" in text and "mean +/- sd" in text
        braille = [c for c in text if 0x2801 <= ord(c) <= 0x28FF]
        assert len(braille) > 50  # the estimated-vs-measured plot is drawn
        await pilot.press("s")
        assert isinstance(app.screen, TrainScreen)  # refused: no going live
        assert not (tmp_path / "store" / "models").exists()


async def test_the_trials_not_trained_on_are_named_with_why(tmp_path: Path) -> None:
    """Trial 2 lost 0.6 s of goniometer samples (lossy): the model is trained on trial 1
    alone, and the verdict says which trial it left out and what that one lost."""
    session = write_session(
        tmp_path / "session", [trial(0), trial(1)], goniometer_holes={1: (2.0, 2.6)}
    )
    options = WizardOptions(sim=True, store=tmp_path / "store", max_points=150)
    app = CalibrationApp(options, WizardState(session_path=session), start_at=4)
    async with app.run_test(size=(120, 30)) as pilot:
        await _trained(app, pilot)
        text = " ".join(screen_text(app).split())
    assert [r.name for r in app.state.report.rows] == ["trial1"]
    assert "Not trained on: session/trial2 (LOSSY" in text, text
    assert "no goniometer samples for 0.60 s" in text


async def test_a_session_without_a_complete_trial_is_said_so_on_screen(tmp_path: Path) -> None:
    root = tmp_path / "session"
    with SessionWriter(root, {"participant_id": "p01"}) as writer:
        writer.begin_trial(0, GuidedPlan(n_trials=1, n_cycles=4).trial(0))
        writer.end_trial("aborted")
    app = CalibrationApp(WizardOptions(sim=True), WizardState(session_path=root), start_at=4)
    async with app.run_test(size=(80, 24)) as pilot:
        deadline = time.monotonic() + 30
        while "Training failed" not in screen_text(app):
            assert time.monotonic() < deadline, screen_text(app)
            await pilot.pause(0.1)
        text = " ".join(screen_text(app).split())
        assert "no trial to train on" in text and "trial1 (aborted" in text  # each, and why
        assert app.is_running  # a failed worker is shown, it does not end the app


async def test_the_wizard_trains_on_the_common_scale_at_the_lambda_asked(tmp_path: Path) -> None:
    session = write_session(tmp_path / "session", [trial(0), trial(1)])
    options = WizardOptions(sim=True, store=tmp_path / "store", max_points=150, lam=300.0)
    app = CalibrationApp(options, WizardState(session_path=session), start_at=4)
    async with app.run_test(size=(100, 24)) as pilot:
        await _trained(app, pilot)
    model = app.state.report.model
    assert model.tracker == TrackerConfig(max_corners=150)
    assert model.ridge.lam == 300.0  # `calibrate --lam 300`, not cross-validated
    varying = model.ridge.feature_std[~model.ridge.constant]
    assert np.ptp(varying) == 0.0  # one common scale


async def test_the_status_line_says_when_the_bar_waits_for_cross_validation(
    tmp_path: Path,
) -> None:
    """The fit calls back with no frames while it chooses lambda: the bar stands still then,
    so the line above it says why; a tick queued after training ended changes nothing."""
    options = WizardOptions(sim=True, live=False)
    app = CalibrationApp(options, WizardState(session_path=tmp_path / "none"), start_at=4)
    async with app.run_test(size=(80, 24)) as pilot:
        screen = app.screen
        assert isinstance(screen, TrainScreen)
        screen._training = True  # as on_mount sets it when it starts the training thread
        screen.frames_total = 400
        screen._on_frames(100)
        screen._progress()
        await pilot.pause()
        assert "Training: tracking..." in screen_text(app)
        screen._on_frames(0)  # the cross-validation's tick
        screen._progress()
        await pilot.pause()
        assert "Training: choosing lambda by cross-validation..." in screen_text(app)
        screen._on_frames(100)  # the test frames after the fit
        screen._training = False
        screen._progress()
        await pilot.pause()
        assert "tracking" not in screen_text(app)  # ended: the timer's late tick is ignored
