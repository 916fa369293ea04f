"""The CAN link: configuration, sending, heartbeat rate in simulated time, faults detected."""

from __future__ import annotations

import can
import pytest

from hal import can_wire as wire
from hal.can_link import (
    CanBusOffError,
    CanConfig,
    CanConfigError,
    CanInterfaceError,
    CanLink,
    CanSendError,
    LinkStatus,
)
from sim_devices.can_faults import FaultyBus

from .helpers import Clock, channel, report, virtual


def status_of(link: CanLink) -> LinkStatus:
    """`link.status` read afresh: mypy keeps an attribute narrowed by an earlier `is` check
    through the calls that change it, and would report the next check as non-overlapping."""
    return link.status


def test_config_from_spec() -> None:
    assert CanConfig.from_spec("virtual").interface == "virtual"
    c = CanConfig.from_spec("socketcan:can0", node_id=3, bitrate=250_000)
    assert (c.interface, c.channel, c.node_id, c.bitrate) == ("socketcan", "can0", 3, 250_000)
    assert CanConfig.from_spec("pcan:PCAN_USBBUS1").channel == "PCAN_USBBUS1"
    assert CanConfig.from_spec("virtual:bench").channel == "bench"
    for bad in ("nosuchcan:x", "socketcan", "socketcan:", ":x"):
        with pytest.raises(CanConfigError):
            CanConfig.from_spec(bad)
    with pytest.raises(CanConfigError):
        CanConfig(node_id=0)
    with pytest.raises(CanConfigError):
        CanConfig(node_id=16, exo_node_id=16)


def test_unopenable_interface_is_a_typed_error() -> None:
    # no vcan here (and no such channel anywhere): python-can fails, the link says so in one line
    with pytest.raises(CanInterfaceError, match="nonexistent-can9"):
        CanConfig(interface="socketcan", channel="nonexistent-can9").open_bus()
    # A back end whose native library is missing fails however it fails (kvaser: a NameError).
    with pytest.raises(CanInterfaceError, match="kvaser:0"):
        CanConfig.from_spec("kvaser:0").open_bus()


def test_angle_frames_from_a_configured_virtual_bus() -> None:
    ch = channel()
    rx = virtual(ch)
    db = wire.load_database(7)
    msg_def = db.get_message_by_name(wire.ANGLE)
    with CanLink(CanConfig(channel=ch, node_id=7)) as link:
        counters = [link.send_angle(report(angle=i * 0.5)) for i in range(20)]
        frames = [rx.recv(1.0) for _ in range(20)]
    assert not link.is_open
    assert counters == [i % 15 for i in range(20)]
    for i, f in enumerate(frames):
        assert f is not None and f.arbitration_id == 0x187 and f.dlc == 8
        assert wire.e2e_check(f.data, 0x187) and wire.e2e_counter(f.data) == i % 15
        sig = msg_def.decode(bytes(f.data), decode_choices=False)
        assert sig["FlexionAngle"] == pytest.approx(i * 0.5)
    assert link.stats.angle_frames == 20 and link.stats.send_errors == 0
    rx.shutdown()


def _faulty_link() -> tuple[CanLink, FaultyBus, can.BusABC]:
    ch = channel()
    bus = FaultyBus(virtual(ch))
    return CanLink(CanConfig(channel=ch), bus=bus), bus, virtual(ch)


def test_send_timeout_is_raised_counted_and_cleared() -> None:
    link, bus, rx = _faulty_link()
    bus.fail_next = 2
    for _ in range(2):
        with pytest.raises(CanSendError) as e:
            link.send_angle(report())
        assert not isinstance(e.value, CanBusOffError)
    assert link.status is LinkStatus.SEND_FAILING
    assert (link.stats.send_errors, link.stats.send_timeouts) == (2, 2)
    assert link.stats.consecutive_failures == 2 and link.last_error is e.value
    assert link.send_angle(report()) == 2  # counters went on: the receiver sees the gap
    assert status_of(link) is LinkStatus.OK and link.stats.consecutive_failures == 0
    f = rx.recv(1.0)
    assert f is not None and wire.e2e_counter(f.data) == 2
    bus.shutdown()
    rx.shutdown()


@pytest.mark.parametrize("report_state", [True, False])  # PCAN-like state, or socketcan ENETDOWN
def test_bus_off_is_detected_on_send_and_recovery_counted(report_state: bool) -> None:
    link, bus, rx = _faulty_link()
    bus.report_state = report_state
    link.send_angle(report())
    bus.set_bus_off(True)
    for _ in range(3):
        with pytest.raises(CanBusOffError):
            link.send_angle(report())
    with pytest.raises(CanBusOffError):
        link.send_fault(
            wire.ErrorCode.COMMUNICATION, wire.ErrorRegister.COMMUNICATION, wire.State.FAULT
        )
    assert link.status is LinkStatus.BUS_OFF
    assert (link.stats.bus_off_events, link.stats.send_errors) == (1, 4)
    assert link.stats.fault_frames == 0
    bus.set_bus_off(False)
    link.send_angle(report())
    assert status_of(link) is LinkStatus.OK and link.stats.bus_off_recoveries == 1
    bus.shutdown()
    rx.shutdown()


def test_bus_off_error_frame_is_seen_by_poll() -> None:
    link, bus, rx = _faulty_link()
    bus.report_state = False
    clock = Clock()
    link.poll(clock.ns())  # first heartbeat
    bus.set_bus_off(True)
    clock.t_s = 0.01  # heartbeat not due yet: poll only reads the error frame
    link.poll(clock.ns())
    assert link.status is LinkStatus.BUS_OFF and link.stats.error_frames == 1
    clock.t_s = 0.2
    with pytest.raises(CanBusOffError):
        link.poll(clock.ns())
    bus.shutdown()
    rx.shutdown()


def test_heartbeat_is_10_hz_in_simulated_time_with_state() -> None:
    ch = channel()
    rx = virtual(ch)
    clock = Clock()
    link = CanLink(CanConfig(channel=ch), bus=virtual(ch), clock_ns=clock.ns)
    link.state = wire.State.RUNNING
    n_frames = 63 * 10  # 10 s of a 63 Hz loop
    for k in range(n_frames):
        clock.t_s = k / 63
        link.poll()
    beats = []
    while (m := rx.recv(0.0)) is not None:
        if m.arbitration_id == 0x701:
            beats.append(m.data[0])
    assert 99 <= len(beats) <= 101  # 10 Hz over 10 s, phase-dependent by one
    assert set(beats) == {wire.State.RUNNING}
    assert link.stats.heartbeats == len(beats)
    # a 1 s stall of the loop: one heartbeat when it resumes, not a burst of ten
    clock.t_s += 1.0
    link.poll()
    link.poll()
    assert link.stats.heartbeats == len(beats) + 1
    link.bus.shutdown()
    rx.shutdown()


def test_fault_frame_layout() -> None:
    ch = channel()
    rx = virtual(ch)
    link = CanLink(CanConfig(channel=ch, node_id=2), bus=virtual(ch))
    link.send_fault(
        wire.ErrorCode.TOO_FEW_POINTS, wire.ErrorRegister.GENERIC, wire.State.DEGRADED, detail=123
    )
    f = rx.recv(1.0)
    assert f is not None and f.arbitration_id == 0x082 and f.dlc == 8
    assert bytes(f.data) == bytes([0x02, 0xFF, 0x01, 6, 123, 0, 0, 0])
    link.bus.shutdown()
    rx.shutdown()
