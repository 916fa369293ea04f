"""The simulated devices of a guided session: the wrist follows what the screen shows, the clock
can run faster than the wall clock, and a host that reads late loses samples, not timing."""

from __future__ import annotations

import time

import numpy as np
import pytest

from firmware_py.calibration.guided import GuidedPlan, GuidedProtocol
from hal import usb_wire
from hal.goniometer import Goniometer, GoniometerConfig
from hal.telemed import TelemedConfig, TelemedProbe
from hal.types import AngleSample
from sim_devices.clock import ScaledClock
from sim_devices.follower import GuidedWrist
from sim_devices.participant import Participant, ParticipantConfig
from sim_devices.session import SimulatedSession, phantom_config


def test_participant_takes_the_amplitudes_the_screen_shows() -> None:
    amps = (20.0, 60.0, 40.0)
    p = Participant(ParticipantConfig(n_cycles=3, period_s=2.0, cycle_amplitudes_deg=amps))
    np.testing.assert_allclose(p.target_deg(np.array([0.5, 2.5, 4.5])), amps)
    with pytest.raises(ValueError, match="n_cycles"):
        Participant(ParticipantConfig(n_cycles=4, cycle_amplitudes_deg=amps))


def test_guided_wrist_rests_follows_and_stops() -> None:
    config = ParticipantConfig(seed=2, lag_s=0.15)
    wrist = GuidedWrist(config)
    t = np.linspace(0, 30, 3001)
    assert np.all(wrist.target_deg(t) == 0.0)  # nothing started: rest
    target = GuidedPlan(n_cycles=4, period_s=2.0, drop_first=1).trial(0)
    wrist.follow(target.cycle_amplitudes_deg, target.period_s, start_s=5.0)
    np.testing.assert_allclose(wrist.target_deg(5.0 + t[t < 8]), target.target_deg(t[t < 8]))
    assert wrist.target_deg(4.99) == 0.0 and wrist.target_deg(13.5) == 0.0  # before, after
    # The wrist follows `lag_s` late, with one tracking error for the whole session: no jump
    # where the trial starts.
    lagged = wrist.true_angle_deg(5.0 + 0.15 + 0.5) - wrist.base.tracking_error_deg(5.65)
    assert lagged == pytest.approx(float(target.target_deg(0.5)))
    edge = wrist.true_angle_deg(np.array([4.999, 5.001]))
    assert abs(edge[1] - edge[0]) < 0.05
    wrist.stop(6.0)  # the screen stopped it (a redo): rest from there on
    assert wrist.target_deg(6.5) == 0.0 and wrist.target_deg(5.5) != 0.0
    samples = wrist.goniometer_deg(t)
    assert np.std(samples - wrist.true_angle_deg(t)) == pytest.approx(0.3, rel=0.2)


def test_simulated_session_listens_to_the_guided_protocol() -> None:
    session = SimulatedSession(0, phantom=phantom_config(0, height_px=32), guided=True)
    plan = GuidedPlan(n_trials=1, n_cycles=3, period_s=1.0, drop_first=1, drop_last=1)
    protocol = GuidedProtocol(plan)
    protocol.add_listener(session.on_protocol_event)
    epoch = session.epoch_s
    protocol.update(epoch + 10.0)  # countdown from true time 10, recording from 13
    protocol.update(epoch + 13.5)
    assert isinstance(session.wrist, GuidedWrist) and session.wrist.trials_followed == 1
    peak = session.wrist.target_deg(13.25)  # a quarter period into cycle 0
    assert peak == pytest.approx(float(plan.trial(0).cycle_amplitudes_deg[0]))
    protocol.abort()
    assert session.wrist.target_deg(13.75) == 0.0
    with pytest.raises(ValueError, match="guided"):
        SimulatedSession(0, phantom=phantom_config(0, height_px=32)).on_protocol_event(
            protocol.drain_events()[0]
        )


def test_scaled_clock_keeps_host_and_true_time_on_one_line() -> None:
    clock = ScaledClock(speed=50.0)
    before = clock.true_s()
    host = clock.now_s()
    after = clock.true_s()
    assert before <= clock.host_to_true(host) <= after
    assert abs(ScaledClock(1.0).now_ns() - time.monotonic_ns()) < 50_000_000
    with pytest.raises(ValueError):
        ScaledClock(0.0)


def test_a_probe_read_late_loses_frames_to_its_ring_buffer_and_counts_them() -> None:
    session = SimulatedSession(0, phantom=phantom_config(0, height_px=32), speed=20.0)
    backend = session.probe_backend(realtime=True, max_backlog_frames=2)
    probe = TelemedProbe(
        TelemedConfig(usb_wire.SIM_VID, usb_wire.SIM_PID), backend, clock_ns=session.host_clock_ns
    )
    with probe:
        probe.start()
        probe.read(1.0)
        time.sleep(0.1)  # the host looks away: 2 s of session time, 126 frames imaged
        frame = probe.read(1.0)
        fresh = session.realtime_clock.true_s() - frame.device_time_s
        for _ in range(5):
            probe.read(1.0)
    assert backend.overwritten > 0
    assert probe.health.drops == backend.overwritten  # every lost frame shows as a SEQ gap
    assert fresh < 0.5  # what arrives after the pause is recent, not two seconds old


def test_a_goniometer_fifo_overrun_shows_as_drops() -> None:
    session = SimulatedSession(0, phantom=phantom_config(0, height_px=32), prepare=False)
    core, url = session.goniometer_url()
    with Goniometer(GoniometerConfig(url), clock_ns=core.clock.now_ns) as g:
        g.start()
        got = g.read_available(1.0)
        nxt = core.next_sample_true_s()
        assert nxt is not None
        lost = core.overrun(nxt + 0.25)  # 250 ms the host never read
        while len(got) < 600:
            got += g.read_available(1.0)
        g.stop()
    assert lost >= 250 and core.lost_overrun == lost
    assert g.health.drops == lost and g.health.samples == core.sent


def _read_for(g: Goniometer, seconds: float) -> list[AngleSample]:
    got: list[AngleSample] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        got += g.read_available(1.0)
    return got


def test_a_pty_adapter_held_up_loses_nothing_and_one_not_read_overruns_its_fifo() -> None:
    """The adapter's FIFO (256 frames) behind the pty: a simulator thread held up 0.4 s (a
    starved process) sends what it sampled meanwhile, late, and loses nothing; a host that
    does not read for 2 s (the pty's 20 KiB and the FIFO fill up) loses samples to the
    overrun, and each shows as a SEQ gap."""
    session = SimulatedSession(0, phantom=phantom_config(0, height_px=32), prepare=False)
    pty = session.goniometer_pty(max_backlog_samples=256)
    config = GoniometerConfig(pty.path, calibration=pty.core.exact_calibration())
    try:
        with Goniometer(config) as g:
            g.start()
            got = _read_for(g, 0.2)
            pty.stall(0.4)
            got += _read_for(g, 0.4)
            assert g.health.drops == 0 and pty.core.lost_overrun == 0
            steps = np.diff([s.device_time_s for s in got])
            assert np.max(steps) < 0.0011  # no hole in the adapter's own clock either
            time.sleep(2.0)  # the host looks away
            got += _read_for(g, 0.5)
            g.stop()
    finally:
        pty.close()
    assert pty.core.lost_overrun > 300  # 2000 sampled, about 1460 fit in the pty and FIFO
    assert g.health.drops == pty.core.lost_overrun
