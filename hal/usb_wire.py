"""The USB bridge protocol (our own; specified byte by byte in docs/protocols.md).

Telemed's wire protocol is not public, so the driver speaks this protocol to a bridge (a small
host running Telemed's SDK, or a future open device) and to our simulator. Everything is
little-endian. Both sides import this module: the driver decodes frames and encodes requests,
the simulator the reverse.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

import numpy as np
from crc32c import crc32c

from .types import GreyImage

# The integrity check of headers and payloads: CRC-32C (Castagnoli), SSE4.2/ARMv8 CRC
# instructions. Bound here, not imported under this name, so that it is exported (mypy).
checksum = crc32c

# -- USB layout ------------------------------------------------------------------------------
INTERFACE_CLASS = 0xFF  # vendor specific
INTERFACE_SUBCLASS = 0x53  # 'S'
PROTOCOL_VERSION = 2  # 2: CRC-32C instead of CRC-32 (IEEE); GET_INFO and frames carry it
INTERFACE_PROTOCOL = PROTOCOL_VERSION
EP_COMMAND_OUT = 0x01
EP_FRAMES_IN = 0x81
SIM_VID, SIM_PID = 0x1209, 0x0001  # pid.codes test IDs: the simulator only, never real hardware

# -- vendor control requests -----------------------------------------------------------------
RT_VENDOR_IN = 0xC0  # device-to-host | vendor | device
RT_VENDOR_OUT = 0x40  # host-to-device | vendor | device
REQ_GET_INFO = 0x01
REQ_SET_PARAM = 0x10
REQ_GET_PARAM = 0x11
REQ_GET_FREQUENCIES = 0x12
REQ_GET_STATUS = 0x13

# Parameter ids (wValue). Values travel as i32 in thousandths of the unit in the name.
PARAMS: dict[str, int] = {
    "depth_mm": 1,
    "gain_pct": 2,
    "power_db": 3,
    "frequency_mhz": 4,
    "dynamic_range_db": 5,
    "focus_mm": 6,
}
PARAM_NAMES = {v: k for k, v in PARAMS.items()}
PARAM_VALUE = struct.Struct("<i")
INFO = struct.Struct("<H16s16s16sHH")  # protocol, serial, firmware, probe model, width, height
STATUS = struct.Struct("<BxxxIII")  # streaming, next SEQ, settings generation, device drops
MAX_FREQUENCIES = 15  # GET_FREQUENCIES: u8 count, then count x u32 kHz (61 bytes at most)

# -- bulk OUT commands -----------------------------------------------------------------------
COMMAND = struct.Struct("<3sBI")  # b"SJC", command, argument
COMMAND_MAGIC = b"SJC"
CMD_START = 0x01
CMD_STOP = 0x02

# -- bulk IN frames --------------------------------------------------------------------------
FRAME_MAGIC = b"SJUF"
FRAME_VERSION = PROTOCOL_VERSION
_HEAD = struct.Struct("<4sHHIQHHBBHffIII12x")  # 60 bytes, then u32 header CRC
_HEAD_CRC = struct.Struct("<I")
HEADER_BYTES = _HEAD.size + _HEAD_CRC.size  # 64


def to_milli(value: float) -> int:
    return round(value * 1000.0)


def from_milli(raw: int) -> float:
    return raw / 1000.0


def encode_command(command: int, arg: int = 0) -> bytes:
    return COMMAND.pack(COMMAND_MAGIC, command, arg)


class FrameHeader(NamedTuple):
    """A frame's header fields (a named tuple: built once per frame, three times cheaper than a
    frozen dataclass, which matters in a decoder held to 3x a bare copy)."""

    seq: int
    device_time_us: int
    width: int
    height: int
    flags: int
    mm_per_px_x: float
    mm_per_px_y: float
    settings_gen: int


def encode_frame(h: FrameHeader, pixels: bytes | memoryview) -> bytes:
    payload = bytes(pixels)
    head = _HEAD.pack(
        FRAME_MAGIC, FRAME_VERSION, HEADER_BYTES, h.seq & 0xFFFFFFFF, h.device_time_us,
        h.width, h.height, 8, h.flags, 0, h.mm_per_px_x, h.mm_per_px_y, h.settings_gen,
        len(payload), checksum(payload),
    )  # fmt: skip
    return head + _HEAD_CRC.pack(checksum(head)) + payload


class FrameDecoder:
    """Finds frames in one bulk transfer and checks both CRC-32Cs.

    The protocol sends one frame per transfer, so nothing is carried from one transfer to the
    next (memory cannot grow); leading junk is skipped by scanning for the magic, and a frame
    whose header or payload fails its CRC, or is shorter than its header says, is counted and
    skipped. Pixels are copied out, so the caller may reuse its transfer buffer.
    """

    def __init__(self, max_pixels: int = 2048 * 2048) -> None:
        self.max_pixels = max_pixels
        self.frames = 0
        self.crc_errors = 0
        self.truncated = 0
        self.resyncs = 0
        self.bytes_discarded = 0

    def decode(self, data: bytes | bytearray | memoryview) -> list[tuple[FrameHeader, GreyImage]]:
        mv = memoryview(data).cast("B")
        n = len(mv)
        out: list[tuple[FrameHeader, GreyImage]] = []
        pos = 0
        # Fast path: a frame at offset 0 and nothing after it needs no search at all.
        if mv[:4] == FRAME_MAGIC:
            frame = self._try_frame(mv, 0, n)
            if frame is None:
                self._discard(1)  # as in the loop below: drop one byte and search again
                pos = 1
            else:
                pos = HEADER_BYTES + frame[1].size
                if pos == n:
                    return [frame]
                out.append(frame)
        finder = _Finder(mv)
        start = finder.find(pos) if pos < n else -1
        while start >= 0:
            if start > pos:
                self._discard(start - pos)
            pos = start
            frame = self._try_frame(mv, pos, n)
            if frame is None:
                self._discard(1)
                pos += 1
            else:
                out.append(frame)
                pos += HEADER_BYTES + frame[1].size
            start = finder.find(pos) if pos < n else -1
        if pos < n:
            self._discard(n - pos)
        return out

    def _try_frame(self, mv: memoryview, at: int, n: int) -> tuple[FrameHeader, GreyImage] | None:
        if n - at < HEADER_BYTES:
            self.truncated += 1
            return None
        (
            _, version, header_len, seq, t_us, width, height, bits, flags, _, mmx, mmy, gen,
            length, payload_crc,
        ) = _HEAD.unpack_from(mv, at)  # fmt: skip
        (head_crc,) = _HEAD_CRC.unpack_from(mv, at + _HEAD.size)
        if checksum(mv[at : at + _HEAD.size]) != head_crc:
            self.crc_errors += 1
            return None
        if (
            version != FRAME_VERSION
            or header_len != HEADER_BYTES
            or bits != 8
            or length != width * height
            or length > self.max_pixels
        ):
            self.crc_errors += 1  # a header that checks but makes no sense: treat as corrupt
            return None
        begin = at + HEADER_BYTES
        if n - begin < length:
            self.truncated += 1
            return None
        payload = mv[begin : begin + length]
        if checksum(payload) != payload_crc:
            self.crc_errors += 1
            return None
        pixels = np.frombuffer(payload, dtype=np.uint8).reshape(height, width).copy()
        self.frames += 1
        return FrameHeader(seq, t_us, width, height, flags, mmx, mmy, gen), pixels

    def _discard(self, count: int) -> None:
        self.resyncs += 1
        self.bytes_discarded += count


class _Finder:
    """Searches a transfer for the frame magic, making a searchable copy only if it must."""

    def __init__(self, mv: memoryview) -> None:
        self._mv = mv
        obj = mv.obj
        same = isinstance(obj, bytes | bytearray) and len(obj) == mv.nbytes
        self._hay: bytes | bytearray | None = obj if same else None  # type: ignore[assignment]

    def find(self, start: int) -> int:
        if self._hay is None:
            self._hay = self._mv.tobytes()  # a pyusb array buffer: copy once, then search
        return self._hay.find(FRAME_MAGIC, start)
