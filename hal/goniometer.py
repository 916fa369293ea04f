"""Biometrics goniometer (SG110/A) through our digitiser adapter's serial framing, over pyserial.

The port is anything pyserial opens: a device path (/dev/ttyUSB0, a /dev/pts pty) or a URL
(`loop://`, or a scheme registered through `serial.protocol_handler_packages`). Reading is
pull-based on the caller's thread: no reader thread to leak, and every wait is bounded by the
timeout the caller gives.

An unplugged adapter is recovered inside `read`, as the probe is: the port is opened again
within the caller's timeout, the sensor serial is checked, the rate set and START sent again;
`health.reconnects` counts it, and the samples the adapter numbered while the line was down are
counted as drops from the first SEQ after the re-plug (a DATA frame's, with the device clock
resolving SEQ wraps, or START's ACK's, with the host clock resolving them).

Frames are checked beyond their CRC (`hal.gonio_track`): reserved STATUS bits, SEQ continuity,
device time against the SEQ step, and the angle step against what a wrist can do. A refused
frame is counted by its reason in `health` (a `GoniometerHealth`), never delivered, and never
moves the clock; a new track (after START, a re-plug, or an adapter restart) is taken up only
from a run of `limits.confirm_frames` mutually consistent frames.
"""

from __future__ import annotations

import contextlib
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import serial

from . import gonio_wire as wire
from .calibration import GoniometerCalibration
from .device import AngleSource, ClockNs, DeviceInfo
from .errors import (
    CommandError,
    DeviceDisconnectedError,
    DeviceError,
    DeviceNotFoundError,
    DeviceTimeoutError,
    ProtocolError,
)
from .gonio_track import FrameLimits, FrameTrack, GoniometerHealth
from .types import AngleSample

__all__ = ["FrameLimits", "Goniometer", "GoniometerConfig", "GoniometerHealth"]

_COMMAND_NAMES = {
    wire.CMD_START: "START",
    wire.CMD_STOP: "STOP",
    wire.CMD_SET_RATE: "SET_RATE",
    wire.CMD_INFO: "INFO",
}


@dataclass(frozen=True, slots=True)
class GoniometerConfig:
    port: str
    # 17-byte frames at 1000 Hz need 170 kbit/s of 8N1: 115200 is too slow, 460800 leaves room.
    baudrate: int = 460800
    rate_hz: int = 1000
    command_timeout_s: float = 0.3
    command_retries: int = 3
    poll_s: float = 0.01  # longest single blocking read; bounds how late a timeout is noticed
    calibration: GoniometerCalibration = field(default_factory=GoniometerCalibration)
    limits: FrameLimits = field(default_factory=FrameLimits)  # the checks beyond the CRC


class Goniometer(AngleSource):
    """The driver. Counts CRC errors, resyncs, SEQ gaps and refused frames in `health`."""

    health: GoniometerHealth

    def __init__(self, config: GoniometerConfig, clock_ns: ClockNs = time.monotonic_ns) -> None:
        super().__init__(clock_ns)
        self.health = GoniometerHealth()
        self.config = config
        self.calibration = config.calibration
        self._port: Any = None
        self._decoder = wire.StreamDecoder()
        self._samples: deque[AngleSample] = deque()
        self._acks: dict[int, wire.AckFrame] = {}
        self._infos: dict[int, wire.InfoFrame] = {}
        self._token = 0
        self._bytes_since_frame = 0
        self._info: wire.InfoFrame | None = None
        self._track = FrameTrack(
            self.health,
            lambda ch0, ch1: self.calibration.apply(ch0, ch1),
            self._deliver,
            config.rate_hz,
            config.limits,
        )
        self._lost: str | None = None  # why the port went away, until it is back
        # While a re-plugged adapter is being identified, its DATA waits here: if it turns out
        # to be another sensor, none of it is delivered under this sensor's calibration.
        self._held: list[tuple[wire.DataFrame, int]] | None = None

    # -- life cycle -------------------------------------------------------------------------

    def _open(self) -> None:
        self._lost = None
        self._open_port()
        self._decoder = wire.StreamDecoder()
        try:
            self._info = self._ask_info()
        except Exception:
            self._close_port()
            raise

    def _open_port(self) -> None:
        cfg = self.config
        try:
            self._port = serial.serial_for_url(
                cfg.port, baudrate=cfg.baudrate, timeout=cfg.poll_s, write_timeout=1.0
            )
        except (serial.SerialException, ValueError, OSError) as err:
            raise DeviceNotFoundError(f"cannot open goniometer port {cfg.port}: {err}") from err

    def _close_port(self) -> None:
        with contextlib.suppress(serial.SerialException, OSError):
            self._port.close()

    def _ask_info(self) -> wire.InfoFrame:
        ack = self._command(wire.CMD_INFO)
        return self._wait_for_info(ack.token)

    def _close(self) -> None:
        self._close_port()

    @property
    def rate_hz(self) -> int:
        """The sample rate the adapter applied (SET_RATE's ACK), or the configured one before."""
        return round(self._track.rate_hz)

    def _start(self) -> None:
        self._track.rate_hz = self._command(wire.CMD_SET_RATE, self.config.rate_hz).value
        self._command(wire.CMD_START)

    def _stop(self) -> None:
        if self._lost is None:  # an adapter that is gone cannot be told to stop
            self._command(wire.CMD_STOP)

    def _on_ack(self, ack: wire.AckFrame, now_ns: int) -> None:
        # Handled in stream order, before any data frame that follows the ACK on the line.
        if ack.result == wire.RESULT_OK and ack.command == wire.CMD_START:
            # START's ACK carries the SEQ of the first frame: even the first frames lost count
            # (and, after a re-plug with no DATA before it, it ends the outage).
            self._track.started(ack.value, now_ns)
        elif ack.result == wire.RESULT_OK and ack.command == wire.CMD_STOP:
            # STOP's ACK carries the SEQ the next frame would have had: frames lost at the very
            # end, with no later frame to reveal the gap, are counted too.
            self._track.stopped(ack.value)
        self._acks[ack.token] = ack

    def info(self) -> DeviceInfo:
        i = self._info
        return DeviceInfo(
            kind=self.kind,
            model="SG110/A via sonojoint adapter",
            serial=i.serial if i else "",
            firmware=i.firmware if i else "",
            address=self.config.port,
            settings={"rate_hz": float(self.rate_hz), "baudrate": float(self.config.baudrate)},
        )

    # -- reading ----------------------------------------------------------------------------

    def _read(self, timeout_s: float) -> AngleSample:
        deadline = time.monotonic() + timeout_s
        while not self._samples:
            if time.monotonic() >= deadline:
                self.health.timeouts += 1
                if self._lost is not None:
                    raise DeviceDisconnectedError(
                        f"goniometer on {self.config.port} went away ({self._lost}) and did not "
                        f"come back within {timeout_s:.2g} s: check the cable (read again to "
                        "keep waiting)"
                    )
                self._raise_nothing_within(timeout_s, "samples")
            if self._lost is not None:
                self._reconnect(deadline)
                continue
            try:
                self._pump()
            except DeviceDisconnectedError:
                continue  # `_lost` is set: look for the adapter again until the deadline
        return self._samples.popleft()

    def _reconnect(self, deadline: float) -> None:
        """Open the port again until `deadline`; when it answers, resume the stream."""
        while time.monotonic() < deadline:
            try:
                self._open_port()
            except DeviceNotFoundError:
                time.sleep(0.02)
                continue
            self._lost = None
            self._track.resumed()
            self._held = []  # a streaming adapter sends DATA before it answers INFO
            try:
                info = self._ask_info()
                held, self._held = self._held, None
                if self._info is not None and info.serial != self._info.serial:
                    self._lost = f"replaced by sensor {info.serial}"
                    self._close_port()
                    raise DeviceError(
                        f"goniometer on {self.config.port} came back as sensor {info.serial}, "
                        f"not {self._info.serial}: its calibration does not apply; open it anew"
                    )
                for frame, at_ns in held:
                    self._track.frame(frame, at_ns)  # too late to rescan: a refusal is counted
                self._start()
            except (DeviceDisconnectedError, DeviceTimeoutError, ProtocolError):
                self._lost = self._lost or "it did not answer after re-opening"
                self._close_port()
                time.sleep(0.02)  # it went away again while we set it up
                continue
            finally:
                self._held = None
            self.health.reconnects += 1
            return

    def read_available(self, timeout_s: float) -> list[AngleSample]:
        """Every sample decoded so far (at least one): cheaper than `read` per sample at 1 kHz."""
        first = self.read(timeout_s)
        out = [first, *self._samples]
        self._samples.clear()
        return out

    def _raise_nothing_within(self, timeout_s: float, what: str) -> None:
        port, baud = self.config.port, self.config.baudrate
        if self._bytes_since_frame > 2 * wire.DATA_FRAME_BYTES:
            raise ProtocolError(
                f"goniometer on {port}: {self._bytes_since_frame} bytes arrived at {baud} baud but "
                f"no valid frame in {timeout_s:.2g} s: wrong baud rate, or not our adapter"
            )
        raise DeviceTimeoutError(
            f"goniometer on {port}: no {what} within {timeout_s:.2g} s "
            f"(check power, cable, port and baud rate {baud})"
        )

    def _pump(self) -> None:
        """One bounded read from the port, decoded and dispatched."""
        port = self._port
        try:
            data = port.read(port.in_waiting or 1)
        except (serial.SerialException, OSError) as err:
            self._went_away(err)
            raise DeviceDisconnectedError(
                f"goniometer on {self.config.port} went away ({err}): check the cable"
            ) from err
        if not data:
            return
        now_ns = self._clock_ns()
        dec = self._decoder
        frames_before = dec.frames

        def dispatch(msg: wire.Message) -> bool:
            # In stream order, as the decoder finds each frame: an ACK is handled before the
            # DATA behind it is judged, and a refused DATA frame's bytes are rescanned.
            if isinstance(msg, wire.DataFrame):
                if self._held is None:
                    return self._track.frame(msg, now_ns)
                self._held.append((msg, now_ns))
            elif isinstance(msg, wire.AckFrame):
                self._on_ack(msg, now_ns)
            elif isinstance(msg, wire.InfoFrame):
                self._infos[msg.token] = msg
            return True

        dec.feed(data, dispatch)
        h = self.health
        h.crc_errors, h.resyncs = dec.crc_errors, dec.resyncs
        h.bytes_discarded = dec.bytes_discarded
        h.data_frames, h.rejected_status = dec.data_frames, dec.rejected_status
        if dec.frames > frames_before:
            self._bytes_since_frame = 0
        else:
            self._bytes_since_frame += len(data)

    def _went_away(self, err: Exception) -> None:
        self._lost = str(err) or type(err).__name__
        self._close_port()

    def _deliver(self, f: wire.DataFrame, host_ns: int, t_us: int) -> None:
        """A frame the track accepted (`t_us`: its device time, u32 wraps unwrapped)."""
        angle = self.calibration.apply(f.ch0, f.ch1)
        self._samples.append(
            AngleSample(f.seq, t_us * 1e-6, host_ns, angle, f.status, (f.ch0, f.ch1))
        )

    # -- commands ---------------------------------------------------------------------------

    def _command(self, command: int, arg: int = 0) -> wire.AckFrame:
        """Send a command and wait for its ACK, retrying with a fresh token; returns the ACK."""
        cfg = self.config
        name = _COMMAND_NAMES.get(command, hex(command))
        for _ in range(cfg.command_retries):
            self._token = (self._token + 1) & 0xFF
            token = self._token
            try:
                self._port.write(wire.encode_cmd(command, token, arg))
            except (serial.SerialException, OSError) as err:
                self._went_away(err)
                raise DeviceDisconnectedError(
                    f"goniometer on {cfg.port}: cannot send {name} ({err})"
                ) from err
            deadline = time.monotonic() + cfg.command_timeout_s
            while time.monotonic() < deadline:
                ack = self._acks.pop(token, None)
                if ack is not None:
                    if ack.result != wire.RESULT_OK:
                        raise CommandError(
                            f"goniometer refused {name}({arg}): result code {ack.result}"
                        )
                    return ack
                self._pump()
        self.health.timeouts += 1
        self._raise_nothing_within(cfg.command_timeout_s * cfg.command_retries, f"ACK to {name}")
        raise AssertionError("unreachable")

    def _wait_for_info(self, token: int) -> wire.InfoFrame:
        deadline = time.monotonic() + self.config.command_timeout_s
        while time.monotonic() < deadline:
            info = self._infos.pop(token, None)
            if info is not None:
                return info
            self._pump()
        self._raise_nothing_within(self.config.command_timeout_s, "INFO reply")
        raise AssertionError("unreachable")
