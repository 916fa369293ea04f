"""The recorder on the simulated devices through the real drivers (pyusb bridge, pty serial).

Sped up 4 times, with small frames, so that a guided session of two short trials takes about
3 s of wall time. Nothing here asserts a wall-clock time: the checks are about what was
written, against the simulated participant's ground truth.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_py.calibration.guided import GuidedPlan, GuidedProtocol
from firmware_py.calibration.recorder import Recorder
from firmware_py.calibration.session_file import SessionWriter, TrialRecording, open_session
from hal.types import AngleSample, Frame
from sonojoint.sim_recording import SimRig, sim_rig

SPEED = 4.0
PLAN = GuidedPlan(
    n_trials=2, n_cycles=3, period_s=1.0, drop_first=1, drop_last=1, rest_s=1.0, countdown_s=0.5
)


@pytest.fixture
def rig() -> Iterator[SimRig]:
    with sim_rig(seed=1, speed=SPEED, height_px=48) as r:
        yield r


def truth_error_deg(rig: SimRig, trial: TrialRecording) -> float:
    """RMS of the recorded angle against the participant's true angle at the frame times."""
    doc = json.loads((trial.folder / "trial.json").read_text())
    start = rig.session.realtime_clock.host_to_true(doc["start_host_ns"] * 1e-9)
    error = trial.angle_deg - rig.session.true_angle_deg(start + trial.t_s)
    return float(np.sqrt(np.mean(error**2)))


def test_guided_session_with_a_redo_and_late_polling(rig: SimRig, tmp_path: Path) -> None:
    writer = SessionWriter(tmp_path / "s", {"participant_id": "sim1", "plan": PLAN.as_dict()})
    recorder = Recorder(rig.probe, rig.goniometer, writer, clock_ns=rig.clock_ns)
    protocol = GuidedProtocol(PLAN)
    protocol.add_listener(rig.session.on_protocol_event)
    protocol.add_listener(recorder.handle)
    redone = False
    with recorder:
        while protocol.update(recorder.now_s()) != "done":
            if not redone and protocol.phase == "recording" and protocol.trial_time_s > 0.5:
                protocol.redo()  # the first take of trial 1 is discarded 0.5 s in
                redone = True
            assert recorder.error is None
            # Polling 50 ms of wall time apart is 0.2 s of session time late: the recorder's
            # lookback must still start each trial at its scheduled instant.
            time.sleep(0.05)
        assert recorder.flush()
    writer.close()
    session = open_session(tmp_path / "s")
    assert session.complete
    assert [(t.name, t.status) for t in session.trials] == [
        ("trial1", "redone"), ("trial1-take2", "complete"), ("trial2", "complete"),
    ]  # fmt: skip
    for trial in session.complete_trials():
        # Every frame of the trial is there, or missing as a SEQ gap: a loaded machine cannot
        # always render 4 x 63 frames a second, and the bridge's ring buffer then overwrites
        # some (about a fifth at a load average of 10 on 2 cores). How many is the machine's
        # business; that none goes missing uncounted is the recorder's, and its account in
        # trial.json says so: expected (3 s at the 63 Hz it measured), received, SEQ gaps.
        probe = trial.delivery.probe if trial.delivery is not None else None
        assert probe is not None and probe.rate_source == "measured"
        assert probe.rate_hz == pytest.approx(63.0, rel=1e-3)
        assert probe.expected == round(PLAN.trial_duration_s * 63.0)
        rows = (trial.folder / "frames.csv").read_text().count("\n") - 1
        assert probe.received == rows
        assert probe.expected - 1 <= probe.received + probe.seq_gaps <= probe.expected + 1
        assert probe.seq_gaps < 0.5 * probe.expected
        # Read back, a frame outside the goniometer's span has no angle: at most the edges.
        assert probe.received - 2 <= trial.n_frames <= probe.received
        gonio = trial.delivery.goniometer if trial.delivery is not None else None
        assert gonio is not None and gonio.expected == 3000
        assert gonio.expected - 1 <= gonio.received + gonio.seq_gaps <= gonio.expected + 1
        assert trial.lossy == (probe.lossy() or gonio.lossy())
        assert trial.t_s[0] < 0.05 and trial.t_s[-1] > PLAN.trial_duration_s - 0.05
        # The simulated wrist followed the target this trial showed, and the goniometer
        # resampled to the frame times after clock alignment agrees with the truth.
        lagged = trial.target.target_deg(trial.t_s - rig.session.participant.config.lag_s)
        assert np.corrcoef(trial.angle_deg, lagged)[0, 1] > 0.95
        assert truth_error_deg(rig, trial) < 1.5
        assert next(trial.frames()).shape == (48, 72)
    alignment = session.metadata["clock_alignment"]
    assert alignment["probe"]["blocks"] > 10 and alignment["goniometer"]["blocks"] > 10
    # Both clocks run at the host's rate here: whatever the load, no drift from late reads.
    for device in ("probe", "goniometer"):
        assert abs(alignment[device]["drift_ppm"]) < 100
    summary = session.metadata["delivery"]
    assert [t["name"] for t in summary["trials"]] == ["trial1", "trial1-take2", "trial2"]
    assert summary["trials"][0]["status"] == "redone"
    assert session.metadata["geometry"]["height_px"] == 48
    c = recorder.counters()
    assert c.dropped == 0 and c.trials_written == 2  # the redone take is not counted
    assert c.frames_written >= sum(t.n_frames for t in session.trials)


def test_live_view_is_bounded_and_nothing_is_written_without_a_writer(rig: SimRig) -> None:
    recorder = Recorder(rig.probe, rig.goniometer, None, clock_ns=rig.clock_ns, angle_capacity=500)
    with recorder:
        deadline = time.monotonic() + 10.0
        while recorder.counters().angles < 2000 and time.monotonic() < deadline:
            time.sleep(0.02)
        frame = recorder.latest_frame()
        angles = recorder.recent_angles(10**6)
        samples = recorder.recent_angle_samples(50)
    c = recorder.counters()
    assert c.angles >= 2000 and c.frames > 0
    assert frame is not None and frame.pixels.shape == (48, 72)
    assert len(angles) == 500  # the ring never grows past its capacity
    assert samples.shape == (50, 2) and np.all(np.diff(samples[:, 0]) >= 0)
    assert c.frames_written == 0 and c.angles_written == 0
    assert not rig.probe.is_open  # the recorder opened the devices, so it closed them


def test_a_disk_that_falls_behind_costs_counted_samples_not_a_blocked_device(
    rig: SimRig, tmp_path: Path
) -> None:
    writer = SessionWriter(tmp_path / "s", {})
    recorder = Recorder(rig.probe, rig.goniometer, writer, clock_ns=rig.clock_ns, queue_limit=0)
    with recorder:
        deadline = time.monotonic() + 10.0
        while recorder.counters().frames < 20 and time.monotonic() < deadline:
            time.sleep(0.02)
    writer.close()
    c = recorder.counters()
    assert c.frames >= 20 and c.dropped >= c.frames  # every sample offered was refused
    assert c.frames_written == 0


def test_a_goniometer_unplugged_for_good_is_reported_and_stop_still_returns(
    rig: SimRig,
) -> None:
    recorder = Recorder(rig.probe, rig.goniometer, None, clock_ns=rig.clock_ns)
    with recorder:
        deadline = time.monotonic() + 10.0
        while recorder.counters().angles < 100 and time.monotonic() < deadline:
            time.sleep(0.02)
        rig.pty.unplug()
        while recorder.counters().goniometer_timeouts < 1 and time.monotonic() < deadline:
            time.sleep(0.02)
    assert recorder.counters().goniometer_timeouts >= 1
    assert recorder.last_problem is not None and "goniometer" in recorder.last_problem


def test_a_writer_that_refuses_is_reported_and_the_devices_keep_streaming(
    rig: SimRig, tmp_path: Path
) -> None:
    writer = SessionWriter(tmp_path / "s", {})
    writer.close()  # e.g. the disk went away: every write now fails
    recorder = Recorder(rig.probe, rig.goniometer, writer, clock_ns=rig.clock_ns)
    with recorder:
        recorder.begin_trial(0, PLAN.trial(0), recorder.now_s())
        assert recorder.flush()  # the disk thread keeps draining after the failure
        frames = recorder.counters().frames
        deadline = time.monotonic() + 10.0
        while recorder.counters().frames <= frames and time.monotonic() < deadline:
            time.sleep(0.02)
    assert recorder.error is not None and "session writer" in recorder.error
    assert recorder.counters().frames > frames and recorder.counters().frames_written == 0


def _slowed(writer: SessionWriter, pause_s: float) -> SessionWriter:
    """The writer's disk, slow: every write of samples takes `pause_s` (an SD card's fsync)."""
    add_frame, add_angles = writer.add_frame, writer.add_angles

    def slow_frame(frame: Frame) -> None:
        time.sleep(pause_s)
        add_frame(frame)

    def slow_angles(samples: list[AngleSample]) -> None:
        time.sleep(pause_s)
        add_angles(samples)

    writer.add_frame = slow_frame  # type: ignore[method-assign]
    writer.add_angles = slow_angles  # type: ignore[method-assign]
    return writer


SHORT = GuidedPlan(
    n_trials=1, n_cycles=3, period_s=1.0, drop_first=1, drop_last=1, rest_s=1.0, countdown_s=1.0
)


def _record(
    rig: SimRig, writer: SessionWriter, during: Any = None, plan: GuidedPlan = SHORT, **kw: Any
) -> Recorder:
    """A guided plan through the recorder; `during(protocol, recorder)` is called as it polls."""
    recorder = Recorder(rig.probe, rig.goniometer, writer, clock_ns=rig.clock_ns, **kw)
    protocol = GuidedProtocol(plan)
    protocol.add_listener(rig.session.on_protocol_event)
    protocol.add_listener(recorder.handle)
    with recorder:
        while protocol.update(recorder.now_s()) != "done":
            if during is not None:
                during(protocol, recorder)
            time.sleep(0.02)
        assert recorder.flush(timeout_s=30.0)
    writer.close()
    return recorder


def test_a_slow_disk_makes_the_trial_lossy_with_the_queue_named(
    rig: SimRig, tmp_path: Path
) -> None:
    writer = _slowed(SessionWriter(tmp_path / "s", {"participant_id": "p"}), 0.005)
    recorder = _record(rig, writer, queue_limit=8)
    dropped = recorder.counters().dropped
    assert dropped > 100  # the disk took 5 ms a write, the devices gave 4 x 1000 + 252 a second
    session = open_session(tmp_path / "s")
    assert session.complete  # the protocol ran its course; the trial did not get its samples
    (trial,) = session.trials
    assert trial.status == "complete" and trial.lossy
    doc = json.loads((trial.folder / "trial.json").read_text())
    assert doc["lossy"] is True and doc["delivery"]["lossy"] is True
    codes = {c["code"] for c in doc["delivery"]["causes"]}
    assert "disk_queue_full" in codes
    d = trial.delivery
    assert d is not None
    queued = d.probe.queue_dropped + d.goniometer.queue_dropped
    assert 0 < queued <= dropped  # those taken inside the trial, of all the queue dropped
    assert "missing" not in codes  # every sample lost is lost to a cause that is named
    summary = json.loads((tmp_path / "s" / "session.json").read_text())["metadata"]["delivery"]
    assert summary["lossy_trials"] == ["trial1"]
    assert any("disk queue full" in c for c in summary["trials"][0]["causes"])
    assert recorder.deliveries()[0][0] == "trial1" and recorder.deliveries()[0][1].lossy


def _starve(for_s: float) -> None:
    """Hold the GIL in this thread for about `for_s`: every other thread of the process (the
    device threads, the simulators) waits as on an overloaded machine."""
    previous = sys.getswitchinterval()
    sys.setswitchinterval(0.4)  # the interpreter hands the GIL over only every 0.4 s
    try:
        end = time.monotonic() + for_s
        while time.monotonic() < end:
            pass
    finally:
        sys.setswitchinterval(previous)


def test_a_starved_process_is_not_taken_for_a_silent_device(rig: SimRig, tmp_path: Path) -> None:
    """Starved for 1.5 s mid-trial (every thread waits for the GIL): the goniometer's reads time
    out while its samples wait in the pty. That is said as what it is, not as "check power,
    cable"; the clocks are not fooled by the late arrivals; the trial's last samples, late too,
    still make it into the trial; what the bridge's ring lost is counted as SEQ gaps."""
    problems: set[str] = set()
    starved: list[bool] = []

    def during(protocol: GuidedProtocol, recorder: Recorder) -> None:
        if recorder.last_problem:
            problems.add(recorder.last_problem)
        if protocol.phase == "recording" and protocol.trial_time_s > 1.0 and not starved:
            _starve(1.5)
            starved.append(True)

    plan = GuidedPlan(n_trials=1, n_cycles=8, period_s=1.0, rest_s=1.0, countdown_s=1.0)
    writer = SessionWriter(tmp_path / "s", {"participant_id": "p"})
    recorder = _record(rig, writer, during, plan)
    problems.update(recorder.problems())  # every one said, also while this thread was busy
    assert starved
    assert not any("check power" in p for p in problems), problems
    timeouts = recorder.timeouts()
    assert timeouts["goniometer"]["silent"] == 0 and timeouts["probe"]["silent"] == 0
    if recorder.counters().goniometer_timeouts:  # judged by what came after: it was late
        assert timeouts["goniometer"]["late"] >= 1
        assert any("starved of CPU" in p for p in problems), problems
    alignment = recorder.clock_alignment()
    print(alignment)
    for device in ("probe", "goniometer"):  # both run at the host's rate: no drift
        assert abs(alignment[device]["drift_ppm"]) < 50
    (trial,) = open_session(tmp_path / "s").trials
    d = trial.delivery
    assert d is not None
    for stream in (d.probe, d.goniometer):
        assert stream.expected is not None and stream.timeouts == 0
        # Everything the devices numbered in the trial is there or counted as a SEQ gap,
        # the late ones included: the trial waited for them.
        assert stream.received + stream.seq_gaps >= stream.expected - 1
    if trial.lossy:
        assert {c.code for c in d.causes()} <= {"seq_gaps", "gap"}


def test_a_silent_goniometer_is_said_so_and_its_trial_is_lossy(rig: SimRig, tmp_path: Path) -> None:
    """The adapter stops sampling (cable in) mid-trial, for two reads' time-outs: then, and only
    then, the driver's "check power, cable" hint is shown, and the trial is lossy with the
    device timeouts and the gap named."""
    problems: set[str] = set()
    state: dict[str, float] = {}

    def during(protocol: GuidedProtocol, recorder: Recorder) -> None:
        if recorder.last_problem:
            problems.add(recorder.last_problem)
        if protocol.phase != "recording":
            return
        if "paused" not in state and protocol.trial_time_s > 0.5:
            rig.pty.pause_sampling()
            state["paused"] = protocol.trial_time_s
        elif (
            "resumed" not in state
            and "paused" in state
            and (
                protocol.trial_time_s > state["paused"] + 1.0
                and recorder.counters().goniometer_timeouts >= 2
            )
        ):
            rig.pty.resume_sampling()
            state["resumed"] = protocol.trial_time_s

    plan = GuidedPlan(n_trials=1, n_cycles=8, period_s=1.0, rest_s=1.0, countdown_s=1.0)
    recorder = _record(rig, SessionWriter(tmp_path / "s", {"participant_id": "p"}), during, plan)
    problems.update(recorder.problems())
    assert "resumed" in state
    assert any("check power" in p for p in problems), problems
    assert recorder.timeouts()["goniometer"]["silent"] >= 2
    (trial,) = open_session(tmp_path / "s").trials
    assert trial.lossy and trial.delivery is not None
    gonio = trial.delivery.goniometer
    assert gonio.timeouts >= 2 and gonio.longest_gap_s > 0.9
    codes = {c.code for c in trial.delivery.causes() if c.stream == "goniometer"}
    assert {"device_timeouts", "gap"} <= codes


def test_a_trial_waits_for_the_samples_its_devices_deliver_after_it_ended(
    rig: SimRig, tmp_path: Path
) -> None:
    """The goniometer adapter's thread is held up for 0.8 s of wall time (3.2 s of session
    time) across the trial's end: its last samples arrive after the protocol ended the trial.
    The trial waits for them (up to 5 s on the recorder's clock): none is missing."""
    stalls: list[threading.Thread] = []

    def during(protocol: GuidedProtocol, recorder: Recorder) -> None:
        if protocol.phase == "recording" and protocol.trial_time_s > 2.5 and not stalls:
            stalls.append(threading.Thread(target=rig.pty.stall, args=(0.8,)))
            stalls[0].start()

    recorder = _record(rig, SessionWriter(tmp_path / "s", {"participant_id": "p"}), during)
    stalls[0].join()
    (trial,) = open_session(tmp_path / "s").trials
    d = trial.delivery
    assert d is not None
    gonio = d.goniometer
    assert gonio.expected == 3000 and gonio.received + gonio.seq_gaps >= 2999
    assert not any(c.code == "missing" for c in d.causes())
    assert gonio.max_late_s > 1.0  # they were late: this is what the test is about
    assert recorder.counters().angles_written >= 2999
