"""Every transition of the state machine, one test (or parameter) each."""

from __future__ import annotations

import dataclasses

import pytest

from firmware_py.runtime.state import (
    GOOD,
    Health,
    StateConfig,
    StateError,
    StateMachine,
    error_register,
)
from hal.can_wire import ErrorCode, ErrorRegister, State


def state_of(sm: StateMachine) -> State:
    """`sm.state` read afresh: mypy keeps an attribute narrowed by an earlier `is` check
    through the calls that change it, and would report the next check as non-overlapping."""
    return sm.state


def running(**config: int) -> StateMachine:
    sm = StateMachine(StateConfig(**config))
    sm.boot_done()
    sm.start()
    return sm


CONDITIONS = [
    ("stale", ErrorCode.SENSOR_TIMEOUT),
    ("blank", ErrorCode.IMAGE_BLANK_OR_FROZEN),
    ("frozen", ErrorCode.IMAGE_BLANK_OR_FROZEN),
    ("too_few_points", ErrorCode.TOO_FEW_POINTS),
    ("out_of_range", ErrorCode.ANGLE_OUT_OF_RANGE),
    ("can_send_failed", ErrorCode.CAN_OVERRUN),
    ("exo_silent", ErrorCode.HEARTBEAT_CONSUMER),
]


def test_life_cycle_boot_ready_running() -> None:
    sm = StateMachine()
    assert sm.state is State.BOOT and not sm.valid_now
    t = sm.boot_done()
    assert (t.source, t.target, t.fault_code) == (State.BOOT, State.READY, None)
    t = sm.start()
    assert (t.source, t.target, t.fault_code) == (State.READY, State.RUNNING, None)
    assert sm.valid_now


def test_calibrating_and_back() -> None:
    sm = StateMachine()
    sm.boot_done()
    assert sm.begin_calibration().target is State.CALIBRATING
    assert sm.update(Health(stale=True)) is None  # not streaming: health is ignored
    assert sm.end_calibration().target is State.READY


@pytest.mark.parametrize(
    ("event", "state"),
    [("start", State.BOOT), ("boot_done", State.READY), ("reset", State.RUNNING),
     ("end_calibration", State.READY), ("begin_calibration", State.RUNNING)],
)  # fmt: skip
def test_events_not_allowed_raise(event: str, state: State) -> None:
    sm = StateMachine()
    sm.state = state
    with pytest.raises(StateError, match=event):
        getattr(sm, event)()


def test_good_frames_keep_running() -> None:
    sm = running()
    assert all(sm.update(GOOD) is None for _ in range(100))
    assert sm.state is State.RUNNING


@pytest.mark.parametrize(("name", "code"), CONDITIONS)
def test_each_condition_degrades_at_once_with_its_code(name: str, code: ErrorCode) -> None:
    sm = running()
    t = sm.update(Health(**{name: True}))
    assert t is not None
    assert (t.source, t.target, t.fault_code) == (State.RUNNING, State.DEGRADED, code)
    assert sm.cause is code and not sm.valid_now


def test_stale_wins_over_the_others() -> None:
    sm = running()
    t = sm.update(Health(frame=False, stale=True, too_few_points=True, out_of_range=True))
    assert t is not None and t.fault_code is ErrorCode.SENSOR_TIMEOUT


def test_late_frame_not_yet_stale_changes_nothing() -> None:
    sm = running()
    assert sm.update(Health(frame=False)) is None
    assert sm.state is State.RUNNING


def test_recovery_after_m_good_frames_sends_the_error_reset() -> None:
    sm = running(recovery_frames=5)
    sm.update(Health(blank=True))
    for _ in range(4):
        assert sm.update(GOOD) is None
        assert sm.state is State.DEGRADED
    t = sm.update(GOOD)
    assert t is not None
    assert (t.source, t.target, t.fault_code) == (State.DEGRADED, State.RUNNING, ErrorCode.NO_ERROR)
    assert t.register is ErrorRegister.NONE and sm.cause is ErrorCode.NO_ERROR


def test_a_bad_frame_restarts_the_recovery_count() -> None:
    sm = running(recovery_frames=3)
    sm.update(Health(frozen=True))
    sm.update(GOOD)
    sm.update(GOOD)
    sm.update(Health(too_few_points=True))
    assert sm.cause is ErrorCode.TOO_FEW_POINTS  # the current condition is reported
    sm.update(GOOD)
    sm.update(GOOD)
    assert sm.state is State.DEGRADED
    assert sm.update(GOOD) is not None and state_of(sm) is State.RUNNING


def test_timeouts_neither_heal_nor_count_as_bad() -> None:
    sm = running(recovery_frames=2, fault_after=3)
    sm.update(Health(blank=True))
    for _ in range(10):
        sm.update(Health(frame=False))
    assert sm.state is State.DEGRADED
    sm.update(GOOD)
    sm.update(GOOD)
    assert state_of(sm) is State.RUNNING


def test_persistent_condition_escalates_to_fault() -> None:
    sm = running(fault_after=4)
    sm.update(Health(frame=False, stale=True))
    for _ in range(2):
        assert sm.update(Health(frame=False, stale=True)) is None
    t = sm.update(Health(frame=False, stale=True))
    assert t is not None
    assert (t.source, t.target, t.fault_code) == (
        State.DEGRADED, State.FAULT, ErrorCode.SENSOR_TIMEOUT
    )  # fmt: skip


def test_exo_silence_degrades_but_never_escalates_and_recovers() -> None:
    sm = running(recovery_frames=3, fault_after=4)
    t = sm.update(Health(exo_silent=True))
    assert t is not None and t.fault_code is ErrorCode.HEARTBEAT_CONSUMER
    for _ in range(20):
        assert sm.update(Health(exo_silent=True)) is None
    assert sm.state is State.DEGRADED and not sm.valid_now
    # A condition of our own during the silence still escalates as usual.
    for _ in range(3):
        sm.update(Health(blank=True, exo_silent=True))
    assert sm.state is State.DEGRADED
    assert sm.update(Health(blank=True)) is not None and state_of(sm) is State.FAULT
    sm = running(recovery_frames=3)
    sm.update(Health(exo_silent=True))
    assert [sm.update(GOOD) is None for _ in range(3)] == [True, True, False]
    assert sm.state is State.RUNNING


def test_flapping_escalates_too() -> None:
    sm = running(recovery_frames=5, fault_after=4)
    for _ in range(4):
        sm.update(Health(blank=True))
        sm.update(GOOD)
    assert sm.state is State.FAULT


@pytest.mark.parametrize("start", [State.RUNNING, State.DEGRADED])
def test_bus_off_goes_straight_to_fault(start: State) -> None:
    sm = running()
    if start is State.DEGRADED:
        sm.update(Health(can_send_failed=True))
    t = sm.update(Health(can_send_failed=True, bus_off=True))
    assert t is not None
    assert (t.source, t.target) == (start, State.FAULT)
    assert t.fault_code is ErrorCode.CAN_BUS_OFF_RECOVERED
    assert t.register & ErrorRegister.COMMUNICATION


def test_fault_is_latched_until_reset() -> None:
    sm = running()
    sm.update(Health(bus_off=True))
    for _ in range(1000):
        assert sm.update(GOOD) is None
    assert sm.state is State.FAULT and not sm.valid_now
    t = sm.reset()
    assert (t.source, t.target, t.fault_code) == (State.FAULT, State.READY, ErrorCode.NO_ERROR)
    sm.start()
    assert sm.valid_now


@pytest.mark.parametrize("start", [State.BOOT, State.READY, State.RUNNING, State.DEGRADED])
def test_explicit_fault_from_any_streaming_or_idle_state(start: State) -> None:
    sm = running()
    sm.state = start
    t = sm.fault(ErrorCode.REGISTRATION_FAILED)
    assert t is not None and t.target is State.FAULT
    assert t.fault_code is ErrorCode.REGISTRATION_FAILED
    assert sm.fault(ErrorCode.SOFTWARE) is None  # already in FAULT: no second frame


@pytest.mark.parametrize(
    ("start", "code"),
    [(State.RUNNING, None), (State.READY, None),
     (State.DEGRADED, ErrorCode.NO_ERROR), (State.FAULT, ErrorCode.NO_ERROR)],
)  # fmt: skip
def test_stop_from_anywhere_and_the_reset_frame_on_leaving_alarms(
    start: State, code: ErrorCode | None
) -> None:
    sm = running()
    sm.state = start
    t = sm.stop()
    assert t is not None and t.target is State.STOPPED and t.fault_code is code
    assert sm.stop() is None
    assert sm.update(Health(bus_off=True)) is None and sm.state is State.STOPPED
    assert sm.fault(ErrorCode.SOFTWARE) is None


def test_error_register_classes() -> None:
    assert error_register(ErrorCode.NO_ERROR) is ErrorRegister.NONE
    assert error_register(ErrorCode.CAN_OVERRUN) & ErrorRegister.COMMUNICATION
    assert error_register(ErrorCode.TOO_FEW_POINTS) & ErrorRegister.MANUFACTURER


def test_config_checked() -> None:
    with pytest.raises(ValueError):
        StateConfig(recovery_frames=0)
    assert dataclasses.replace(StateConfig(), fault_after=1).fault_after == 1
