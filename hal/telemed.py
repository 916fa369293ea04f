"""Telemed probe (ArtUs EXT-1H + LF11-5H60-A3) through our USB bridge protocol, over pyusb.

The device is found by a VID/PID from configuration: Telemed has no entry in usb.ids and we
hard-code none (read them off the bridge with lsusb). The pyusb backend is injectable, so the
same code runs against libusb on a real machine and against `sim_devices.usb_probe` in tests.

Recovery is part of `read`: a stalled endpoint is cleared, and an unplugged device is searched
for again within the caller's timeout; when it is back, the settings are re-applied, streaming
restarts and `health.reconnects` counts it, with no restart of the process.
"""

from __future__ import annotations

import array
import errno
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import usb.core
import usb.util

from . import usb_wire as wire
from .device import ClockNs, DeviceInfo, ProbeSource
from .errors import DeviceDisconnectedError, DeviceError, DeviceNotFoundError, DeviceTimeoutError
from .types import Frame

# errno values with which libusb reports a device that has gone away.
_GONE = {errno.ENODEV, errno.ENOENT, errno.ESHUTDOWN, errno.EIO}


@dataclass(frozen=True, slots=True)
class TelemedConfig:
    vid: int
    pid: int
    serial: str | None = None  # pick one bridge among several
    settings: dict[str, float] = field(default_factory=dict)  # applied at open and reconnect
    transfer_timeout_ms: int = 100  # one bulk read; bounds how late a deadline is noticed
    first_frame_timeout_s: float = 2.0  # "connected but no frames" fails after this
    max_frame_bytes: int = wire.HEADER_BYTES + 1024 * 1024


class TelemedProbe(ProbeSource):
    def __init__(
        self, config: TelemedConfig, backend: Any = None, clock_ns: ClockNs = time.monotonic_ns
    ) -> None:
        super().__init__(clock_ns)
        self.config = config
        self._backend = backend
        self._dev: Any = None
        self._buf = array.array("B", bytes(config.max_frame_bytes))  # reused by every read
        self._decoder = wire.FrameDecoder()
        self._queue: deque[Frame] = deque()
        self._params: dict[str, float] = {}
        self._settings_gen = -1
        self._info: tuple[str, str, str, int, int] = ("", "", "", 0, 0)
        self._last_seq: int | None = None
        self._frames_since_start = 0
        self._lost = False

    @property
    def name(self) -> str:
        return f"USB {self.config.vid:04x}:{self.config.pid:04x}"

    # -- life cycle -------------------------------------------------------------------------

    def _find(self) -> Any:
        cfg = self.config
        match = None if cfg.serial is None else (lambda d: _serial_of(d) == cfg.serial)
        try:
            return usb.core.find(
                idVendor=cfg.vid, idProduct=cfg.pid, backend=self._backend, custom_match=match
            )
        except usb.core.NoBackendError as err:
            raise DeviceNotFoundError(
                "no libusb backend for pyusb: install libusb-1.0 (or inject a backend)"
            ) from err

    def _open(self) -> None:
        dev = self._find()
        if dev is None:
            raise DeviceNotFoundError(
                f"no probe bridge at {self.name}"
                + (f" with serial {self.config.serial}" if self.config.serial else "")
                + ": check the cable, and the VID/PID in the configuration (see lsusb)"
            )
        try:
            self._attach(dev)
        except usb.core.USBError as err:
            raise DeviceError(f"probe bridge at {self.name} cannot be set up: {err}") from err

    def _attach(self, dev: Any) -> None:
        dev.set_configuration()
        usb.util.claim_interface(dev, 0)
        raw = bytes(dev.ctrl_transfer(wire.RT_VENDOR_IN, wire.REQ_GET_INFO, 0, 0, wire.INFO.size))
        version, serial, fw, model, width, height = wire.INFO.unpack(raw)
        if version != wire.PROTOCOL_VERSION:
            usb.util.dispose_resources(dev)
            raise DeviceError(
                f"probe bridge at {self.name} speaks bridge protocol version {version}, this "
                f"driver version {wire.PROTOCOL_VERSION} (docs/protocols.md): update the bridge"
            )
        text = [b.rstrip(b"\0").decode("ascii", "replace") for b in (serial, fw, model)]
        self._info = (text[0], text[1], text[2], width, height)
        self._dev = dev
        for name, value in self.config.settings.items():
            self._set(name, value)
        self._read_params()

    def _close(self) -> None:
        if self._dev is not None:
            usb.util.dispose_resources(self._dev)
            self._dev = None

    def _start(self) -> None:
        self._queue.clear()
        self._last_seq = None
        self._frames_since_start = 0
        self._started_at = time.monotonic()
        self._command(wire.CMD_START)

    def _stop(self) -> None:
        if not self._lost:
            self._command(wire.CMD_STOP)

    def _command(self, command: int) -> None:
        try:
            self._dev.write(wire.EP_COMMAND_OUT, wire.encode_command(command), 1000)
        except usb.core.USBError as err:
            raise DeviceError(f"probe bridge at {self.name}: command failed: {err}") from err

    def info(self) -> DeviceInfo:
        serial, fw, model, w, h = self._info
        settings = {**self._params, "width_px": float(w), "height_px": float(h)}
        return DeviceInfo(self.kind, model, serial, fw, self.name, settings)

    # -- parameters -------------------------------------------------------------------------

    def set_parameter(self, name: str, value: float) -> float:
        if name not in wire.PARAMS:
            raise DeviceError(f"unknown probe parameter {name!r} (known: {', '.join(wire.PARAMS)})")
        try:
            applied = self._set(name, value)
            self._read_params()  # one setting may move another (focus follows depth)
        except usb.core.USBError as err:
            raise DeviceError(f"probe bridge refused {name}={value}: {err}") from err
        return applied

    def _set(self, name: str, value: float) -> float:
        pid = wire.PARAMS[name]
        data = wire.PARAM_VALUE.pack(wire.to_milli(value))
        self._dev.ctrl_transfer(wire.RT_VENDOR_OUT, wire.REQ_SET_PARAM, pid, 0, data)
        return self._get(pid)  # the value actually applied, never the one asked for

    def _get(self, pid: int) -> float:
        raw = bytes(self._dev.ctrl_transfer(wire.RT_VENDOR_IN, wire.REQ_GET_PARAM, pid, 0, 4))
        return wire.from_milli(wire.PARAM_VALUE.unpack(raw)[0])

    def _read_params(self) -> None:
        self._params = {name: self._get(pid) for name, pid in wire.PARAMS.items()}

    def parameters(self) -> dict[str, float]:
        return dict(self._params)

    def frequencies_mhz(self) -> list[float]:
        raw = bytes(self._dev.ctrl_transfer(wire.RT_VENDOR_IN, wire.REQ_GET_FREQUENCIES, 0, 0, 61))
        return [int.from_bytes(raw[1 + 4 * i : 5 + 4 * i], "little") / 1000 for i in range(raw[0])]

    def _status(self) -> tuple[bool, int, int]:
        raw = bytes(self._dev.ctrl_transfer(wire.RT_VENDOR_IN, wire.REQ_GET_STATUS, 0, 0, 16))
        streaming, next_seq, gen, _ = wire.STATUS.unpack(raw)
        return bool(streaming), next_seq, gen

    # -- reading ----------------------------------------------------------------------------

    def _read(self, timeout_s: float) -> Frame:
        deadline = time.monotonic() + timeout_s
        while not self._queue:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.health.timeouts += 1
                self._raise_timeout(timeout_s)
            if self._lost:
                self._reconnect(deadline)
                continue
            self._transfer(max(1, min(self.config.transfer_timeout_ms, int(remaining * 1000))))
        # The newest frame: older ones waiting behind it are stale for a reader that came late.
        while len(self._queue) > 1:
            self._queue.popleft()
            self.health.skipped += 1
        return self._queue.popleft()

    def _raise_timeout(self, timeout_s: float) -> None:
        if self._lost:
            raise DeviceDisconnectedError(
                f"probe bridge at {self.name} is unplugged and did not come back within "
                f"{timeout_s:.2g} s (read again to keep waiting)"
            )
        if self._frames_since_start == 0 and self.config.first_frame_timeout_s <= (
            time.monotonic() - self._started_at
        ):
            raise DeviceTimeoutError(
                f"probe bridge at {self.name} is connected and accepted START but sent no frame "
                f"in {time.monotonic() - self._started_at:.2g} s: check that the bridge's "
                "ultrasound SDK sees the probe (driver and SDK versions must match)"
            )
        raise DeviceTimeoutError(f"probe bridge at {self.name}: no frame within {timeout_s:.2g} s")

    def _transfer(self, timeout_ms: int) -> None:
        try:
            n = self._dev.read(wire.EP_FRAMES_IN, self._buf, timeout_ms)
        except usb.core.USBTimeoutError:
            return
        except usb.core.USBError as err:
            if err.errno == errno.EPIPE:  # the endpoint halted: clear it and carry on
                self.health.stalls += 1
                self._dev.clear_halt(wire.EP_FRAMES_IN)
                return
            if err.errno in _GONE:
                self._lost = True
                usb.util.dispose_resources(self._dev)
                return
            raise DeviceError(f"probe bridge at {self.name}: {err}") from err
        now_ns = self._clock_ns()
        dec = self._decoder
        for header, pixels in dec.decode(memoryview(self._buf)[:n]):
            self._accept(header, pixels, now_ns)
        h = self.health
        h.crc_errors, h.truncated = dec.crc_errors, dec.truncated
        h.resyncs, h.bytes_discarded = dec.resyncs, dec.bytes_discarded

    def _accept(self, header: wire.FrameHeader, pixels: Any, now_ns: int) -> None:
        h = self.health
        if self._last_seq is not None:
            gap = (header.seq - self._last_seq - 1) & 0xFFFFFFFF
            if gap >= 0x80000000:  # SEQ at or behind the last one: a repeat, not a new frame
                h.duplicates += 1
                return
            h.drops += gap
        self._last_seq = header.seq
        if header.settings_gen != self._settings_gen:
            self._settings_gen = header.settings_gen
            self._read_params()  # settings changed on the bridge: frames carry the new ones
        self._frames_since_start += 1
        h.samples += 1
        frame = Frame(
            header.seq, header.device_time_us * 1e-6, now_ns, pixels,
            header.mm_per_px_x, header.mm_per_px_y, self._params,
        )  # fmt: skip
        self._queue.append(frame)

    def _reconnect(self, deadline: float) -> None:
        """Look for the bridge again until `deadline`; resume streaming where it left off."""
        while time.monotonic() < deadline:
            dev = self._find()
            if dev is not None:
                try:
                    self._attach(dev)
                    _, next_seq, _ = self._status()
                    if self._last_seq is not None:
                        # Frames the bridge numbered but we never received (e.g. in flight).
                        gap = (next_seq - self._last_seq - 1) & 0xFFFFFFFF
                        if gap < 0x80000000:
                            self.health.drops += gap
                            self._last_seq = (next_seq - 1) & 0xFFFFFFFF
                        else:  # SEQ went backwards: the bridge rebooted, count from its next
                            self._last_seq = None
                    self._command(wire.CMD_START)
                except (usb.core.USBError, DeviceError):
                    time.sleep(0.02)  # it went away again while we set it up
                    continue
                self._lost = False
                self.health.reconnects += 1
                return
            time.sleep(0.02)


def _serial_of(dev: Any) -> str | None:
    try:
        return str(usb.util.get_string(dev, dev.iSerialNumber))
    except (usb.core.USBError, ValueError):
        return None
