"""Shared pieces of the CAN tests: a private virtual channel, a virtual clock, a reference CRC,
and a udp_multicast bus between processes (or a skip saying why there is none)."""

from __future__ import annotations

import itertools
import os
import socket
import time

import can
import pytest

from hal import can_wire as wire

_ids = itertools.count()


def channel() -> str:
    """A virtual channel no other test uses (virtual buses are shared per process)."""
    return f"test-can-{os.getpid()}-{next(_ids)}"


class Clock:
    """Simulated time: tests move it, the link and the exoskeleton read it."""

    def __init__(self) -> None:
        self.t_s = 0.0

    def s(self) -> float:
        return self.t_s

    def ns(self) -> int:
        return round(self.t_s * 1e9)


def virtual(ch: str) -> can.BusABC:
    return can.Bus(interface="virtual", channel=ch)


GROUP = "239.74.163.2"  # python-can's default IPv4 group for udp_multicast


def free_udp_port() -> int:
    """A port of the test's own: the socket binds it on every interface, so the group alone does
    not keep parallel runs on one host apart."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        return int(s.getsockname()[1])


def multicast_bus(port: int) -> can.BusABC:
    """A bus on the group, or a skip saying why (no msgpack, no multicast route here)."""
    try:
        bus = can.Bus(interface="udp_multicast", channel=GROUP, port=port)
    except (can.CanError, OSError, ImportError) as err:
        pytest.skip(f"python-can udp_multicast unavailable here ({err})")
    bus.send(can.Message(arbitration_id=0x7FF, data=b"\x00", is_extended_id=False))
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        msg = bus.recv(0.1)
        if msg is not None and msg.arbitration_id == 0x7FF:
            return bus  # multicast comes back to this host: the other process will hear it
    bus.shutdown()
    pytest.skip("udp_multicast frames do not loop back on this host")


def crc8_j1850(data: bytes, init: int = 0xFF, xor_out: int = 0xFF) -> int:
    """Bit-by-bit CRC-8 SAE J1850 (polynomial 0x1D), written from the definition, to check the
    library against something independent of it."""
    crc = init
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ xor_out


def p01_crc(data: bytes, data_id: int) -> int:
    """Profile 1, data ID mode BOTH: over ID low byte, ID high byte, bytes 1..; profile 1's start
    value and final XOR make it the plain register with init 0x00 and no final XOR."""
    return crc8_j1850(bytes((data_id & 0xFF, data_id >> 8)) + bytes(data[1:]), 0x00, 0x00)


def report(
    angle: float = 10.0, valid: bool = True, state: wire.State = wire.State.RUNNING
) -> wire.AngleReport:
    return wire.AngleReport(state, angle, 0.0, 0.9, wire.AngleFlags(valid=valid))
