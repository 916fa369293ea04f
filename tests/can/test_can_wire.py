"""The shipped DBC and E2E profile 1: layout, round trip, CRC against an independent reference."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal import can_wire as wire

from .helpers import crc8_j1850, p01_crc

reports = st.builds(
    wire.AngleReport,
    state=st.sampled_from(list(wire.State)),
    angle_deg=st.floats(-327.67, 327.67),
    velocity_deg_s=st.floats(-3276.7, 3276.7),
    quality=st.floats(0.0, 1.0),
    flags=st.builds(wire.AngleFlags, st.booleans(), st.booleans(), st.booleans(), st.booleans()),
)


def _angle_msg(node: int = 1) -> Any:
    return wire.database(node).get_message_by_name(wire.ANGLE)


def test_dbc_is_shipped_and_parses() -> None:
    path = Path(wire.dbc_path())
    assert path.is_file() and path.name == "sonojoint.dbc"
    db = cantools.database.load_file(path)
    assert isinstance(db, cantools.database.can.Database)  # a DBC is a CAN database
    ids = {m.name: m.frame_id for m in db.messages}
    assert ids == {
        wire.ANGLE: 0x181,
        wire.HEARTBEAT: 0x701,
        wire.EMCY: 0x081,
        wire.EXO_HEARTBEAT: 0x710,
    }
    assert db.get_message_by_name(wire.ANGLE).length == 8
    assert db.get_message_by_name(wire.HEARTBEAT).length == 1


def test_node_shift_moves_ids_and_data_id() -> None:
    db = wire.load_database(5, exo_node_id=32)
    ids = {m.name: m.frame_id for m in db.messages}
    assert ids == {
        wire.ANGLE: 0x185,
        wire.HEARTBEAT: 0x705,
        wire.EMCY: 0x085,
        wire.EXO_HEARTBEAT: 0x720,
    }
    assert wire.e2e_data_id(db.get_message_by_name(wire.ANGLE)) == 0x185
    # the shipped file is not changed by a shifted copy, and a shifted copy writes a valid DBC
    assert wire.e2e_data_id(wire.load_database().get_message_by_name(wire.ANGLE)) == 0x181
    again = cantools.database.load_string(db.as_dbc_string(), database_format="dbc")
    assert isinstance(again, cantools.database.can.Database)
    assert again.get_message_by_name(wire.ANGLE).frame_id == 0x185
    with pytest.raises(ValueError):
        wire.load_database(0)


def test_crc_is_sae_j1850_and_profile1_matches_reference() -> None:
    assert crc8_j1850(b"123456789") == 0x4B  # the catalogue check value of CRC-8/SAE-J1850
    data = bytearray(b"\x00\x00\x11\x22\x33\x44\x55\x66")
    wire.e2e_protect(data, 0x181, 5)
    assert data[1] & 0x0F == 5
    assert data[0] == p01_crc(bytes(data), 0x181)
    assert wire.e2e_check(data, 0x181) and not wire.e2e_check(data, 0x182)
    with pytest.raises(ValueError):
        wire.e2e_protect(data, 0x181, 15)


@settings(max_examples=200, deadline=None)
@given(r=reports, counter=st.integers(0, 14))
def test_encode_decode_round_trip(r: wire.AngleReport, counter: int) -> None:
    msg = _angle_msg()
    data = bytearray(msg.encode(wire.angle_signals(r, counter)))
    wire.e2e_protect(data, 0x181, counter)
    assert wire.e2e_check(data, 0x181) and wire.e2e_counter(data) == counter
    back = wire.report_from_signals(msg.decode(bytes(data), decode_choices=False))
    assert back.state == r.state and back.flags == r.flags
    assert abs(back.angle_deg - r.angle_deg) <= 0.005 + 1e-9
    assert abs(back.velocity_deg_s - r.velocity_deg_s) <= 0.05 + 1e-9
    assert abs(back.quality - r.quality) <= 0.002 + 1e-9


@pytest.mark.parametrize("angle", [math.nan, math.inf, 400.0, -1e6])
def test_unencodable_angle_goes_out_as_not_valid(angle: float) -> None:
    r = wire.AngleReport(wire.State.RUNNING, angle, math.nan, 2.0, wire.AngleFlags(valid=True))
    sig = wire.angle_signals(r, 0)
    assert sig["Valid"] == 0 and sig["OutOfRange"] == 1
    assert abs(float(sig["FlexionAngle"])) <= wire.ANGLE_LIMIT_DEG
    _angle_msg().encode(sig)  # no EncodeError


@settings(max_examples=500, deadline=None)
@given(data=st.binary(min_size=8, max_size=8), data_id=st.integers(0, 0xFFFF))
def test_random_frames_pass_e2e_only_with_the_right_crc_and_counter(
    data: bytes, data_id: int
) -> None:
    right = data[0] == p01_crc(data, data_id) and data[1] & 0x0F != 0x0F
    assert wire.e2e_check(data, data_id) == right


@settings(max_examples=300, deadline=None)
@given(r=reports, counter=st.integers(0, 14), bit=st.integers(0, 63))
def test_any_single_bit_flip_is_caught(r: wire.AngleReport, counter: int, bit: int) -> None:
    data = bytearray(_angle_msg().encode(wire.angle_signals(r, counter)))
    wire.e2e_protect(data, 0x181, counter)
    data[bit // 8] ^= 1 << (bit % 8)
    assert not wire.e2e_check(data, 0x181)


def test_bus_load_figures() -> None:
    from bench import bench_can

    assert bench_can.frame_bits(8, stuffing=False) == 111
    assert bench_can.frame_bits(8) == 135 and bench_can.frame_bits(1) == 65
    r = bench_can.run()
    assert r["load_pct_no_stuffing"] == pytest.approx(100 * (63 * 111 + 10 * 55) / 500_000)
    assert r["load_pct_worst_stuffing"] == pytest.approx(100 * (63 * 135 + 10 * 65) / 500_000)
