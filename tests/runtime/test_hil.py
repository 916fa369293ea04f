"""HIL simulation: the runtime loop through the real drivers, to the simulated exoskeleton.

The pyusb driver against the simulated bridge backend (images from the simulated participant
through the phantom), python-can `virtual` (wrapped in `FaultyBus` to inject CAN faults), the
simulated exoskeleton on the same channel. The model is calibrated here on a short simulated
trial at 160 px with up to 150 points (the `model_file` fixture of conftest.py, shared by the
runtime tests), so the module stays fast.

Faults are injected by iteration (`ExoHarness.after`), and every "within 3 frame periods" is
counted in loop iterations, each of which is one frame or one read timeout of one period: no
wall-clock assert anywhere. The loop runs on stream time, so the exoskeleton's 3-missed-cycles
timeout sees the same time the loop does.
"""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from firmware_py.estimation.estimator import Estimator
from firmware_py.estimation.model_file import load_model
from firmware_py.estimation.tracking import TrackStep
from firmware_py.runtime.loop import Iteration, LoopConfig, RuntimeLoop
from firmware_py.runtime.registration import RegistrationError
from hal.can_link import CanConfig, CanLink
from hal.can_wire import AngleReport, ErrorCode, State
from sim_devices.can_faults import FaultyBus
from sonojoint.runtime_sim import ExoHarness, SimProbe, sim_probe

from .sim_params import CYCLES, PERIOD, SIZE

_ids = itertools.count()


def fresh_estimator(path: Path) -> Estimator:
    return load_model(path).to_estimator()


class Rig:
    """Probe, link (on a FaultyBus), exoskeleton and loop, wired as `sonojoint run` wires them."""

    def __init__(self, model: Path, realtime: bool = False, **loop: object) -> None:
        """`realtime`: the bridge images in real time (run the loop on the wall clock then)."""
        self.channel = f"hil-{os.getpid()}-{next(_ids)}"
        self.sim: SimProbe = sim_probe(
            (SIZE, SIZE), seed=0, trial=1, n_cycles=CYCLES, realtime=realtime
        )
        self.bus = FaultyBus(can.Bus(interface="virtual", channel=self.channel))
        self.link = CanLink(CanConfig(channel=self.channel), bus=self.bus)
        self.exo = ExoHarness(self.channel, 1, 16, self.sim.truth, PERIOD)
        self.exo.keep = True
        # The watchdog is a wall-clock device: off unless a test asks for it, so that a busy
        # shared machine cannot turn a scheduling hiccup into a DEGRADED spell in other tests.
        loop.setdefault("watchdog_periods", None)
        loop.setdefault("time_base", "wall" if realtime else "stream")
        config = LoopConfig(**loop)  # type: ignore[arg-type]
        self.loop = RuntimeLoop(self.sim.probe, fresh_estimator(model), self.link, config, self.exo)

    def run(self, at: dict[int, Callable[[], None]] | None = None) -> list[Iteration]:
        actions = at or {}

        def after(it: Iteration) -> None:
            if it.index in actions:
                actions[it.index]()

        self.exo.after = after
        with self.sim.probe:
            self.sim.probe.start()
            self.loop.run()
        self.exo.node.poll(t_s=self.loop.stats.time_base_s)  # the STOPPED frame, fault frames
        return self.exo.iterations

    def close(self) -> None:
        self.exo.close()
        self.bus.shutdown()


@pytest.fixture
def rig_factory(model_file: Path) -> Iterator[Callable[..., Rig]]:
    rigs: list[Rig] = []

    def make(realtime: bool = False, **loop: object) -> Rig:
        rig = Rig(model_file, realtime, **loop)
        rigs.append(rig)
        return rig

    yield make
    for rig in rigs:
        rig.close()


def first_index(its: list[Iteration], pred: Callable[[Iteration], bool], start: int) -> int:
    return next(it.index for it in its if it.index >= start and pred(it))


def faults_after(rig: Rig, t_s: float) -> list[tuple[int, int]]:
    return [(f.code, f.state) for f in rig.exo.node.faults if f.t_s >= t_s - 1e-9]


def assert_safe(rig: Rig) -> None:
    """The safety claim: nothing accepted that was not a RUNNING, healthy, valid frame."""
    assert rig.exo.accepted_bad == 0
    assert all(a.flags.valid and a.state is State.RUNNING for a in rig.exo.node.accepted)


def test_clean_run(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory(max_seconds=4.0)
    its = rig.run()
    s = rig.exo.summary()
    assert rig.loop.state is State.STOPPED
    assert rig.loop.stats.registration is not None
    assert rig.loop.stats.registration.healthy_share > 0.9
    assert len(its) >= 250 and all(it.state is State.RUNNING for it in its)
    assert s["e2e_failures"] == 0 and s["rejected"] == 1  # only the last, STOPPED, frame
    assert s["accepted"] == len(its) and s["safe_entries"] == 0
    assert s["rmse_deg"] < 3.5
    assert rig.exo.node.engaged is True or rig.exo.node.stats.not_valid == 1
    assert rig.exo.node.heartbeats[-1][1] == State.STOPPED
    assert rig.link.stats.exo_heartbeats > 0 and rig.loop.stats.can_send_errors == 0
    hist = rig.loop.latency
    assert hist.n == len(its) and hist.counts.sum() == hist.n
    assert rig.loop.work.n == rig.loop.stats.frames == len(its)  # a frame's whole work, each
    # Each angle frame carries its estimate's quality (u8, 1/250 steps), as good as calibration
    # on this clean trial most of the time.
    sent = [it.estimate.quality.overall for it in its if it.estimate and it.estimate.quality]
    received = [a.quality for a in rig.exo.node.accepted]
    assert len(received) == len(sent) == len(its)
    np.testing.assert_allclose(received, sent, atol=0.5 / 250 + 1e-9)
    assert np.median(received) > 0.8
    assert_safe(rig)


def test_the_angle_leaves_before_the_frames_drift_control(rig_factory: Callable[..., Rig]) -> None:
    """Registration (the drift control) runs every frame, after the frame's angle is sent: it
    is off the latency path, and the angle sent is the one of the tracked points before it."""
    rig = rig_factory(max_frames=40)
    tracker = rig.loop.estimator.tracker
    events: list[tuple[str, int]] = []
    send, register = rig.link.send_angle, tracker.register

    def logged_send(report: AngleReport) -> int:
        events.append(("send", rig.loop.stats.frames))
        return send(report)

    registered: list[int] = []

    def logged_register() -> TrackStep:
        step = register()
        events.append(("register", rig.loop.stats.frames))
        registered.append(step.registered)
        return step

    rig.link.send_angle = logged_send  # type: ignore[method-assign]
    tracker.register = logged_register  # type: ignore[method-assign]
    rig.run()
    frames = rig.loop.stats.frames
    assert frames == 40
    *per_frame, stopped = [kind for kind, _ in events]
    assert per_frame == ["send", "register"] * frames and stopped == "send"  # the STOPPED frame
    assert [frame for kind, frame in events if kind == "register"] == list(range(1, frames + 1))
    assert min(registered) > 0  # a share of the points, every frame
    assert_safe(rig)


@pytest.mark.parametrize(
    ("mode", "code"),
    [
        ("frozen", ErrorCode.IMAGE_BLANK_OR_FROZEN),
        ("blank", ErrorCode.IMAGE_BLANK_OR_FROZEN),
        # Most of the view without echo, the rest as before: not a blank image (that would be
        # reported first), but unlike every keyframe on its first frame, and most points lost
        # after it; the loop re-acquires and verifies them once the view is back.
        ("shadow", ErrorCode.IMAGE_UNEXPECTED),
    ],
)
def test_image_faults_degrade_within_3_frames_and_recover(
    rig_factory: Callable[..., Rig], mode: str, code: ErrorCode
) -> None:
    rig = rig_factory(max_seconds=3.0)

    def on() -> None:
        rig.sim.images.mode = mode

    def off() -> None:
        rig.sim.images.mode = None

    # The bridge renders one frame ahead at most: the fault shows from the next frame on.
    its = rig.run({60: on, 100: off})
    k = first_index(its, lambda it: it.state is State.DEGRADED, 60)
    assert k - 60 <= 3
    transition = its[k].transition
    assert transition is not None and transition.fault_code is code
    assert (int(code), int(State.DEGRADED)) in faults_after(rig, its[k].t_s)
    assert not any(it.valid for it in its[61 : k + 1] if it.health.condition() is not None)
    # Recovery: M good frames after the fault ends (blank: re-registration may take longer).
    r = first_index(its, lambda it: it.state is State.RUNNING, k)
    transition = its[r].transition
    assert transition is not None and transition.fault_code is ErrorCode.NO_ERROR
    assert (0, int(State.RUNNING)) in faults_after(rig, its[r].t_s)
    assert rig.exo.node.engaged  # the exoskeleton came back after the recovery
    if mode == "shadow":
        assert not any(it.health.blank for it in its[61 : k + 1])
        during = min((it.estimate for it in its[k:100] if it.estimate), key=lambda e: e.n_healthy)
        back = its[r].estimate
        assert during.n_healthy < rig.loop.n_kept / 2
        assert back is not None and back.n_healthy > 0.9 * rig.loop.n_kept
        assert rig.loop.stats.reacquisitions > 0
        assert during.quality is not None and back.quality is not None
        assert during.quality.overall < 0.5 < back.quality.overall
    assert_safe(rig)


def test_usb_unplug_mid_run_is_sensor_timeout_then_recovery(
    rig_factory: Callable[..., Rig],
) -> None:
    rig = rig_factory(max_seconds=3.0)
    its = rig.run({60: lambda: rig.sim.backend.unplug(0.1)})
    k = first_index(its, lambda it: it.state is State.DEGRADED, 60)
    assert k - 60 <= 3
    assert its[k].frame is None and its[k].health.stale
    assert rig.loop.stats.disconnects > 0
    assert (int(ErrorCode.SENSOR_TIMEOUT), int(State.DEGRADED)) in faults_after(rig, its[k].t_s)
    # While the probe is away: not-valid frames with SensorTimeout, once per period.
    away = [it for it in its[k:] if it.frame is None]
    assert away and all(it.angle_sent and not it.valid for it in away)
    r = first_index(its, lambda it: it.state is State.RUNNING, k)
    assert rig.sim.probe.health.reconnects == 1
    assert its[r].frame is not None
    assert_safe(rig)


def test_can_send_failure_degrades_then_recovers(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory(max_seconds=3.0)

    def fail() -> None:
        rig.bus.fail_sends = True

    def heal() -> None:
        rig.bus.fail_sends = False

    its = rig.run({60: fail, 63: heal})
    k = first_index(its, lambda it: it.state is State.DEGRADED, 60)
    assert k - 60 <= 3
    transition = its[k].transition
    assert transition is not None
    assert transition.fault_code is ErrorCode.CAN_OVERRUN
    # The fault frame could not go while the sends failed; it went once they worked again.
    assert (int(ErrorCode.CAN_OVERRUN), int(State.DEGRADED)) in faults_after(rig, 0.0)
    r = first_index(its, lambda it: it.state is State.RUNNING, k)
    assert r - k >= rig.loop.config.state.recovery_frames
    assert rig.loop.stats.can_send_errors > 0 and rig.link.stats.send_errors > 0
    assert_safe(rig)


def test_bus_off_latches_fault_and_the_exoskeleton_goes_safe(
    rig_factory: Callable[..., Rig],
) -> None:
    rig = rig_factory(max_seconds=3.0)
    its = rig.run({60: lambda: rig.bus.set_bus_off(True), 80: lambda: rig.bus.set_bus_off(False)})
    k = first_index(its, lambda it: it.state is State.FAULT, 60)
    assert k - 60 <= 3
    transition = its[k].transition
    assert transition is not None
    assert transition.fault_code is ErrorCode.CAN_BUS_OFF_RECOVERED
    # The exoskeleton heard nothing during bus-off: its own timeout took it to the safe state.
    assert rig.exo.node.stats.safe_entries == 1
    assert not rig.exo.node.engaged
    # Back on the bus: it is told FAULT (latched), and never valid again in this run.
    assert (int(ErrorCode.CAN_BUS_OFF_RECOVERED), int(State.FAULT)) in faults_after(rig, 0.0)
    assert all(it.state is State.FAULT and not it.valid for it in its[k:])
    assert rig.link.stats.bus_off_events == 1
    assert_safe(rig)


def test_exoskeleton_silent_degrades_within_the_heartbeat_timeout_and_recovers(
    rig_factory: Callable[..., Rig],
) -> None:
    rig = rig_factory(max_seconds=4.0)
    timeout_s = rig.link.config.exo_heartbeat_timeout_s

    def mute() -> None:
        rig.exo.node.silent = True

    def unmute() -> None:
        rig.exo.node.silent = False

    # The exoskeleton sends its last heartbeat at iteration 60 at the latest.
    its = rig.run({60: mute, 150: unmute})
    assert all(it.state is State.RUNNING for it in its[:61])
    k = first_index(its, lambda it: it.state is State.DEGRADED, 60)
    # Counted in stream time (one frame period per iteration), never on the wall clock: not
    # before a heartbeat period short of the timeout, at most one period (the link reads it at
    # the end of an iteration, the state machine at the next) plus one of jitter after it.
    assert timeout_s - 0.1 <= its[k].t_s - its[60].t_s <= timeout_s + 2 * PERIOD
    assert k - 60 <= round(timeout_s / PERIOD) + 2
    transition = its[k].transition
    assert transition is not None
    assert transition.fault_code is ErrorCode.HEARTBEAT_CONSUMER
    assert its[k].health.exo_silent and its[k].frame is not None
    assert rig.link.stats.exo_heartbeat_timeouts == 1
    assert (int(ErrorCode.HEARTBEAT_CONSUMER), int(State.DEGRADED)) in faults_after(rig, its[k].t_s)
    # Degraded for as long as it is silent (no escalation to FAULT), never valid meanwhile.
    assert all(it.state is State.DEGRADED and not it.valid for it in its[k:151])
    # Its heartbeat is back from iteration 151: M good frames later, RUNNING with the reset.
    r = first_index(its, lambda it: it.state is State.RUNNING, k)
    m = rig.loop.config.state.recovery_frames
    assert 151 + m <= r <= 151 + 2 + m
    transition = its[r].transition
    assert transition is not None and transition.fault_code is ErrorCode.NO_ERROR
    assert (0, int(State.RUNNING)) in faults_after(rig, its[r].t_s)
    assert all(it.state is State.RUNNING for it in its[r:])
    assert rig.exo.node.engaged
    assert_safe(rig)


def test_loop_watchdog_tells_the_exoskeleton_during_a_stall_and_recovers(
    rig_factory: Callable[..., Rig],
) -> None:
    rig = rig_factory(max_seconds=3.0, watchdog_periods=5)

    def stall() -> None:
        # The iteration hangs in its hook until the watchdog has acted (bounded, so a watchdog
        # that never fires fails the test instead of hanging it): no duration is asserted.
        deadline = time.monotonic() + 10.0
        while rig.loop.stats.watchdog_expiries == 0 and time.monotonic() < deadline:
            time.sleep(0.002)

    n_faults = len(rig.exo.node.faults)
    its = rig.run({60: stall})
    assert rig.loop.stats.watchdog_expiries == 1 and rig.loop.stats.watchdog_blocked == 0
    assert all(it.state is State.RUNNING for it in its[:61])
    # Told during the stall: the fault frame and a not-valid DEGRADED angle frame, read by the
    # exoskeleton at its next poll (iteration 61).
    faults = rig.exo.node.faults[n_faults:]
    assert (int(ErrorCode.SOFTWARE), int(State.DEGRADED)) in [(f.code, f.state) for f in faults]
    t_stall = its[61].t_s
    assert any(t == t_stall and why.value == "not_valid" for t, why in rig.exo.node.rejections)
    assert [t[1:] for t in rig.loop.stats.transitions if t[3] == "SOFTWARE"] == [
        ("RUNNING", "DEGRADED", "SOFTWARE")
    ]
    assert its[61].state is State.DEGRADED and not its[61].valid
    # Then M good frames: back to RUNNING with the error reset.
    r = first_index(its, lambda it: it.state is State.RUNNING, 61)
    assert r - 61 <= rig.loop.config.state.recovery_frames + 1
    transition = its[r].transition
    assert transition is not None and transition.fault_code is ErrorCode.NO_ERROR
    assert all(it.state is State.RUNNING for it in its[r:])
    assert_safe(rig)


def test_poor_registration_is_refused_and_the_bus_told(model_file: Path) -> None:
    channel = f"hil-{os.getpid()}-{next(_ids)}"
    sim = sim_probe((SIZE, SIZE), seed=0, trial=1, n_cycles=CYCLES)
    sim.images.mode = "blank"  # probe not on the skin at start-up
    listener = can.Bus(interface="virtual", channel=channel)
    link = CanLink(CanConfig(channel=channel), bus=can.Bus(interface="virtual", channel=channel))
    loop = RuntimeLoop(sim.probe, fresh_estimator(model_file), link, LoopConfig())
    try:
        with sim.probe, pytest.raises(RegistrationError, match="registration too poor"):
            sim.probe.start()
            loop.run()
        assert loop.state is State.FAULT
        frames = [listener.recv(0.0) for _ in range(4)]
        ids = [m.arbitration_id for m in frames if m is not None]
        assert 0x081 in ids  # the fault frame, REGISTRATION_FAILED
        emcy = next(m for m in frames if m is not None and m.arbitration_id == 0x081)
        assert int.from_bytes(emcy.data[:2], "little") == ErrorCode.REGISTRATION_FAILED
        assert not any(m is not None and m.arbitration_id == 0x181 for m in frames)
    finally:
        listener.shutdown()
        link.bus.shutdown()


def test_stop_request_ends_with_a_stopped_frame(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory()
    its = rig.run({30: rig.loop.request_stop})
    assert len(its) == 31 and rig.loop.stats.stop_reason == "stop requested"
    assert rig.exo.node.heartbeats[-1][1] == State.STOPPED
    assert rig.exo.node.rejections[-1][1].value == "not_valid"  # the STOPPED frame
    assert np.isfinite(rig.loop.latency.percentile(99))


def test_cli_run_writes_statistics(model_file: Path, tmp_path: Path) -> None:
    from sonojoint.cli import main

    out = tmp_path / "run.json"
    code = main(
        ["run", "--model", str(model_file), "--seconds", "2", "--sim-cycles", str(CYCLES),
         "--can", f"virtual:cli-{os.getpid()}", "--json", str(out)]
    )  # fmt: skip
    assert code == 0
    import json

    stats = json.loads(out.read_text())
    assert stats["frames"] >= 120 and stats["final_state"] == "STOPPED"
    assert stats["exoskeleton"]["e2e_failures"] == 0
    assert stats["exoskeleton"]["accepted_not_valid"] == 0
    assert stats["exoskeleton"]["rmse_deg"] < 3.5
    assert stats["latency_ms"]["p50"] <= stats["latency_ms"]["p99"] <= stats["latency_ms"]["max"]
    # Each frame's whole work (its registration, after the send, included) is reported too.
    work = stats["frame_work_ms"]
    assert 0 < work["p50"] <= work["p99"] <= work["max"]
    assert 0 <= stats["quality"]["min"] <= stats["quality"]["mean"] <= 1
    seconds = stats["state_seconds"]
    # The loop watchdog is on the wall clock: on a loaded machine it may fire and rightly put
    # the loop in DEGRADED for a while. Only a run it left alone must be RUNNING throughout.
    if stats["watchdog_expiries"] == 0:
        assert seconds["RUNNING"] > 1.9
    else:
        assert seconds["RUNNING"] + seconds.get("DEGRADED", 0.0) > 1.9


def test_cli_run_refuses_a_bad_source(model_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from sonojoint.cli import main

    assert main(["run", "--model", str(model_file), "--source", "floppy"]) == 2
    assert "expected sim, usb or video:PATH" in capsys.readouterr().err


def test_the_loop_runs_on_one_blas_thread(rig_factory: Callable[..., Rig]) -> None:
    from threadpoolctl import threadpool_limits

    from ..test_cores import blas_threads

    rig = rig_factory(max_seconds=1.0)
    seen: list[set[int]] = []
    with threadpool_limits(limits=2, user_api="blas"):
        rig.run({5: lambda: seen.append(blas_threads())})
        assert blas_threads() == {2}
    assert seen == [{1}]
