"""The record screen's redo and abort keys on the simulated devices, read back from the file.

Simulated devices at 3x real time, 128 px, 1 s countdowns: a trial is started, redone with r
while recording, started again and aborted with a. The session on disk then says exactly that:
not complete, the first take "redone", the second "aborted", both with frames and samples.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from textual import events
from textual.pilot import Pilot

from firmware_py.calibration.session_file import open_session
from tui.app import CalibrationApp
from tui.screens.record import RecordScreen
from tui.state import WizardOptions

from .snapshot import screen_text

pytestmark = pytest.mark.asyncio


async def until(pilot: Pilot[int], condition: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + 60
    while not condition():
        assert time.monotonic() < deadline, f"gave up waiting for {what}"
        await pilot.pause(0.05)


async def key(pilot: Pilot[int], name: str) -> None:
    """As the driver delivers it (Pilot.press waits for an idle process: not with devices)."""
    pilot.app.post_message(events.Key(name, " " if name == "space" else name))
    await pilot.pause(0.1)


async def test_redo_then_abort_are_recorded_as_such(tmp_path: Path) -> None:
    options = WizardOptions(sim=True, speed=3.0, store=tmp_path, trials=2, cycles=4,
                            countdown_s=1.0, rest_s=1.0, sim_height_px=128)  # fmt: skip
    app = CalibrationApp(options, start_at=3)
    async with app.run_test(size=(80, 24)) as pilot:
        app.state.rig = await asyncio.to_thread(app.open_rig)  # the devices screen's worker
        screen = app.screen
        assert isinstance(screen, RecordScreen)
        await key(pilot, "r")  # nothing started: nothing to redo, nothing happens
        assert screen.protocol is None
        await key(pilot, "space")
        p = screen.protocol
        assert p is not None
        await until(pilot, lambda: p.phase == "recording" and p.trial_time_s > 2.0, "trial 1")
        await key(pilot, "r")
        assert p.phase == "countdown" and p.redos == 1 and p.trial_index == 0
        await until(pilot, lambda: p.phase == "recording" and p.trial_time_s > 1.0, "the redo")
        await key(pilot, "a")
        assert p.phase == "aborted"
        await until(pilot, lambda: app.state.session_path is not None, "the session closed")
        await key(pilot, "r")  # the session is closed: no redo into nothing
        assert p.phase == "aborted" and p.redos == 1
        await key(pilot, "q")
    session = open_session(app.state.session_path)
    assert not session.complete
    assert [(t.name, t.status) for t in session.trials] == [
        ("trial1", "redone"),
        ("trial1-take2", "aborted"),
    ]
    for t in session.trials:
        assert t.n_frames > 30 and len(t.angles) > 500
    assert session.metadata["plan"]["n_cycles"] == 4
    assert session.metadata["clock_alignment"]["probe"]["blocks"] > 0


async def test_quitting_mid_trial_leaves_a_readable_incomplete_session(tmp_path: Path) -> None:
    options = WizardOptions(sim=True, speed=3.0, store=tmp_path, trials=1, cycles=4,
                            countdown_s=1.0, sim_height_px=128)  # fmt: skip
    app = CalibrationApp(options, start_at=3)
    async with app.run_test(size=(80, 24)) as pilot:
        app.state.rig = await asyncio.to_thread(app.open_rig)
        screen = app.screen
        assert isinstance(screen, RecordScreen)
        await key(pilot, "space")
        p = screen.protocol
        assert p is not None
        await until(pilot, lambda: p.phase == "recording" and p.trial_time_s > 3.0, "trial 1")
        await key(pilot, "q")
    (folder,) = (tmp_path / "sessions").glob("*/*")
    session = open_session(folder)
    assert not session.complete
    (only,) = session.trials
    assert only.status == "aborted" and only.n_frames > 100


async def test_a_lossy_trial_is_shown_with_its_cause_and_the_speed_to_use(tmp_path: Path) -> None:
    """20x real time with 256 px frames is more than the simulated bridge can render: the
    trial's account, shown when it closes, says it is lossy, why (SEQ gaps), and which --speed
    to use; the train step then names it as the trial it could not use."""
    options = WizardOptions(sim=True, speed=20.0, store=tmp_path, trials=1, cycles=4,
                            countdown_s=1.0, sim_height_px=256)  # fmt: skip
    app = CalibrationApp(options, start_at=3)
    async with app.run_test(size=(120, 40)) as pilot:
        app.state.rig = await asyncio.to_thread(app.open_rig)
        screen = app.screen
        assert isinstance(screen, RecordScreen)
        await key(pilot, "space")
        await until(pilot, lambda: app.state.session_path is not None, "the session closed")
        await until(pilot, lambda: bool(screen.accounts), "the trial's account")
        text = " ".join(screen_text(app).split())
        assert "trial1 is lossy" in text and "SEQ gaps" in text, text
        assert "could not keep up at --speed 20" in text and "use --speed" in text, text
        assert "check power" not in text  # nothing here was a silent device
        await key(pilot, "enter")
        # The verdict's Static grows to its text at the next layout: wait for it.
        await until(pilot, lambda: "(LOSSY" in screen_text(app), "the train step's verdict")
        text = " ".join(screen_text(app).split())
        assert "Training failed: no trial to train on" in text and "trial1 (LOSSY" in text
        await key(pilot, "q")
    assert app.state.session_path is not None
    (trial,) = open_session(app.state.session_path).trials
    assert trial.status == "complete" and trial.lossy
