"""The whole wizard under Pilot on simulated devices, from the devices screen to a saved model
that streams, then `sonojoint run --model <saved>` streaming with it.

Simulated devices at `SPEED` (1.5) times real time, 128 px images, 2 trials of 5 cycles (2 kept
per trial after the drops: with 1, the model passed its thresholds only some of the time), 150
points: the recording is about 29 s of wall time (at 2x, one full-suite run lost 3-4 % of the
frames to the in-process UI and device threads, and its model was refused at 8 deg), training
10-20 s on a loaded 2-core machine (every frame is tracked twice), so this test is marked slow.
A single trial of 6 cycles (the within-trial split) took 20 s instead, but its 2.4 s validation
made the model fail the RMSE threshold in 2 runs of 5: not a test that can be trusted. Waits
poll the app's state with a generous deadline (a safety net against a hang, never a speed
assertion).
"""

from __future__ import annotations

import json
import os
import re
import time
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np
import pytest
from textual import events
from textual.pilot import Pilot

from firmware_py.calibration.model_store import ModelStore
from firmware_py.calibration.session_file import open_session
from firmware_py.calibration.training import TrainingThresholds
from hal import can_wire as wire
from hal.can_wire import State
from sonojoint import cli
from tui.app import CalibrationApp
from tui.screens.golive import GoLiveScreen
from tui.screens.placement import PlacementScreen
from tui.screens.record import RecordScreen
from tui.state import WizardOptions

from .snapshot import screen_text

pytestmark = pytest.mark.asyncio

# At 2x the simulated bridge delivered every frame here (load 3-12). At 3x it lost 5-12 % (its
# ring, then 16 frames, overflowed when the probe thread waits for the GIL behind the UI and
# the other device threads), and the model then failed its RMSE threshold about one run in eight;
# at 4x 30 %; at 10x most.
SPEED = float(os.environ.get("TUI_SPEED", "1.5"))
# Seed 4's plan: trial 1's kept cycles reach 40 and 60 deg, trial 2's range (20-60): the
# model is validated inside what it was calibrated on (seed 0's trial 1 keeps 40 and 20 only,
# and its model failed the RMSE threshold on trial 2's 60 deg cycles about one run in three).
SEED = 4
DEADLINE_S = 300.0  # a safety net against a hang: training alone took 90 s under load 12
T0 = [time.monotonic()]


async def press(pilot: Pilot[int], key: str) -> None:
    """A key as the terminal driver delivers it. Not `Pilot.press`: that waits for the process
    to go idle (up to 1 s, twice a key), and the simulated devices keep this process busy."""
    char = {"space": " ", "enter": "\r"}.get(key, key if len(key) == 1 else None)
    pilot.app.post_message(events.Key(key, char))
    await pilot.pause(0.1)  # let a screen switch land (a plain pause() waits for idle too)


async def wait_for(pilot: Pilot[int], condition: Callable[[], bool], what: str) -> None:
    start = time.monotonic()
    while not condition():
        if time.monotonic() > start + DEADLINE_S:
            raise AssertionError(f"gave up waiting for {what}")
        await pilot.pause(0.05)
    print(f"{what}: waited {time.monotonic() - start:.1f} s, at {time.monotonic() - T0[0]:.1f} s")


def heartbeat_states(bus: can.BusABC, node: int = 1) -> list[State]:
    """The states of node `node`'s heartbeats queued on `bus`, in order."""
    heartbeat = wire.database(node).get_message_by_name(wire.HEARTBEAT)
    states = []
    while (msg := bus.recv(timeout=0.0)) is not None:
        if msg.arbitration_id == heartbeat.frame_id:
            states.append(State(heartbeat.decode(msg.data, decode_choices=False)["State"]))
    return states


def options(store: Path) -> WizardOptions:
    return WizardOptions(
        sim=True, speed=SPEED, participant="T01", store=store, trials=2, cycles=5,
        rest_s=1.0, countdown_s=1.0, sim_height_px=128, max_points=150, seed=SEED,
        can="virtual:tui-wizard-test",
        # This test is about the flow, not the model's accuracy: 2 trials of 5 cycles on a
        # shared machine validate at 1.6-3.5 deg, and once at 6.2 deg, past the default 5 deg
        # refusal. The refusal itself is tested in test_train_screen.py; `run` checks the accuracy.
        thresholds=TrainingThresholds(max_rmse_deg=10.0),
    )  # fmt: skip


@pytest.mark.slow
async def test_whole_wizard_to_a_saved_model_that_streams(tmp_path: Path) -> None:
    T0[0] = time.monotonic()
    app = CalibrationApp(options(tmp_path))
    # The exoskeleton's side of the bus: what the node's heartbeat says, step by step.
    exo_side = can.Bus(interface="virtual", channel="tui-wizard-test")
    async with app.run_test(size=(80, 24)) as pilot:
        # 1. Devices: the simulated devices, said so on screen, streaming (counters move), and
        # the node on the bus saying CALIBRATING.
        await wait_for(pilot, lambda: app.state.rig is not None, "the devices")

        def probe_frames() -> int:
            rig = app.state.rig
            assert rig is not None
            return rig.probe.health.samples

        await wait_for(pilot, lambda: probe_frames() > 5, "probe frames")
        await wait_for(pilot, lambda: "CAN: heartbeat CALIBRATING" in screen_text(app),
                       "the calibration heartbeat")  # fmt: skip
        text = screen_text(app)
        assert "Simulated devices (--sim)" in text and "LF11-5H60-A3" in text
        await press(pilot, "enter")

        # 2. Placement: the live preview and a healthy point count on the live frame.
        screen = app.screen
        assert isinstance(screen, PlacementScreen)
        await wait_for(pilot, lambda: screen.quality is not None, "a placement assessment")
        assert screen.quality is not None and screen.quality.points >= 50
        assert "\u2580" in screen_text(app)  # the half-block B-mode image is drawn
        await press(pilot, "enter")

        # 3. Zero: refused before z, then zeroed from the live samples.
        await press(pilot, "enter")
        assert app.step_index == 2 and app.state.calibration is None
        await wait_for(pilot, lambda: len(app.feed.recent_angles(600)) >= 500, "samples")
        await press(pilot, "z")
        assert app.state.calibration is not None
        await press(pilot, "enter")

        # 4. Record both trials (the simulated wrist follows the target shown).
        record = app.screen
        assert isinstance(record, RecordScreen)
        await press(pilot, "space")
        await wait_for(pilot, lambda: record.protocol is not None
                       and record.protocol.phase == "recording", "recording")  # fmt: skip
        await wait_for(pilot, lambda: record.protocol is not None
                       and record.protocol.trial_time_s > 6.0 and len(record.trace) > 20,
                       "a plot with measured angles")  # fmt: skip
        text = screen_text(app)
        assert "recording" in text and "cycle 2/5" in text
        shot = os.environ.get("SONOJOINT_RECORD_SCREENSHOT")  # docs/img/record_screen.svg
        if shot:
            Path(shot).write_text(app.export_screenshot(title="sonojoint calibrate: record"))
        await wait_for(pilot, lambda: record.protocol is not None
                       and record.protocol.phase == "done", "the end of the session")  # fmt: skip
        await wait_for(pilot, lambda: app.state.session_path is not None, "the session file")
        assert app.state.rig is not None
        print(f"probe frames dropped while recording: {app.state.rig.probe.health.drops}; "
              f"recorder {app.feed.counters() if app.feed is not None else None}")  # fmt: skip
        await press(pilot, "enter")

        # 5. Train: accepted, the table shows both trials.
        await wait_for(pilot, lambda: app.state.report is not None, "training")
        report = app.state.report
        print(f"trained: {report.rows}; stream {report.validation_rmse_deg:.2f} deg")
        assert report.refusal is None, report.refusal
        assert [r.name for r in report.rows] == ["trial1", "trial2"]
        assert "Model accepted" in screen_text(app)
        await press(pilot, "s")

        # 6. Saved to the store, loaded back, streaming RUNNING to the simulated exoskeleton.
        live = app.screen
        assert isinstance(live, GoLiveScreen)
        await wait_for(pilot, lambda: live.runtime is not None and live.runtime.loop is not None
                       and live.runtime.loop.stats.frames > 100, "streaming")  # fmt: skip
        runtime = live.runtime
        assert runtime is not None and runtime.error is None
        await wait_for(pilot, lambda: runtime.latest is not None
                       and runtime.latest.state is State.RUNNING, "RUNNING")  # fmt: skip
        await pilot.pause(0.5)
        text = screen_text(app)
        assert "RUNNING" in text and "angle frames" in text
        assert re.search(r"quality: [01]\.\d\d", text)  # the model saved here has its reference
        assert runtime.exo.node.stats.accepted > 0
        await press(pilot, "s")
        await wait_for(pilot, runtime.done.is_set, "the loop to stop")
        summary = runtime.summary()
        assert summary["final_state"] == "STOPPED"
        assert summary["exoskeleton"]["e2e_failures"] == 0
        assert summary["exoskeleton"]["accepted_not_valid"] == 0
        # No accuracy bound here: at 2x real time the loop cannot take every frame (the
        # bridge drops what is not read in time, the tracker then bridges gaps), so the live
        # error says little; the saved model's accuracy is checked through `sonojoint run`.
        errors = np.asarray(runtime.exo.errors_deg)
        rmse = float(np.sqrt(np.mean(errors**2)))
        drops = app.state.rig.probe.health.drops
        print(f"live RMSE vs the simulated truth {rmse:.2f} deg over {len(errors)} frames; "
              f"probe frames dropped so far: {drops}")  # fmt: skip
        assert len(errors) > 50
        await press(pilot, "q")

    # The bus heard CALIBRATING from the devices screen on, READY when the wizard went live,
    # then the loop's own states (it boots again: READY, RUNNING, ..., STOPPED).
    states = heartbeat_states(exo_side)
    exo_side.shutdown()
    first_running = states.index(State.RUNNING)
    assert states[0] is State.CALIBRATING and State.CALIBRATING not in states[first_running:]
    assert State.READY in states[:first_running] and states[-1] is State.STOPPED

    print(f"app closed at {time.monotonic() - T0[0]:.1f} s")
    # What the wizard left behind: a complete session, one model in the store.
    session = open_session(app.state.session_path)
    assert session.complete and [t.status for t in session.trials] == ["complete", "complete"]
    assert session.metadata["participant_id"] == "T01"
    entries = ModelStore(tmp_path).list()
    assert [e.id for e in entries] == [app.state.model_ref]
    assert entries[0].participant_id == "T01"

    # `sonojoint run --model <saved>` streams with it.
    out = tmp_path / "run.json"
    sim = ["--source", "sim", "--sim-cycles", "5", "--sim-seed", str(SEED)]
    code = cli.main(["run", "--model", str(entries[0].path), *sim, "--seconds", "3",
                     "--json", str(out)])  # fmt: skip
    assert code == 0
    print(f"run done at {time.monotonic() - T0[0]:.1f} s")
    run = json.loads(out.read_text())
    assert run["frames"] > 100 and run["final_state"] == "STOPPED"
    exo = run["exoskeleton"]
    assert exo["accepted"] > 100 and exo["e2e_failures"] == 0 and exo["accepted_not_valid"] == 0
    assert exo["rmse_deg"] < 6.0
