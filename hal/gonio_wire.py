"""The goniometer adapter's serial framing (our own; specified byte by byte in docs/protocols.md).

    A5 5A | LEN u8 | TYPE u8 | BODY (LEN-1 bytes) | CRC-16/CCITT-FALSE u16 LE over LEN..BODY

Both sides use this module: the driver decodes DATA/ACK/INFO and encodes CMD, the simulator the
reverse. The CRC is `binascii.crc_hqx` (CRC-16/CCITT, polynomial 0x1021, no reflection) started
at 0xFFFF, which is exactly CRC-16/CCITT-FALSE; no extra dependency is needed.
"""

from __future__ import annotations

import struct
from binascii import crc_hqx
from collections.abc import Callable
from dataclasses import dataclass

SYNC = b"\xa5\x5a"
MAX_LEN = 64  # longest LEN any frame type uses; larger LEN bytes are garbage, not a frame
OVERHEAD = 5  # sync (2) + LEN (1) + CRC (2)

TYPE_DATA = 0x01
TYPE_CMD = 0x10
TYPE_ACK = 0x11
TYPE_INFO = 0x12

CMD_START = 0x01
CMD_STOP = 0x02
CMD_SET_RATE = 0x03
CMD_INFO = 0x04

RESULT_OK = 0
RESULT_BAD_ARG = 1
RESULT_UNKNOWN = 2

STATUS_CH0_SATURATED = 0x01
STATUS_CH1_SATURATED = 0x02
STATUS_SENSOR_OPEN = 0x04  # the sensor cable is unplugged from the adapter
# Bits 3-7 are reserved and always 0: a DATA frame with any of them set is not a real frame
# (most frames that slipped bytes turn into while still passing the CRC have some set).
STATUS_RESERVED = 0xFF & ~(STATUS_CH0_SATURATED | STATUS_CH1_SATURATED | STATUS_SENSOR_OPEN)

_DATA = struct.Struct("<HIhhB")  # seq, t_us, ch0, ch1, status
_CMD = struct.Struct("<BBI")  # command, token, argument
_ACK = struct.Struct("<BBBI")  # command, token, result, value
_INFO = struct.Struct("<BBH16s8s")  # token, protocol version, rate Hz, serial, firmware
_CRC = struct.Struct("<H")

DATA_FRAME_BYTES = OVERHEAD + 1 + _DATA.size  # 17
PROTOCOL_VERSION = 1


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE (check value of b"123456789" is 0x29B1)."""
    return crc_hqx(data, 0xFFFF)


def _frame(type_: int, body: bytes) -> bytes:
    head = bytes((len(body) + 1, type_)) + body
    return SYNC + head + _CRC.pack(crc16(head))


def encode_data(seq: int, t_us: int, ch0: int, ch1: int, status: int = 0) -> bytes:
    return _frame(TYPE_DATA, _DATA.pack(seq & 0xFFFF, t_us & 0xFFFFFFFF, ch0, ch1, status))


def encode_cmd(command: int, token: int, arg: int = 0) -> bytes:
    return _frame(TYPE_CMD, _CMD.pack(command, token & 0xFF, arg))


def encode_ack(command: int, token: int, result: int, value: int = 0) -> bytes:
    return _frame(TYPE_ACK, _ACK.pack(command, token & 0xFF, result, value))


def encode_info(token: int, rate_hz: int, serial: str, firmware: str) -> bytes:
    body = _INFO.pack(
        token & 0xFF, PROTOCOL_VERSION, rate_hz, serial.encode()[:16], firmware.encode()[:8]
    )
    return _frame(TYPE_INFO, body)


@dataclass(frozen=True, slots=True)
class DataFrame:
    seq: int
    t_us: int
    ch0: int
    ch1: int
    status: int


@dataclass(frozen=True, slots=True)
class CmdFrame:
    command: int
    token: int
    arg: int


@dataclass(frozen=True, slots=True)
class AckFrame:
    command: int
    token: int
    result: int
    value: int


@dataclass(frozen=True, slots=True)
class InfoFrame:
    token: int
    protocol: int
    rate_hz: int
    serial: str
    firmware: str


Message = DataFrame | CmdFrame | AckFrame | InfoFrame

# Expected LEN per type: a frame whose LEN disagrees is rejected before its CRC is even checked.
_BODY = {TYPE_DATA: _DATA, TYPE_CMD: _CMD, TYPE_ACK: _ACK, TYPE_INFO: _INFO}


def _parse(type_: int, buf: bytearray, at: int) -> Message | None:
    if type_ == TYPE_DATA:
        return DataFrame(*_DATA.unpack_from(buf, at))
    if type_ == TYPE_ACK:
        return AckFrame(*_ACK.unpack_from(buf, at))
    if type_ == TYPE_CMD:
        return CmdFrame(*_CMD.unpack_from(buf, at))
    if type_ == TYPE_INFO:
        token, proto, rate, serial, fw = _INFO.unpack_from(buf, at)
        text = [b.rstrip(b"\0").decode("ascii", "replace") for b in (serial, fw)]
        return InfoFrame(token, proto, rate, text[0], text[1])
    return None


Accept = Callable[[Message], bool]
"""The caller's verdict on a frame that passed the CRC: False refuses it (see `feed`)."""


class StreamDecoder:
    """Finds frames in a byte stream that may hold garbage, lost bytes and corrupt frames.

    On a bad LEN or CRC it drops one byte and rescans, so a valid frame that starts inside the
    rejected bytes is still found. A frame that passes the CRC but is still refused (reserved
    STATUS bits set, or the caller's `accept` says no) is treated the same way: it is most
    likely a window over shifted bytes, and the real frame may begin inside it. Memory is
    bounded: at most one incomplete frame (<= 69 bytes) is kept between calls to `feed`.

    Counters: `frames` messages returned (or accepted); `data_frames` DATA frames that passed
    the CRC, refused or not; `rejected_status` DATA frames refused for reserved STATUS bits;
    `refused` frames the caller's `accept` refused.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.frames = 0
        self.crc_errors = 0
        self.resyncs = 0
        self.bytes_discarded = 0
        self.data_frames = 0
        self.rejected_status = 0
        self.refused = 0

    @property
    def pending_bytes(self) -> int:
        return len(self._buf)

    def feed(
        self, data: bytes | bytearray | memoryview, accept: Accept | None = None
    ) -> list[Message]:
        """Decode what `data` completes; returns the frames found, in stream order.

        `accept`, if given, is called with each frame as it is found (so a caller can act on an
        ACK before judging the DATA that follows it); a frame it refuses is not returned and
        its bytes are rescanned from the second one on.
        """
        buf = self._buf
        buf += data
        out: list[Message] = []
        pos = 0
        n = len(buf)
        while True:
            start = buf.find(SYNC, pos)
            if start < 0:
                # Keep a trailing A5: it may be the first half of the next sync.
                keep = n - 1 if n > pos and buf[n - 1] == SYNC[0] else n
                self._discard(keep - pos)
                pos = keep
                break
            if start > pos:
                self._discard(start - pos)
            pos = start
            if n - pos < 4:
                break
            length = buf[pos + 2]
            type_ = buf[pos + 3]
            body = _BODY.get(type_)
            if body is None or length != body.size + 1:
                self._discard(1)
                pos += 1
                continue
            end = pos + 3 + length
            if n < end + 2:
                break
            (crc,) = _CRC.unpack_from(buf, end)
            if crc_hqx(memoryview(buf)[pos + 2 : end], 0xFFFF) != crc:
                self.crc_errors += 1
                self._discard(1)
                pos += 1
                continue
            msg = _parse(type_, buf, pos + 4)
            if isinstance(msg, DataFrame):
                self.data_frames += 1
                if msg.status & STATUS_RESERVED:
                    self.rejected_status += 1
                    msg = None
            if msg is not None and accept is not None and not accept(msg):
                self.refused += 1
                msg = None
            if msg is None:  # passed the CRC, yet not a frame to trust: look inside it
                self._discard(1)
                pos += 1
                continue
            out.append(msg)
            self.frames += 1
            pos = end + 2
        del buf[:pos]
        return out

    def _discard(self, count: int) -> None:
        if count > 0:
            self.resyncs += 1
            self.bytes_discarded += count
