"""The wizard's CALIBRATING heartbeat, heard by another node on a python-can `virtual` bus.

Waits poll with a generous deadline (a safety net against a hang, never a speed assertion).
"""

from __future__ import annotations

import time

import can
import pytest

from firmware_py.runtime.calibration_heartbeat import CalibrationHeartbeat
from hal import can_wire as wire
from hal.can_wire import State

NODE = 5
DEADLINE_S = 10.0


def heard_states(bus: can.BusABC, until: int) -> list[State]:
    """The node's heartbeat states on `bus`, read until `until` of them arrived (or none for
    0.3 s once `until` is 0: the bus has gone quiet)."""
    db = wire.database(NODE)
    heartbeat = db.get_message_by_name(wire.HEARTBEAT)
    assert heartbeat.frame_id == 0x700 + NODE
    states: list[State] = []
    start = time.monotonic()
    while len(states) < max(until, 1) and time.monotonic() < start + DEADLINE_S:
        msg = bus.recv(timeout=0.3 if until == 0 else 0.1)
        if msg is None:
            if until == 0:
                break
            continue
        if msg.arbitration_id == heartbeat.frame_id:
            states.append(State(heartbeat.decode(msg.data, decode_choices=False)["State"]))
    return states


def state_of(heartbeat: CalibrationHeartbeat) -> State:
    """`heartbeat.state` read afresh: mypy keeps a property narrowed by an earlier `is` check
    through the calls that change it, and would report the next check as non-overlapping."""
    return heartbeat.state


def test_the_node_says_calibrating_until_the_wizard_ends_then_ready_once() -> None:
    channel = "test-calibration-heartbeat"
    with can.Bus(interface="virtual", channel=channel) as exo_side:
        heartbeat = CalibrationHeartbeat(f"virtual:{channel}", NODE)
        heartbeat.start()
        try:
            assert heartbeat.state is State.CALIBRATING
            assert heard_states(exo_side, until=3) == [State.CALIBRATING] * 3
        finally:
            heartbeat.stop()
        after = heard_states(exo_side, until=0)
        # Heartbeats sent before stop() may still be queued; the last one says READY, and
        # nothing follows it (the link is closed).
        assert after and after[-1] is State.READY
        assert set(after[:-1]) <= {State.CALIBRATING}
        assert heard_states(exo_side, until=0) == []
    assert state_of(heartbeat) is State.READY
    assert heartbeat.error is None and heartbeat.send_errors == 0
    assert heartbeat.status.startswith(f"heartbeat READY on virtual:{channel}, node {NODE}")
    heartbeat.stop()  # idempotent


@pytest.mark.parametrize(
    ("spec", "why"),
    [
        ("socketcan:sonojoint-absent0", "cannot open CAN interface socketcan:sonojoint-absent0"),
        ("nonsense:can0", "CAN interface 'nonsense' is unknown"),
    ],
)
def test_a_bus_that_cannot_be_opened_is_reported_not_raised(spec: str, why: str) -> None:
    heartbeat = CalibrationHeartbeat(spec, NODE)
    heartbeat.start()
    assert heartbeat.link is None and heartbeat.state is State.BOOT
    assert heartbeat.status.startswith(f"no heartbeat on {spec}, node {NODE}: ")
    assert why in heartbeat.status
    heartbeat.stop()
