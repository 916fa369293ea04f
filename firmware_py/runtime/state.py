"""The firmware's state machine: what the CAN frames say, decided from health, with no I/O.

Pure logic, so that every transition is a unit test: the runtime loop measures (`Health`), this
module decides (`StateMachine.update`), the loop acts on what it returns (`Transition`s: fault
frames, the angle frame's Valid flag). The state codes are those of the wire (`hal.can_wire.State`).

Transitions (docs/state_machine.md has the same table with the reasons):

| from | event | to | fault frame code |
| --- | --- | --- | --- |
| BOOT | `boot_done()` (model loaded, start-up registration passed) | READY | — |
| READY | `begin_calibration()` | CALIBRATING | — |
| CALIBRATING | `end_calibration()` | READY | — |
| READY | `start()` | RUNNING | — |
| RUNNING | `update()` with any condition (see `Health`) | DEGRADED | the condition's |
| RUNNING, DEGRADED | `update()` with the bus off | FAULT | CAN_BUS_OFF_RECOVERED |
| DEGRADED | `update()`: `recovery_frames` good frames in a row | RUNNING | NO_ERROR |
| DEGRADED | `update()`: `fault_after` bad updates in one spell | FAULT | the condition's |
|  | (updates whose condition is in `NON_ESCALATING`, exo silent, do not count) | | |
| any but STOPPED | `fault(code)` (registration failed, ...) | FAULT | `code` |
| FAULT | `update()`, whatever the health | FAULT (latched) | — |
| FAULT | `reset()` (explicit, by an operator or a restart) | READY | NO_ERROR |
| any | `stop()` | STOPPED | NO_ERROR if it left DEGRADED or FAULT |

A "good frame" is an update with a frame (`Health.frame` True) and no condition at all: read
timeouts that are not yet stale count neither as good nor as bad, so a late frame neither
degrades nor heals. Several conditions at once report the first in `CONDITION_ORDER` (the one
closest to the sensor: if the probe is gone, the point count says nothing more).

The angle may be used (flag Valid) only in RUNNING: `valid_now` says so. Bus-off goes straight
to FAULT, because nothing we say reaches the exoskeleton then: its own timeout takes it to its
safe state, and the latched FAULT makes sure it is not told "all is well" once the bus is back.
"""

from __future__ import annotations

from dataclasses import dataclass

from hal.can_wire import ErrorCode, ErrorRegister, State

# Which condition is reported when several hold: nearest the sensor first.
CONDITION_ORDER: tuple[tuple[str, ErrorCode], ...] = (
    ("watchdog", ErrorCode.SOFTWARE),  # the loop itself stalled: nothing else was measured
    ("stale", ErrorCode.SENSOR_TIMEOUT),
    ("late", ErrorCode.IMAGE_TOO_OLD),
    ("blank", ErrorCode.IMAGE_BLANK_OR_FROZEN),
    ("frozen", ErrorCode.IMAGE_BLANK_OR_FROZEN),
    ("unexpected", ErrorCode.IMAGE_UNEXPECTED),
    ("too_few_points", ErrorCode.TOO_FEW_POINTS),
    ("low_quality", ErrorCode.LOW_QUALITY),
    ("implausible", ErrorCode.ANGLE_IMPLAUSIBLE),
    ("holding", ErrorCode.JUMP_HOLD),
    ("unverified", ErrorCode.NOT_REVERIFIED),
    ("out_of_range", ErrorCode.ANGLE_OUT_OF_RANGE),
    ("can_send_failed", ErrorCode.CAN_OVERRUN),
    ("exo_silent", ErrorCode.HEARTBEAT_CONSUMER),
)

# Conditions that do not escalate DEGRADED to FAULT however long they last: the exoskeleton
# going silent (not this node's fault: it may be rebooting; our estimate is still good, but
# nobody is known to be listening, so it is not flagged valid; recovery is the usual M good
# frames once its heartbeat is back), and the timed hold after a jump in the stream (a wait,
# not a failure: the jump itself was counted).
NON_ESCALATING = frozenset({ErrorCode.HEARTBEAT_CONSUMER, ErrorCode.JUMP_HOLD})

_COMMUNICATION_CODES = {
    ErrorCode.COMMUNICATION,
    ErrorCode.CAN_OVERRUN,
    ErrorCode.CAN_PASSIVE,
    ErrorCode.HEARTBEAT_CONSUMER,
    ErrorCode.CAN_BUS_OFF_RECOVERED,
}


def error_register(code: ErrorCode) -> ErrorRegister:
    """CiA 301 error register bits for `code` (NONE for the error reset)."""
    if code is ErrorCode.NO_ERROR:
        return ErrorRegister.NONE
    if code in _COMMUNICATION_CODES:
        return ErrorRegister.GENERIC | ErrorRegister.COMMUNICATION
    return ErrorRegister.GENERIC | ErrorRegister.MANUFACTURER


class StateError(Exception):
    """An event that the current state does not allow (a bug in the caller, not a device fault)."""


@dataclass(frozen=True, slots=True)
class Health:
    """What one loop iteration found. All False with `frame` True: a good frame."""

    frame: bool = True  # a frame arrived this iteration (False: the read timed out)
    stale: bool = False  # no frame for more than N frame periods
    late: bool = False  # frames older than the age bound for longer than a short window
    blank: bool = False  # low mean or variance: probe lifted, no gel
    frozen: bool = False  # identical to the previous frame for K frames
    unexpected: bool = False  # not the calibrated tissue: unlike every keyframe, or a replay
    too_few_points: bool = False
    low_quality: bool = False  # the estimate's quality under the bound (quality.py)
    implausible: bool = False  # an angle step or jump no wrist makes in one frame
    holding: bool = False  # within the hold after such a jump (loop.py `_implausible`)
    unverified: bool = False  # after an interruption, re-acquisition not yet verified
    out_of_range: bool = False  # the angle outside the allowed range
    can_send_failed: bool = False  # the last CAN send failed (not bus-off)
    bus_off: bool = False
    exo_silent: bool = False  # the exoskeleton's heartbeat stopped (consumer timeout)
    watchdog: bool = False  # the loop's watchdog expired (an iteration took too long)

    def condition(self) -> ErrorCode | None:
        """The condition to report, or None if there is none (bus-off is handled apart)."""
        for name, code in CONDITION_ORDER:
            if getattr(self, name):
                return code
        return None


GOOD = Health()


@dataclass(frozen=True, slots=True)
class Transition:
    """A change of state, and the fault frame it calls for (`fault_code` None: no frame)."""

    source: State
    target: State
    cause: ErrorCode  # why (NO_ERROR for recoveries and plain life-cycle steps)
    fault_code: ErrorCode | None

    @property
    def register(self) -> ErrorRegister:
        return error_register(self.fault_code or ErrorCode.NO_ERROR)


@dataclass(frozen=True, slots=True)
class StateConfig:
    recovery_frames: int = 10  # M: good frames in a row from DEGRADED back to RUNNING
    fault_after: int = 126  # this many bad updates in one DEGRADED spell (2 s at 63 Hz): FAULT

    def __post_init__(self) -> None:
        if self.recovery_frames < 1 or self.fault_after < 1:
            raise ValueError("recovery_frames and fault_after must be >= 1")


_ALARM = (State.DEGRADED, State.FAULT)


class StateMachine:
    """BOOT -> READY -> RUNNING <-> DEGRADED -> FAULT, with CALIBRATING and STOPPED."""

    def __init__(self, config: StateConfig | None = None) -> None:
        self.config = config or StateConfig()
        self.state = State.BOOT
        self.cause = ErrorCode.NO_ERROR  # the condition that holds DEGRADED or FAULT
        self._good_streak = 0
        self._bad_streak = 0

    @property
    def valid_now(self) -> bool:
        """Whether an angle sent now may be flagged valid."""
        return self.state is State.RUNNING

    # -- life cycle -----------------------------------------------------------------------

    def _go(self, target: State, cause: ErrorCode) -> Transition:
        source = self.state
        fault_code: ErrorCode | None = None
        if target in _ALARM and target is not source:
            fault_code = cause  # entering DEGRADED or FAULT
        elif source in _ALARM and target not in _ALARM:
            fault_code = ErrorCode.NO_ERROR  # leaving them: the error reset
        self.state = target
        self.cause = cause if target in _ALARM else ErrorCode.NO_ERROR
        self._good_streak = 0
        self._bad_streak = 0
        return Transition(source, target, cause, fault_code)

    def _require(self, event: str, *allowed: State) -> None:
        if self.state not in allowed:
            names = ", ".join(s.name for s in allowed)
            raise StateError(f"{event}() in {self.state.name} (allowed in {names})")

    def boot_done(self) -> Transition:
        self._require("boot_done", State.BOOT)
        return self._go(State.READY, ErrorCode.NO_ERROR)

    def begin_calibration(self) -> Transition:
        self._require("begin_calibration", State.READY)
        return self._go(State.CALIBRATING, ErrorCode.NO_ERROR)

    def end_calibration(self) -> Transition:
        self._require("end_calibration", State.CALIBRATING)
        return self._go(State.READY, ErrorCode.NO_ERROR)

    def start(self) -> Transition:
        self._require("start", State.READY)
        return self._go(State.RUNNING, ErrorCode.NO_ERROR)

    def reset(self) -> Transition:
        """The only way out of FAULT short of a restart: an explicit, deliberate act."""
        self._require("reset", State.FAULT)
        return self._go(State.READY, ErrorCode.NO_ERROR)

    def stop(self) -> Transition | None:
        if self.state is State.STOPPED:
            return None
        return self._go(State.STOPPED, ErrorCode.NO_ERROR)

    def fault(self, code: ErrorCode) -> Transition | None:
        """Straight to FAULT (from anywhere but STOPPED); None if already in FAULT."""
        if self.state in (State.FAULT, State.STOPPED):
            return None
        return self._go(State.FAULT, code)

    # -- per frame ------------------------------------------------------------------------

    def update(self, health: Health) -> Transition | None:
        """One loop iteration's health; returns the transition it caused, if any.

        Only RUNNING and DEGRADED react: FAULT is latched, and the other states do not stream.
        """
        if self.state not in (State.RUNNING, State.DEGRADED):
            return None
        if health.bus_off:
            return self._go(State.FAULT, ErrorCode.CAN_BUS_OFF_RECOVERED)
        code = health.condition()
        if self.state is State.RUNNING:
            if code is not None:
                transition = self._go(State.DEGRADED, code)
                self._bad_streak = 0 if code in NON_ESCALATING else 1
                return transition
            return None
        # DEGRADED
        if code is not None:
            self.cause = code
            self._good_streak = 0
            if code not in NON_ESCALATING:
                self._bad_streak += 1
            if self._bad_streak >= self.config.fault_after:
                return self._go(State.FAULT, code)
            return None
        if not health.frame:
            return None  # a late frame, not yet stale: neither heals nor harms
        # The bad count is not reset by a good frame: a condition that comes and goes
        # (flapping) must escalate too, not hold DEGRADED for ever.
        self._good_streak += 1
        if self._good_streak >= self.config.recovery_frames:
            return self._go(State.RUNNING, ErrorCode.NO_ERROR)
        return None
