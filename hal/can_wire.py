"""The CAN layout to the exoskeleton: the shipped DBC, state and fault codes, and E2E profile 1.

Both sides use this module: `hal.can_link` encodes and protects, the simulated exoskeleton
decodes and checks. The layout itself lives in `sonojoint.dbc` (shipped in the package, so any
CAN tool can read the same file); docs/can.md has it as a table.

E2E is AUTOSAR profile 1, variant 1A (data ID mode BOTH), through the `autosar-e2e` package
(C implementation; its check wants a mutable buffer, so every check copies into a bytearray):
CRC-8 SAE J1850 (polynomial 0x1D) in byte 0, computed with profile 1's start value over the data
ID's low byte, its high byte and bytes 1..7; a 4-bit alive counter 0..14 (15 is never sent) in
the low nibble of byte 1. The data ID of a frame is its own CAN ID, stored in the DBC attribute
`E2EDataID`, so a frame that arrives on another node's ID fails its CRC.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from functools import cache
from importlib import resources
from typing import Any

import cantools
import e2e

DBC_NAME = "sonojoint.dbc"
DBC_NODE = 1  # the node ID the DBC file's frame IDs are written for
DBC_EXO_NODE = 16  # likewise for the exoskeleton's heartbeat

ANGLE_BASE = 0x180  # TPDO1
HEARTBEAT_BASE = 0x700
EMCY_BASE = 0x080

ANGLE = "SonojointAngle"
HEARTBEAT = "SonojointHeartbeat"
EMCY = "SonojointEmcy"
EXO_HEARTBEAT = "ExoHeartbeat"

COUNTER_MODULO = 15  # profile 1: counter values 0..14; 0xF is invalid
HEARTBEAT_PERIOD_S = 0.1

# socketcan error frames (linux/can/error.h): the class bits in the arbitration ID
CAN_ERR_CRTL = 0x00000004  # controller problem; the details in data[1]
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_RESTARTED = 0x00000100
CAN_ERR_CRTL_RX_OVERFLOW = 0x01  # data[1] of a CAN_ERR_CRTL frame: receive buffer overflow


class State(IntEnum):
    """Firmware state, in the angle frame's 4-bit State and the heartbeat byte.

    0x00, 0x04 and 0x05 coincide with CANopen NMT boot-up, stopped and operational, so a generic
    heartbeat consumer reads those right; the other codes are ours.
    """

    BOOT = 0
    READY = 1
    CALIBRATING = 2
    STOPPED = 4
    RUNNING = 5
    DEGRADED = 6
    FAULT = 7


class ErrorCode(IntEnum):
    """EMCY error codes: CiA 301 ranges (0x81xx communication, 0xFFxx device specific)."""

    NO_ERROR = 0x0000  # error reset: sent on leaving DEGRADED or FAULT
    GENERIC = 0x1000
    SOFTWARE = 0x6000  # e.g. the loop's watchdog
    COMMUNICATION = 0x8100
    CAN_OVERRUN = 0x8110  # frames could not be sent (queue full, send timeout)
    CAN_PASSIVE = 0x8120
    HEARTBEAT_CONSUMER = 0x8130  # the exoskeleton's heartbeat stopped
    CAN_BUS_OFF_RECOVERED = 0x8140
    SENSOR_TIMEOUT = 0xFF01  # probe frames stale or missing
    TOO_FEW_POINTS = 0xFF02
    IMAGE_BLANK_OR_FROZEN = 0xFF03
    ANGLE_OUT_OF_RANGE = 0xFF04
    REGISTRATION_FAILED = 0xFF05
    IMAGE_TOO_OLD = 0xFF06  # the loop fell behind: frames older than the age bound
    LOW_QUALITY = 0xFF07  # the frame's quality too low to trust (shadow, lost contact)
    IMAGE_UNEXPECTED = 0xFF08  # not the tissue calibrated on: mirrored, replayed, foreign
    ANGLE_IMPLAUSIBLE = 0xFF09  # an angle step or point motion no wrist makes in one frame
    GEOMETRY_CHANGED = 0xFF0A  # the image size changed mid-stream: the model no longer fits
    NOT_REVERIFIED = 0xFF0B  # after an interruption, the points could not be verified again
    JUMP_HOLD = 0xFF0C  # Valid held off for a while after the stream jumped (a possible replay)


class ErrorRegister(IntFlag):
    """CiA 301 error register (object 0x1001) bits."""

    NONE = 0
    GENERIC = 0x01
    CURRENT = 0x02
    VOLTAGE = 0x04
    TEMPERATURE = 0x08
    COMMUNICATION = 0x10
    DEVICE_PROFILE = 0x20
    MANUFACTURER = 0x80


def _check_node(node_id: int) -> None:
    if not 1 <= node_id <= 127:
        raise ValueError(f"CANopen node IDs are 1..127, got {node_id}")


def angle_id(node_id: int) -> int:
    return ANGLE_BASE + node_id


def heartbeat_id(node_id: int) -> int:
    return HEARTBEAT_BASE + node_id


def emcy_id(node_id: int) -> int:
    return EMCY_BASE + node_id


def angle_data_id(node_id: int) -> int:
    """The E2E data ID of node `node_id`'s angle frame: its CAN ID."""
    return angle_id(node_id)


@cache
def _shipped_database() -> Any:
    text = resources.files("hal").joinpath(DBC_NAME).read_text(encoding="utf-8")
    return cantools.database.load_string(text, database_format="dbc")


def dbc_path() -> str:
    """Where the shipped DBC is, for tools and docs."""
    return str(resources.files("hal").joinpath(DBC_NAME))


def load_database(node_id: int = DBC_NODE, exo_node_id: int = DBC_EXO_NODE) -> Any:
    """The DBC with frame IDs (and the E2E data ID) moved to `node_id` and `exo_node_id`.

    A copy: callers may change it; `as_dbc_string()` on it writes a DBC for that node pair.
    """
    return copy.deepcopy(database(node_id, exo_node_id))


@cache
def database(node_id: int = DBC_NODE, exo_node_id: int = DBC_EXO_NODE) -> Any:
    """Like `load_database`, but one shared instance per node pair: read it, do not change it."""
    _check_node(node_id)
    _check_node(exo_node_id)
    db = copy.deepcopy(_shipped_database())
    for msg in db.messages:
        if msg.name == EXO_HEARTBEAT:
            msg.frame_id = msg.frame_id - DBC_EXO_NODE + exo_node_id
        else:
            msg.frame_id = msg.frame_id - DBC_NODE + node_id
    db.get_message_by_name(ANGLE).dbc.attributes["E2EDataID"].value = angle_data_id(node_id)
    db.refresh()
    return db


def e2e_data_id(message: Any) -> int:
    """The `E2EDataID` attribute of a DBC message."""
    return int(message.dbc.attributes["E2EDataID"].value)


def e2e_protect(data: bytearray, data_id: int, counter: int) -> None:
    """Write `counter` into byte 1's low nibble and the profile 1 CRC into byte 0, in place."""
    if not 0 <= counter < COUNTER_MODULO:
        raise ValueError(f"profile 1 counters are 0..14, got {counter}")
    data[1] = (data[1] & 0xF0) | counter
    e2e.p01.e2e_p01_protect(data, data_id, increment_counter=False)


def e2e_check(data: bytes | bytearray, data_id: int) -> bool:
    """True if byte 0 is the profile 1 CRC of `data` under `data_id` and the counter is not 15.

    (autosar-e2e's check refuses counter 15 whatever the CRC; the counter's sequence is not
    judged here: that needs the receiver's state.)
    """
    return bool(e2e.p01.e2e_p01_check(bytearray(data), data_id))


def e2e_counter(data: bytes | bytearray) -> int:
    return data[1] & 0x0F


@dataclass(frozen=True, slots=True)
class AngleFlags:
    valid: bool
    calibrated: bool = True
    sensor_timeout: bool = False
    out_of_range: bool = False


@dataclass(frozen=True, slots=True)
class AngleReport:
    """What one angle frame says (before E2E): the payload the firmware hands to the link."""

    state: State
    angle_deg: float
    velocity_deg_s: float
    quality: float
    flags: AngleFlags


ANGLE_LIMIT_DEG = 327.67
VELOCITY_LIMIT_DEG_S = 3276.7


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def angle_signals(report: AngleReport, counter: int) -> dict[str, float | int]:
    """DBC signal values for `report`, made encodable: never an EncodeError from range or NaN.

    An angle that is not finite, or beyond the int16 range, is sent as not valid and out of range
    (clamped, or 0 for NaN): the receiver is told the truth rather than the link failing. A
    non-finite velocity or quality is sent as 0 (the angle's validity is what matters).
    """
    flags = report.flags
    valid, out_of_range = flags.valid, flags.out_of_range
    angle = report.angle_deg
    if not math.isfinite(angle):
        angle, valid, out_of_range = 0.0, False, True
    elif abs(angle) > ANGLE_LIMIT_DEG:
        angle = _clamp(angle, -ANGLE_LIMIT_DEG, ANGLE_LIMIT_DEG)
        valid, out_of_range = False, True
    vel = report.velocity_deg_s
    vel = _clamp(vel, -VELOCITY_LIMIT_DEG_S, VELOCITY_LIMIT_DEG_S) if math.isfinite(vel) else 0.0
    q = report.quality
    q = _clamp(q, 0.0, 1.0) if math.isfinite(q) else 0.0
    return {
        "E2E_CRC": 0,
        "E2E_Counter": counter,
        "State": int(report.state),
        "FlexionAngle": angle,
        "AngularVelocity": vel,
        "Quality": q,
        "Valid": int(valid),
        "Calibrated": int(flags.calibrated),
        "SensorTimeout": int(flags.sensor_timeout),
        "OutOfRange": int(out_of_range),
    }


def report_from_signals(sig: dict[str, Any]) -> AngleReport:
    """The inverse of `angle_signals` on a decoded frame (decode with `decode_choices=False`)."""
    return AngleReport(
        state=State(int(sig["State"])),
        angle_deg=float(sig["FlexionAngle"]),
        velocity_deg_s=float(sig["AngularVelocity"]),
        quality=float(sig["Quality"]),
        flags=AngleFlags(
            valid=bool(sig["Valid"]),
            calibrated=bool(sig["Calibrated"]),
            sensor_timeout=bool(sig["SensorTimeout"]),
            out_of_range=bool(sig["OutOfRange"]),
        ),
    )
