"""The simulated goniometer adapter: the far side of the serial line.

`GoniometerSimCore` is the adapter's firmware: it answers commands, samples the wrist angle on
its own (possibly drifting) clock, turns degrees into raw counts through a sensor model with
zero offset, gain error and crosstalk, and injects faults by name. Two transports carry its
bytes: a pty (`PtyGoniometer`, the driver opens a real /dev/pts path) and a pyserial URL
(`simgonio://NAME`, see `sim_devices.serial_handlers`). Both take the angle as a plain callable
of true time, so one simulated participant can drive the probe and the goniometer alike
(`sim_devices.session`). The callable is vectorised: it gets every sample time of a chunk at
once (a 1-d array) and returns one angle per time, or one angle for all.
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import os
import select
import sys
import termios
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import serial

from hal import gonio_wire as wire
from hal.calibration import GoniometerCalibration
from hal.lifecycle import Closeable
from sim_devices.clock import SimClock

FloatArray = npt.NDArray[np.float64]
AngleFn = Callable[[FloatArray], "npt.ArrayLike"]
Tamper = Callable[[int, bytes], bytes]
"""A test's hand on the line: (index of the DATA frame since power-up, its bytes) -> the bytes
to send instead (damaged, forged, with extra frames, or none)."""

FAULTS = frozenset({"garbage", "drop_bytes", "corrupt", "wrong_baud", "unplug", "clock_drift"})
DRIFT_PPM = 50.0  # what the "clock_drift" fault uses unless the config says otherwise
DRIFT_OFFSET_S = 2.5
_LOOKAHEAD = 64  # samples whose counts are computed ahead in one call


@dataclass(frozen=True, slots=True)
class SimGoniometerConfig:
    serial: str = "SG110A-SIM-0001"
    firmware: str = "sim-1.0"
    baudrate: int = 460800
    rate_hz: int = 1000
    clock_ppm: float = 0.0  # the device clock runs this many parts per million fast
    clock_offset_s: float = 0.0  # the device clock's reading at true time 0
    zero_counts: tuple[int, int] = (150, -80)
    deg_per_count: tuple[float, float] = (0.0098, 0.0103)
    crosstalk: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 0.03), (-0.04, 1.0))
    streaming_at_power_on: bool = False
    first_seq: int = 0
    faults: frozenset[str] = field(default_factory=frozenset)
    fault_every: int = 50  # data frames between two injected faults
    seed: int = 0
    # How the URL transport delivers bytes in fast mode: USB-serial adapters hand over chunks
    # (their latency timer), each some time after its last sample was taken.
    chunk_s: float = 0.004
    latency_s: float = 0.001
    latency_jitter_s: float = 0.002

    def __post_init__(self) -> None:
        unknown = set(self.faults) - FAULTS
        if unknown:
            raise ValueError(f"unknown faults {sorted(unknown)} (known: {sorted(FAULTS)})")


class GoniometerSimCore:
    """Adapter firmware. Not thread-safe: each transport calls it from one thread."""

    def __init__(
        self,
        config: SimGoniometerConfig = SimGoniometerConfig(),
        angle_at: AngleFn = lambda t: 0.0,
        ch1_at: AngleFn = lambda t: 0.0,
        clock: SimClock | None = None,
    ) -> None:
        self.config = config
        self._angle_at = angle_at
        self._ch1_at = ch1_at
        drift = "clock_drift" in config.faults
        self.clock_ppm = config.clock_ppm or (DRIFT_PPM if drift else 0.0)
        self.clock_offset_s = config.clock_offset_s or (DRIFT_OFFSET_S if drift else 0.0)
        self.rate_hz = config.rate_hz
        self.streaming = False
        self._rng = np.random.default_rng(config.seed)
        self._rx = wire.StreamDecoder()
        self._tx = bytearray()
        self._seq = config.first_seq & 0xFFFF
        self._k = 0
        self._t_dev0 = 0.0
        self._ahead: npt.NDArray[np.int64] | None = None  # counts of the next samples
        self._ahead_k0 = 0
        self._sensor = np.linalg.inv(np.diag(config.deg_per_count)) @ np.asarray(config.crosstalk)
        # Ground truth for tests: every frame sent, and every frame a fault destroyed.
        self.sent = 0
        self.destroyed = 0
        self.unplugged = False
        self.lost_unplugged = 0  # frames sampled and numbered while the cable was out, not sent
        self.lost_overrun = 0  # frames overwritten in the FIFO before the host read them
        self._unplug_fault_done = False
        self.power_cycles = 0
        # Applied to every DATA frame after the named faults: crafted frames and fuzzing.
        self.tamper: Tamper | None = None
        # The host clock of the URL transport's fast mode (shared with the probe in a session).
        self.clock = SimClock() if clock is None else clock
        if config.streaming_at_power_on:
            self._begin(0.0)

    def exact_calibration(self) -> GoniometerCalibration:
        """The host calibration that inverts this sensor model exactly (zero, gain, crosstalk).

        What a perfect calibration would find; `GoniometerCalibration.with_zero/with_moves`
        recover it from moves to within the whole-count rounding (tests/hal/test_hal_calibration).
        """
        c = self.config
        m = np.linalg.inv(self._sensor)  # angle = m @ (raw - zero)
        gain = np.diag(m)
        ct = m / gain[np.newaxis, :]
        return GoniometerCalibration(
            c.serial,
            (float(c.zero_counts[0]), float(c.zero_counts[1])),
            (float(gain[0]), float(gain[1])),
            ((float(ct[0, 0]), float(ct[0, 1])), (float(ct[1, 0]), float(ct[1, 1]))),
        )

    # -- clocks -----------------------------------------------------------------------------

    def device_time(self, true_s: float) -> float:
        return self.clock_offset_s + true_s * (1.0 + self.clock_ppm * 1e-6)

    def true_time(self, device_s: float) -> float:
        return (device_s - self.clock_offset_s) / (1.0 + self.clock_ppm * 1e-6)

    def next_sample_true_s(self) -> float | None:
        if not self.streaming:
            return None
        return self.true_time(self._t_dev0 + self._k / self.rate_hz)

    # -- host to device ---------------------------------------------------------------------

    def receive(self, data: bytes, host_baud: int, now_true_s: float) -> None:
        if self.unplugged or host_baud != self.config.baudrate:
            return  # at the wrong baud rate the adapter's UART sees framing errors, not commands
        for msg in self._rx.feed(data):
            if isinstance(msg, wire.CmdFrame):
                self._execute(msg, now_true_s)

    def _execute(self, cmd: wire.CmdFrame, now_true_s: float) -> None:
        result, value = wire.RESULT_OK, 0
        if cmd.command == wire.CMD_START:
            if not self.streaming:
                self._begin(now_true_s)
            value = self._seq  # the SEQ of the first frame to come
        elif cmd.command == wire.CMD_STOP:
            self.streaming = False
            value = self._seq  # the SEQ the next frame would have had
        elif cmd.command == wire.CMD_SET_RATE:
            if 1 <= cmd.arg <= 2000:
                self.rate_hz = cmd.arg
                self._ahead = None
                value = cmd.arg
            else:
                result = wire.RESULT_BAD_ARG
        elif cmd.command != wire.CMD_INFO:
            result = wire.RESULT_UNKNOWN
        self._tx += wire.encode_ack(cmd.command, cmd.token, result, value)
        if cmd.command == wire.CMD_INFO:
            c = self.config
            self._tx += wire.encode_info(cmd.token, self.rate_hz, c.serial, c.firmware)

    def _begin(self, now_true_s: float) -> None:
        self._ahead = None  # a new sample grid
        self.streaming = True
        self._t_dev0 = round(self.device_time(now_true_s) * 1e6) * 1e-6  # the clock ticks in us
        self._k = 0

    # -- device to host ---------------------------------------------------------------------

    def produce(self, until_true_s: float, host_baud: int) -> bytes:
        """Replies, then every data frame sampled at or before `until_true_s`, faults applied."""
        if self.unplugged:
            return b""
        out = self._tx
        self._tx = bytearray()
        while self.streaming:
            batch = self._due(until_true_s)
            if batch is None:
                break
            t_true, t_dev = batch
            counts = self._counts(self._k, t_true)
            for k in range(len(t_true)):
                self._k += 1
                frame = self._apply_faults(self._encode(float(t_dev[k]), counts[k]))
                out += frame if self.tamper is None else self.tamper(self.sent - 1, frame)
            if self._unplug_due():
                self._unplug_fault_done = True  # once: after `replug` the line stays up
                self.unplugged = True
                break
        if host_baud != self.config.baudrate:
            return _garble(bytes(out))
        return bytes(out)

    def _due(self, until_true_s: float) -> tuple[FloatArray, FloatArray] | None:
        """True and device times of the next samples taken at or before `until_true_s`.

        At most as many as remain before an "unplug" fault pulls the cable, so that no sample
        is sampled (and numbered) that the host could have received.
        """
        rate = self.rate_hz
        if self.true_time(self._t_dev0 + self._k / rate) > until_true_s:
            return None  # the common case after a chunk, without numpy's overhead
        last = math.floor((self.device_time(until_true_s) - self._t_dev0) * rate) + 1
        n = last - self._k + 1  # one more than the device clock says: the true clock decides
        if "unplug" in self.config.faults and not self._unplug_fault_done:
            n = min(n, max(1, self.config.fault_every - self.sent))
        if n <= 0:
            return None
        k = self._k + np.arange(n)
        t_dev = self._t_dev0 + k / rate
        t_true = self.true_time_of_sample(k)
        keep = int(np.searchsorted(t_true, until_true_s, side="right"))
        if keep == 0:
            return None
        return t_true[:keep], t_dev[:keep]

    def _unplug_due(self) -> bool:
        return (
            "unplug" in self.config.faults
            and not self._unplug_fault_done
            and self.sent >= self.config.fault_every
        )

    def _counts(self, k0: int, t_true: FloatArray) -> npt.NDArray[np.int64]:
        """Raw ADC counts (n, 2) of samples k0, k0 + 1, ... taken at the true times `t_true`.

        The angle callables are pure functions of time, so the counts of the next
        `_LOOKAHEAD` samples are computed in one vectorised call and kept until used: a
        chunk of four samples costs as much as 64 in one call.
        """
        n = len(t_true)
        ahead, a0 = self._ahead, self._ahead_k0
        if ahead is None or k0 < a0 or k0 + n > a0 + len(ahead):
            m = max(n, _LOOKAHEAD)
            t = self.true_time_of_sample(k0 + np.arange(m))  # begins with t_true
            angles = np.empty((2, m))
            angles[0] = np.broadcast_to(np.asarray(self._angle_at(t), dtype=float), (m,))
            angles[1] = np.broadcast_to(np.asarray(self._ch1_at(t), dtype=float), (m,))
            zero = np.asarray(self.config.zero_counts, dtype=float)[:, np.newaxis]
            raw = zero + self._sensor @ angles
            ahead = np.clip(np.rint(raw), -32768, 32767).astype(np.int64).T
            self._ahead, self._ahead_k0 = ahead, k0
            a0 = k0
        counts: npt.NDArray[np.int64] = ahead[k0 - a0 : k0 - a0 + n]
        return counts

    def true_time_of_sample(self, k: npt.NDArray[np.int64]) -> FloatArray:
        """True times of samples number k since START (device clock ticks at rate_hz)."""
        t_dev = self._t_dev0 + k / self.rate_hz
        result: FloatArray = (t_dev - self.clock_offset_s) / (1.0 + self.clock_ppm * 1e-6)
        return result

    def _encode(self, t_dev: float, counts: npt.NDArray[np.int64]) -> bytes:
        ch0, ch1 = int(counts[0]), int(counts[1])
        status = (wire.STATUS_CH0_SATURATED if abs(ch0) >= 32767 else 0) | (
            wire.STATUS_CH1_SATURATED if abs(ch1) >= 32767 else 0
        )
        frame = wire.encode_data(self._seq, round(t_dev * 1e6), ch0, ch1, status)
        self._seq = (self._seq + 1) & 0xFFFF
        self.sent += 1
        return frame

    def _apply_faults(self, frame: bytes) -> bytes:
        faults = self.config.faults
        if not faults or self.sent % self.config.fault_every:
            return frame
        rng = self._rng
        if "garbage" in faults:  # junk between frames: costs resyncs, never a sample
            frame = rng.integers(0, 256, int(rng.integers(1, 24)), dtype=np.uint8).tobytes() + frame
        if "drop_bytes" in faults:
            i = int(rng.integers(0, len(frame)))
            frame = frame[:i] + frame[i + 1 :]
            self.destroyed += 1
        elif "corrupt" in faults:
            i = int(rng.integers(4, len(frame)))  # keep the sync so that the CRC is what catches it
            frame = frame[:i] + bytes([frame[i] ^ (1 << int(rng.integers(0, 8)))]) + frame[i + 1 :]
            self.destroyed += 1
        return frame

    def unplug(self) -> None:
        self.unplugged = True

    def pause_sampling(self) -> None:
        """The adapter stops sampling (a sensor lead out, a brown-out) with the cable in: it
        sends nothing and numbers nothing until `resume_sampling`."""
        self.streaming = False

    def resume_sampling(self, now_true_s: float) -> None:
        """Sampling starts again at `now_true_s`: the SEQ numbers go on, the clock jumped."""
        seq = self._seq
        self._begin(now_true_s)
        self._seq = seq

    def replug(self, now_true_s: float) -> None:
        """Put the cable back at true time `now_true_s`.

        The adapter has its own supply: while the line was down it kept sampling and numbering
        frames that nobody received (`lost_unplugged`), and it is still streaming if it was.
        Replies it had queued for the old connection are gone with it.
        """
        self._tx = bytearray()
        while self.streaming:
            t_dev = self._t_dev0 + self._k / self.rate_hz
            if self.true_time(t_dev) > now_true_s:
                break
            self._k += 1
            self._seq = (self._seq + 1) & 0xFFFF
            self.lost_unplugged += 1
        self.unplugged = False

    def power_cycle(self, now_true_s: float) -> None:
        """The adapter loses power and boots again at true time `now_true_s`.

        SEQ starts over at `first_seq` and the device clock at 0; samples taken but not yet
        sent are gone, as are queued replies. It streams again at once only if it streams at
        power-on (a firmware that does not wait for START), as after a watchdog reset.
        """
        self._tx = bytearray()
        self.clock_offset_s = -now_true_s * (1.0 + self.clock_ppm * 1e-6)
        self._seq = self.config.first_seq & 0xFFFF
        self.rate_hz = self.config.rate_hz
        self.streaming = False
        self._ahead = None
        self.power_cycles += 1
        if self.config.streaming_at_power_on:
            self._begin(now_true_s)

    def overrun(self, until_true_s: float) -> int:
        """Samples taken before `until_true_s` and not yet sent are lost (a FIFO overrun).

        A real adapter's UART FIFO holds a bounded number of frames for a host that reads
        late; older ones are overwritten, numbered but never sent, so the host sees the SEQ
        gap. Returns how many were lost (also counted in `lost_overrun`).
        """
        if not self.streaming:
            return 0
        due = math.floor((self.device_time(until_true_s) - self._t_dev0) * self.rate_hz) + 1
        lost = due - self._k
        if lost <= 0:
            return 0
        self._k += lost
        self._seq = (self._seq + lost) & 0xFFFF
        self.lost_overrun += lost
        return lost

    def delivery_latency_s(self) -> float:
        c = self.config
        return c.latency_s + float(self._rng.exponential(c.latency_jitter_s))


def _garble(data: bytes) -> bytes:
    """What a UART at the wrong speed makes of a byte stream: fewer bytes, none of them right."""
    return bytes((b ^ 0x3C) for i, b in enumerate(data) if i % 3)


# -- transport: a pty pair ------------------------------------------------------------------

# Linux's pty buffer holds 4 KiB for the reader; most of that waiting means the host is not
# reading (what it has read, it reads in far smaller steps than this).
_PTY_FULL_BYTES = 2048

_BAUD_OF_SPEED = {
    getattr(termios, f"B{b}"): b
    for b in (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)
    if hasattr(termios, f"B{b}")
}


class PtyGoniometer(Closeable):
    """The adapter on a pty, in real time: open `path` with pyserial like a real USB-serial port.

    The driver's baud rate is read off the pty's termios (master and slave share them), so a
    wrong baud rate garbles the line here as it would on a real UART. True time is
    `time.monotonic() - epoch_s` (default: now), so a session can give the probe the same epoch;
    `speed` X makes it run X times faster than the wall clock (tests and demos).

    With `max_backlog_samples`, the adapter has a FIFO of that many frames for a host that does
    not read: once the pty's buffer is full (the host is not reading) and the FIFO is too,
    what the adapter samples is lost, numbered but never sent, as in a real adapter's FIFO
    overrun, and the host sees the SEQ gap. A simulator thread that was itself held up (a
    starved process) loses nothing by that: when it runs again, it sends every sample due
    since, late, as an adapter that kept sampling would have.
    """

    def __init__(
        self,
        core: GoniometerSimCore,
        epoch_s: float | None = None,
        speed: float = 1.0,
        max_backlog_samples: int | None = None,
    ) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be > 0 (got {speed})")
        self.core = core
        self.speed = speed
        self.max_backlog_samples = max_backlog_samples
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo or line editing before the driver opens its end
        self.path = os.ttyname(self._slave)
        os.set_blocking(self._master, False)  # what the pty cannot take waits in the FIFO
        self._unsent = bytearray()  # the adapter's FIFO: bytes produced, not yet in the pty
        self._t0 = time.monotonic() if epoch_s is None else epoch_s
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="pty-goniometer", daemon=True)
        self._thread.start()

    def true_now(self) -> float:
        return (time.monotonic() - self._t0) * self.speed

    def _baud(self) -> int:
        return _BAUD_OF_SPEED.get(termios.tcgetattr(self._master)[4], 0)

    def _run(self) -> None:
        while not self._stop.is_set():
            master = self._master
            # Waited for without the lock, so that `stall` and the sampling switches get it.
            ready, _, _ = select.select([master], [], [], 0.002)
            with self._lock:
                if self.core.unplugged:
                    break
                baud = self._baud()
                if ready:
                    self.core.receive(os.read(master, 4096), baud, self.true_now())
                now = self.true_now()
                if self.max_backlog_samples is not None and self._host_not_reading():
                    self.core.overrun(now)  # the FIFO is full: what is sampled now is lost
                self._unsent += self.core.produce(now, baud)
                if self._unsent:
                    with contextlib.suppress(BlockingIOError):  # full: the host has not read
                        del self._unsent[: os.write(master, self._unsent)]
        self._close_master()

    def _host_not_reading(self) -> bool:
        """The pty holds most of what it can (the host has not read it) and the FIFO behind
        it is full: nowhere left for a new sample."""
        assert self.max_backlog_samples is not None
        fifo_full = len(self._unsent) >= self.max_backlog_samples * wire.DATA_FRAME_BYTES
        if not fifo_full:
            return False
        waiting = fcntl.ioctl(self._slave, termios.FIONREAD, b"\0\0\0\0")
        return int.from_bytes(waiting, sys.byteorder) >= _PTY_FULL_BYTES

    def pause_sampling(self) -> None:
        """The adapter stops sampling, cable in (`GoniometerSimCore.pause_sampling`)."""
        with self._lock:
            self.core.pause_sampling()

    def resume_sampling(self) -> None:
        with self._lock:
            self.core.resume_sampling(self.true_now())

    def stall(self, for_s: float) -> None:
        """Hold this simulator's thread for `for_s` of wall time, as a starved process would:
        the adapter keeps its sample clock, and sends what it sampled meanwhile afterwards."""
        with self._lock:
            time.sleep(for_s)

    def unplug(self) -> None:
        """Pull the cable: the driver's next read fails as it does on a vanished tty."""
        self.core.unplug()
        self._thread.join(timeout=1.0)

    def _close_master(self) -> None:
        with self._lock:
            if self._master >= 0:
                os.close(self._master)
                self._master = -1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._close_master()
        if self._slave >= 0:
            os.close(self._slave)
            self._slave = -1


# -- transport: a pyserial URL --------------------------------------------------------------

_HANDLERS = "sim_devices.serial_handlers"
if _HANDLERS not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append(_HANDLERS)

_REGISTRY: dict[str, GoniometerSimCore] = {}


def register(core: GoniometerSimCore, name: str) -> str:
    """Make `core` reachable as `simgonio://NAME`; returns the URL (`?realtime=1` paces it)."""
    _REGISTRY[name] = core
    return f"simgonio://{name}"


def lookup(name: str) -> GoniometerSimCore:
    core = _REGISTRY.get(name)
    if core is None:
        core = GoniometerSimCore()  # an unregistered name is a fresh default adapter
        _REGISTRY[name] = core
    return core
