"""The simulated probe bridge as a pyusb backend: the real driver runs pyusb's own code against it.

`SimProbeBackend` implements `usb.backend.IBackend` like libusb would for one device speaking
docs/protocols.md: descriptors (raising IndexError past the last index, which pyusb relies on to
stop probing), string descriptors, vendor control requests with settings snapped to discrete
tables, bulk OUT commands and one frame per bulk IN transfer. Errors are raised as libusb's
backend raises them: `USBError(message, libusb_code, errno)`, `USBTimeoutError` for timeouts.
Images come from a plain callable `image_at(t_s)` of true time, so one simulated participant
drives both devices (`sim_devices.session`).

The bridge's clock runs from power-up (true time 0, or `epoch_s` on the monotonic clock in real
time) and it images continuously: frame k is taken at k / frame_rate_hz whether or not the host
is streaming, and START resumes at the next frame due. In fast mode each bulk read returns the
next frame at once; given a `SimClock`, the read also moves that virtual host clock to when the
frame would have arrived (its time plus the USB transfer delay), as the goniometer's URL
transport does, so that the drivers of one session share one host time line.
"""

from __future__ import annotations

import errno
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np
import usb.backend
from usb.core import USBError, USBTimeoutError

from hal import usb_wire as wire
from hal.types import GreyImage
from sim_devices.clock import SimClock

ImageFn = Callable[[float], GreyImage]

FAULTS = frozenset({"unplug", "stall", "truncate", "corrupt", "duplicate", "drop", "no_frames"})
FREQUENCIES_MHZ = (5.0, 6.5, 8.0, 10.0, 11.0)  # the LF11-5H60-A3 band, as a discrete table
APERTURE_MM = 60.0  # width of the linear array (the "H60" in its name)
DEFAULT_DEPTH_MM = 40.0  # imaging depth at power-up

# libusb error codes, as libusb1's backend passes them to USBError.
_LIBUSB_IO, _LIBUSB_NO_DEVICE, _LIBUSB_TIMEOUT, _LIBUSB_PIPE, _LIBUSB_OVERFLOW = -1, -4, -7, -9, -8


def _no_device() -> USBError:
    return USBError(
        "No such device (it may have been disconnected)", _LIBUSB_NO_DEVICE, errno.ENODEV
    )


@dataclass(frozen=True, slots=True)
class SimProbeConfig:
    vid: int = wire.SIM_VID
    pid: int = wire.SIM_PID
    serial: str = "SIM-PROBE-0001"
    firmware: str = "bridge-sim-1.0"
    model: str = "LF11-5H60-A3"  # 16 bytes at most on the wire
    frame_rate_hz: float = 63.0
    realtime: bool = False  # False: each bulk read returns the next frame at once
    speed: float = 1.0  # real time only: the bridge's clock runs this many times faster
    # Real time only: frames the bridge holds for a host that reads late. None: all of them (the
    # host then sees every frame, later and later); a number: older ones are overwritten, as in
    # a real bridge's ring buffer, and the host sees the SEQ gap (counted in `overwritten`).
    max_backlog_frames: int | None = None
    faults: frozenset[str] = field(default_factory=frozenset)
    fault_every: int = 10  # frames between two injected faults
    replug_after_s: float = 0.15  # how long an "unplug" lasts (wall clock)
    protocol_version: int = wire.PROTOCOL_VERSION  # what GET_INFO reports (an old bridge: 1)
    seed: int = 0
    # Fast mode with a SimClock: host arrival = frame time + latency + exponential(jitter).
    latency_s: float = 0.002  # about a 100 kB frame over USB 2.0 bulk
    latency_jitter_s: float = 0.0005

    def __post_init__(self) -> None:
        unknown = set(self.faults) - FAULTS
        if unknown:
            raise ValueError(f"unknown probe faults {sorted(unknown)} (known: {sorted(FAULTS)})")
        if not self.speed > 0:
            raise ValueError(f"speed must be > 0 (got {self.speed})")


def _snap(value: float, lo: float, hi: float, step: float) -> float:
    return float(min(hi, max(lo, round((value - lo) / step) * step + lo)))


def snap_parameter(name: str, value: float, depth_mm: float) -> float:
    """The bridge's discrete tables: what a request turns into when applied."""
    if name == "frequency_mhz":
        return min(FREQUENCIES_MHZ, key=lambda f: abs(f - value))
    if name == "depth_mm":
        return _snap(value, 20.0, 150.0, 5.0)
    if name == "gain_pct":
        return _snap(value, 0.0, 100.0, 1.0)
    if name == "power_db":
        return _snap(value, -20.0, 0.0, 1.0)
    if name == "dynamic_range_db":
        return _snap(value, 36.0, 96.0, 4.0)
    return _snap(value, 5.0, depth_mm, 1.0)  # focus_mm: within the image


class SimProbeBackend(usb.backend.IBackend):  # type: ignore[misc]  # pyusb has no type hints
    def __init__(
        self,
        image_at: ImageFn,
        config: SimProbeConfig = SimProbeConfig(),
        clock: SimClock | None = None,
        epoch_s: float | None = None,
    ) -> None:
        self.config = config
        self.clock = clock  # fast mode: the virtual host clock each delivered frame moves on
        self._image_at = image_at
        self._rng = np.random.default_rng(config.seed)
        self._dev_id = SimpleNamespace(name="sim-probe")
        self.params: dict[str, float] = {
            "depth_mm": DEFAULT_DEPTH_MM, "gain_pct": 50.0, "power_db": 0.0, "frequency_mhz": 10.0,
            "dynamic_range_db": 60.0, "focus_mm": 20.0,
        }  # fmt: skip
        self.settings_gen = 0
        self.streaming = False
        self.seq = 0
        self._k = 0  # frame index on the device clock since power-up
        self._epoch = time.monotonic() if epoch_s is None else epoch_s  # real time: true 0
        self._stalled = False
        self._pending: bytes | None = None  # a frame held back by a stall
        self.unplugged_until: float | None = None
        self.sent = 0  # ground truth for tests: frames handed to the host, and faults made
        self.overwritten = 0  # frames lost in the ring buffer to a host that read too late
        self.injected: dict[str, int] = dict.fromkeys(FAULTS, 0)

    # -- plugging -------------------------------------------------------------------------

    @property
    def plugged(self) -> bool:
        if self.unplugged_until is not None and time.monotonic() >= self.unplugged_until:
            self.unplugged_until = None  # re-plugged: the bridge kept power, and its counters
            self.streaming = False
        return self.unplugged_until is None

    def unplug(self, for_s: float | None = None) -> None:
        self.unplugged_until = time.monotonic() + (for_s or self.config.replug_after_s)

    def _check(self) -> None:
        if not self.plugged:
            raise _no_device()

    # -- descriptors ----------------------------------------------------------------------

    def enumerate_devices(self) -> Any:
        if self.plugged:
            yield self._dev_id

    def get_device_descriptor(self, dev: Any) -> Any:
        c = self.config
        return SimpleNamespace(
            bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0,
            bDeviceProtocol=0, bMaxPacketSize0=64, idVendor=c.vid, idProduct=c.pid,
            bcdDevice=0x0100, iManufacturer=1, iProduct=2, iSerialNumber=3, bNumConfigurations=1,
            address=7, bus=1, port_number=2, port_numbers=(2,), speed=3,
        )  # fmt: skip

    def get_configuration_descriptor(self, dev: Any, config: int) -> Any:
        if config != 0:
            raise IndexError("configuration index out of range")
        return SimpleNamespace(
            bLength=9, bDescriptorType=2, wTotalLength=32, bNumInterfaces=1,
            bConfigurationValue=1, iConfiguration=0, bmAttributes=0x80, bMaxPower=250,
            extra_descriptors=[],
        )  # fmt: skip

    def get_interface_descriptor(self, dev: Any, intf: int, alt: int, config: int) -> Any:
        if (intf, alt, config) != (0, 0, 0):
            raise IndexError("interface index out of range")  # pyusb stops probing alts here
        return SimpleNamespace(
            bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0,
            bNumEndpoints=2, bInterfaceClass=wire.INTERFACE_CLASS,
            bInterfaceSubClass=wire.INTERFACE_SUBCLASS, bInterfaceProtocol=wire.INTERFACE_PROTOCOL,
            iInterface=0, extra_descriptors=[],
        )  # fmt: skip

    def get_endpoint_descriptor(self, dev: Any, ep: int, intf: int, alt: int, config: int) -> Any:
        if (intf, alt, config) != (0, 0, 0) or ep not in (0, 1):
            raise IndexError("endpoint index out of range")
        address = (wire.EP_COMMAND_OUT, wire.EP_FRAMES_IN)[ep]
        return SimpleNamespace(
            bLength=7, bDescriptorType=5, bEndpointAddress=address, bmAttributes=0x02,
            wMaxPacketSize=512, bInterval=0, bRefresh=0, bSynchAddress=0, extra_descriptors=[],
        )  # fmt: skip

    # -- handles --------------------------------------------------------------------------

    def open_device(self, dev: Any) -> Any:
        self._check()
        return SimpleNamespace(dev=dev)

    def close_device(self, dev_handle: Any) -> None:
        pass

    def set_configuration(self, dev_handle: Any, config_value: int) -> None:
        self._check()

    def get_configuration(self, dev_handle: Any) -> int:
        self._check()
        return 1

    def set_interface_altsetting(self, dev_handle: Any, intf: int, altsetting: int) -> None:
        self._check()

    def claim_interface(self, dev_handle: Any, intf: int) -> None:
        self._check()

    def release_interface(self, dev_handle: Any, intf: int) -> None:
        self._check()

    def is_kernel_driver_active(self, dev_handle: Any, intf: int) -> bool:
        return False

    def clear_halt(self, dev_handle: Any, ep: int) -> None:
        self._check()
        self._stalled = False

    def reset_device(self, dev_handle: Any) -> None:
        self._check()

    # -- control transfers ----------------------------------------------------------------

    def ctrl_transfer(
        self, dev_handle: Any, bmRequestType: int, bRequest: int, wValue: int, wIndex: int,
        data: Any, timeout: int,
    ) -> int:  # fmt: skip
        self._check()
        if bmRequestType == 0x80 and bRequest == 6 and wValue >> 8 == 3:  # GET_DESCRIPTOR string
            return _put(data, self._string_descriptor(wValue & 0xFF))
        if bmRequestType == wire.RT_VENDOR_IN:
            return _put(data, self._vendor_in(bRequest, wValue))
        if bmRequestType == wire.RT_VENDOR_OUT and bRequest == wire.REQ_SET_PARAM:
            name = wire.PARAM_NAMES.get(wValue)
            if name is None or len(data) != wire.PARAM_VALUE.size:
                raise USBError("Pipe error", _LIBUSB_PIPE, errno.EPIPE)  # a control STALL
            (raw,) = wire.PARAM_VALUE.unpack(bytes(data))
            self.params[name] = snap_parameter(name, wire.from_milli(raw), self.params["depth_mm"])
            if name == "depth_mm":
                self.params["focus_mm"] = min(self.params["focus_mm"], self.params["depth_mm"])
            self.settings_gen += 1
            return len(data)
        raise USBError("Pipe error", _LIBUSB_PIPE, errno.EPIPE)

    def _string_descriptor(self, index: int) -> bytes:
        if index == 0:
            return bytes([4, 3, 0x09, 0x04])  # one language: en-US
        c = self.config
        strings = {1: "sonojoint", 2: f"USB bridge for {c.model}", 3: c.serial}
        text = strings.get(index)
        if text is None:
            raise USBError("Pipe error", _LIBUSB_PIPE, errno.EPIPE)
        body = text.encode("utf-16-le")
        return bytes([2 + len(body), 3]) + body

    def _vendor_in(self, request: int, value: int) -> bytes:
        c = self.config
        if request == wire.REQ_GET_INFO:
            h, w = self._image_at(0.0).shape
            text = (c.serial.encode(), c.firmware.encode(), c.model.encode())
            return wire.INFO.pack(c.protocol_version, *text, w, h)
        if request == wire.REQ_GET_PARAM and value in wire.PARAM_NAMES:
            return wire.PARAM_VALUE.pack(wire.to_milli(self.params[wire.PARAM_NAMES[value]]))
        if request == wire.REQ_GET_FREQUENCIES:
            khz = [round(f * 1000) for f in FREQUENCIES_MHZ]
            return bytes([len(khz)]) + b"".join(int(k).to_bytes(4, "little") for k in khz)
        if request == wire.REQ_GET_STATUS:
            return wire.STATUS.pack(int(self.streaming), self.seq, self.settings_gen, 0)
        raise USBError("Pipe error", _LIBUSB_PIPE, errno.EPIPE)

    # -- bulk transfers -------------------------------------------------------------------

    def bulk_write(self, dev_handle: Any, ep: int, intf: int, data: Any, timeout: int) -> int:
        self._check()
        raw = bytes(data)
        if ep != wire.EP_COMMAND_OUT or len(raw) != wire.COMMAND.size:
            raise USBError("Pipe error", _LIBUSB_PIPE, errno.EPIPE)
        magic, command, _ = wire.COMMAND.unpack(raw)
        if magic == wire.COMMAND_MAGIC and command == wire.CMD_START and not self.streaming:
            self.streaming = True
            if self.config.realtime:  # the frames imaged while stopped were never sent
                now_k = math.ceil(self._true_now() * self.config.frame_rate_hz)
                self._k = max(self._k, now_k)
        elif magic == wire.COMMAND_MAGIC and command == wire.CMD_STOP:
            self.streaming = False
        return len(raw)

    def bulk_read(self, dev_handle: Any, ep: int, intf: int, buff: Any, timeout: int) -> int:
        self._check()
        if ep != wire.EP_FRAMES_IN:
            raise USBError("Pipe error", _LIBUSB_PIPE, errno.EPIPE)
        if self._stalled:
            raise USBError("Pipe error", _LIBUSB_PIPE, errno.EPIPE)  # until the host clears it
        frame, self._pending = self._pending, None
        if frame is None:
            frame = self._next_frame(timeout)
        if frame is None:
            raise USBTimeoutError("Operation timed out", _LIBUSB_TIMEOUT, errno.ETIMEDOUT)
        if len(frame) > len(buff):
            raise USBError("Overflow", _LIBUSB_OVERFLOW, errno.EOVERFLOW)
        memoryview(buff)[: len(frame)] = frame
        return len(frame)

    def _next_frame(self, timeout_ms: int) -> bytes | None:
        c = self.config
        if not self.streaming or "no_frames" in c.faults:
            time.sleep(timeout_ms / 1000.0 if c.realtime else min(timeout_ms / 1000.0, 0.001))
            return None
        if c.realtime and c.max_backlog_frames is not None:
            self._skip_overwritten(c.max_backlog_frames)
        t_s = self._k / c.frame_rate_hz
        if c.realtime and (t_s - self._true_now()) / c.speed > timeout_ms / 1000.0:
            time.sleep(timeout_ms / 1000.0)
            return None
        self._k += 1
        frame = self._render(t_s)  # before waiting: the frame leaves the bridge when it is due
        if c.realtime:
            wait = (t_s - self._true_now()) / c.speed  # true seconds to wall seconds
            if wait > 0:
                time.sleep(wait)
        elif self.clock is not None:
            jitter = float(self._rng.exponential(c.latency_jitter_s))
            self.clock.advance_to(t_s + c.latency_s + jitter)
        return self._apply_faults(frame)

    def _skip_overwritten(self, backlog: int) -> None:
        """Frames imaged more than `backlog` frames ago are gone: they were numbered, not sent."""
        due_k = math.floor(self._true_now() * self.config.frame_rate_hz)
        lost = due_k - backlog - self._k
        if lost > 0:
            self._k += lost
            self.seq = (self.seq + lost) & 0xFFFFFFFF
            self.overwritten += lost

    def imaged_at_s(self, device_time_s: float) -> float:
        """Real time: when (`time.monotonic`, s) the frame stamped `device_time_s` was imaged.
        The truth against which a test measures the age the host estimates."""
        return self._epoch + device_time_s / self.config.speed

    def _true_now(self) -> float:
        """Real time: true seconds since power-up, `speed` times the wall clock's."""
        return (time.monotonic() - self._epoch) * self.config.speed

    def _render(self, t_s: float) -> bytes:
        pixels = np.ascontiguousarray(self._image_at(t_s), dtype=np.uint8)
        h, w = pixels.shape
        header = wire.FrameHeader(
            seq=self.seq, device_time_us=round(t_s * 1e6), width=w, height=h, flags=0,
            mm_per_px_x=APERTURE_MM / w, mm_per_px_y=self.params["depth_mm"] / h,
            settings_gen=self.settings_gen,
        )  # fmt: skip
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        self.sent += 1
        return wire.encode_frame(header, pixels.tobytes())

    def _apply_faults(self, frame: bytes) -> bytes:
        c = self.config
        if not c.faults or self.sent % c.fault_every:
            return frame
        if "unplug" in c.faults:
            self.injected["unplug"] += 1
            self.unplug()
            raise _no_device()  # the frame in flight is lost; GET_STATUS will say so
        if "stall" in c.faults:
            self.injected["stall"] += 1
            self._stalled = True
            self._pending = frame  # the bridge keeps it and sends it once the halt is cleared
            raise USBError("Pipe error", _LIBUSB_PIPE, errno.EPIPE)
        if "drop" in c.faults:  # lost inside the bridge: the next SEQ shows the gap
            self.injected["drop"] += 1
            return self._render((self._k - 0.5) / c.frame_rate_hz)
        if "duplicate" in c.faults:
            self.injected["duplicate"] += 1
            self._pending = frame
            return frame
        if "truncate" in c.faults:
            self.injected["truncate"] += 1
            return frame[: len(frame) // 2]
        if "corrupt" in c.faults:
            self.injected["corrupt"] += 1
            i = wire.HEADER_BYTES + int(self._rng.integers(0, len(frame) - wire.HEADER_BYTES))
            return frame[:i] + bytes([frame[i] ^ 0x10]) + frame[i + 1 :]
        return frame


def _put(buff: Any, data: bytes) -> int:
    """Copy an IN reply into pyusb's buffer, as libusb does (short replies are fine)."""
    n = min(len(buff), len(data))
    memoryview(buff)[:n] = data[:n]
    return n
