"""The CAN link to the exoskeleton: angle frames with E2E, heartbeat, fault frames, over python-can.

The bus comes from configuration (`CanConfig.from_spec("virtual")`, `"socketcan:can0"`, or any
python-can interface as `"INTERFACE:CHANNEL"`), or is handed in (tests wrap it in a fault
injector). Encoding is cantools on the shipped DBC (`hal.can_wire`); E2E profile 1 protects the
angle frame.

Nothing here fails silently. Every send either succeeds or raises a typed error
(`CanSendError`, and its subclass `CanBusOffError` when the controller is bus-off), and the same
event is counted in `stats` and summed up in `status`, so the runtime's state machine can act on
either. Bus-off is recognised three ways, because interfaces report it differently: the bus's
`state` is `BusState.ERROR` (PCAN, Kvaser, ...); a send fails with ENETDOWN (socketcan: the
interface is down while bus-off); an error frame with the bus-off class arrives (socketcan
delivers error frames by default). `status` goes back to OK on the first send that succeeds
with the bus active again, and `stats.bus_off_recoveries` counts that.

Not a `hal.device.Device`: that base class is a *source* of samples (`read()`), and the link is
a sink. It keeps the same shape where it fits: `open`/`close` (idempotent), a context manager,
an injectable clock, plain integer counters.

Heartbeats are sent from `poll(now_ns)`, which the runtime loop calls every iteration (it runs
at the frame rate, or on its read timeouts when frames stop): so a loop that hangs stops its
heartbeat, which is what a heartbeat is for. The link is used from one thread.
"""

from __future__ import annotations

import errno
import time
from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import Any, NoReturn

import can

from . import can_wire as wire
from .device import ClockNs
from .errors import DeviceError, DeviceNotFoundError, InputError
from .lifecycle import Closeable


class CanLinkError(DeviceError):
    """Something is wrong with the CAN link (base class)."""


class CanConfigError(InputError):
    """The CAN configuration cannot be used (unknown interface spec, bad node ID)."""


class CanInterfaceError(DeviceNotFoundError):
    """python-can could not open the configured interface (missing driver, no such channel)."""


class CanSendError(CanLinkError):
    """A frame could not be sent (send timeout, full transmit queue, driver refused it)."""


class CanBusOffError(CanSendError):
    """The CAN controller is bus-off: nothing can be sent until it recovers."""


class LinkStatus(Enum):
    OK = "ok"
    SEND_FAILING = "send_failing"  # the last send failed, the bus is not known to be off
    BUS_OFF = "bus_off"


@dataclass(frozen=True, slots=True)
class CanConfig:
    """Where and how to talk CAN. Defaults fit the simulation (`virtual`)."""

    interface: str = "virtual"
    channel: str = "sonojoint"
    bitrate: int = 500_000  # ignored by virtual and socketcan (socketcan: set with `ip link`)
    node_id: int = 1  # CANopen node ID of the sonojoint node, 1..127
    exo_node_id: int = 16  # the exoskeleton's node ID (its heartbeat is consumed)
    send_timeout_s: float = 0.002  # bounds how long one frame may block the loop
    exo_heartbeat_timeout_s: float = 0.35  # 3.5 heartbeat periods without one: exo silent
    heartbeat_period_s: float = wire.HEARTBEAT_PERIOD_S
    extra: dict[str, Any] = field(default_factory=dict)  # any other python-can Bus keyword

    def __post_init__(self) -> None:
        for name in ("node_id", "exo_node_id"):
            v = getattr(self, name)
            if not 1 <= v <= 127:
                raise CanConfigError(f"CAN {name} must be 1..127 (CANopen node IDs), got {v}")
        if self.node_id == self.exo_node_id:
            raise CanConfigError(f"CAN node_id and exo_node_id are both {self.node_id}")
        if self.bitrate <= 0 or self.heartbeat_period_s <= 0 or self.send_timeout_s < 0:
            raise CanConfigError("CAN bitrate and heartbeat period must be > 0, timeout >= 0")

    @classmethod
    def from_spec(cls, spec: str, **kwargs: Any) -> CanConfig:
        """`virtual`, `virtual:CHANNEL`, `socketcan:CHANNEL` or `INTERFACE:CHANNEL` (python-can).

        Other fields (node_id, bitrate, ...) come as keywords.
        """
        interface, sep, channel = spec.partition(":")
        interface = interface.strip()
        if not interface or (sep and not channel.strip()):
            raise CanConfigError(
                f"CAN spec {spec!r}: expected virtual, virtual:CHANNEL or INTERFACE:CHANNEL"
            )
        if interface not in can.VALID_INTERFACES:
            known = ", ".join(sorted(can.VALID_INTERFACES))
            raise CanConfigError(f"CAN interface {interface!r} is unknown (python-can: {known})")
        if not sep:
            if interface != "virtual":
                raise CanConfigError(f"CAN spec {spec!r}: give the channel, {interface}:CHANNEL")
            return cls(interface=interface, **kwargs)
        return cls(interface=interface, channel=channel.strip(), **kwargs)

    def open_bus(self) -> can.BusABC:
        """A python-can Bus for this configuration; `CanInterfaceError` if it cannot be opened."""
        try:
            return can.Bus(
                interface=self.interface,
                channel=self.channel,
                bitrate=self.bitrate,
                can_filters=[{"can_id": wire.heartbeat_id(self.exo_node_id), "can_mask": 0x7FF}],
                **self.extra,
            )
        # Any exception: python-can's back ends are third-party drivers, and one whose native
        # library is missing fails with whatever it fails with (kvaser: a NameError).
        except Exception as e:
            raise CanInterfaceError(
                f"cannot open CAN interface {self.interface}:{self.channel} ({e}); "
                "check the interface name, that the channel exists and is up"
            ) from e


@dataclass(slots=True)
class CanLinkStats:
    """Counters; `consecutive_failures` goes back to 0 on the next successful send."""

    angle_frames: int = 0
    heartbeats: int = 0
    fault_frames: int = 0
    send_errors: int = 0  # all failed sends, bus-off ones included
    send_timeouts: int = 0  # those that were a timeout or a full queue
    bus_off_events: int = 0  # transitions into bus-off
    bus_off_recoveries: int = 0
    error_frames: int = 0
    consecutive_failures: int = 0
    exo_heartbeats: int = 0
    exo_heartbeat_timeouts: int = 0  # transitions of the exoskeleton to silent

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


def _is_bus_off_error(e: can.CanError) -> bool:
    return getattr(e, "error_code", None) == errno.ENETDOWN


def _is_timeout_error(e: can.CanError) -> bool:
    return (
        isinstance(e, can.CanTimeoutError)
        or getattr(e, "error_code", None) in (errno.ENOBUFS, errno.EAGAIN)
        or "buffer full" in str(e).lower()
        or "timeout" in str(e).lower()
    )


class CanLink(Closeable):
    """Sends what the firmware has to say; counts and raises whatever goes wrong."""

    def __init__(
        self,
        config: CanConfig | None = None,
        bus: can.BusABC | None = None,
        clock_ns: ClockNs = time.monotonic_ns,
    ) -> None:
        self.config = config or CanConfig()
        self.db = wire.database(self.config.node_id, self.config.exo_node_id)
        self._angle = self.db.get_message_by_name(wire.ANGLE)
        self._heartbeat = self.db.get_message_by_name(wire.HEARTBEAT)
        self._emcy = self.db.get_message_by_name(wire.EMCY)
        self._exo_hb_id = wire.heartbeat_id(self.config.exo_node_id)
        self.data_id = wire.e2e_data_id(self._angle)
        self._clock_ns = clock_ns
        self._bus = bus
        self._owns_bus = bus is None
        self.stats = CanLinkStats()
        self.status = LinkStatus.OK
        self.last_error: CanSendError | None = None
        self.state = wire.State.BOOT  # what the heartbeat says; set by the state machine
        self._counter = 0
        self._next_hb_ns: int | None = None
        self._exo_last_ns: int | None = None
        self._exo_alive = False
        self._exo_silent = False
        self._first_poll_ns: int | None = None
        self.exo_state: int | None = None  # the NMT state byte of the last exo heartbeat

    # -- life cycle -------------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        return self._bus is not None

    def open(self) -> None:
        if self._bus is None:
            self._bus = self.config.open_bus()

    def close(self) -> None:
        """Shuts the bus down if the link opened it (a handed-in bus belongs to the caller)."""
        if self._owns_bus and self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    @property
    def bus(self) -> can.BusABC:
        if self._bus is None:
            raise CanLinkError("CAN link used before open()")
        return self._bus

    # -- sending ----------------------------------------------------------------------------

    def send_angle(self, report: wire.AngleReport) -> int:
        """One E2E-protected angle frame; returns the alive counter it carried.

        The counter advances on every attempt, sent or not, so the receiver sees a lost frame
        as a counter step of more than one.
        """
        counter = self._counter
        self._counter = (counter + 1) % wire.COUNTER_MODULO
        data = bytearray(self._angle.encode(wire.angle_signals(report, counter)))
        wire.e2e_protect(data, self.data_id, counter)
        self._send(self._angle.frame_id, data)
        self.stats.angle_frames += 1
        return counter

    def send_heartbeat(self, state: wire.State | None = None) -> None:
        st = self.state if state is None else state
        self._send(self._heartbeat.frame_id, self._heartbeat.encode({"State": int(st)}))
        self.stats.heartbeats += 1

    def send_fault(
        self,
        code: wire.ErrorCode | int,
        register: wire.ErrorRegister | int,
        state: wire.State,
        detail: int = 0,
    ) -> None:
        """An EMCY-layout fault frame (code 0x0000 with register 0: the fault is cleared)."""
        data = self._emcy.encode(
            {
                "ErrorCode": int(code),
                "ErrorRegister": int(register),
                "FaultState": int(state),
                "FaultDetail": detail & 0xFFFFFFFF,
            }
        )
        self._send(self._emcy.frame_id, data)
        self.stats.fault_frames += 1

    def _send(self, frame_id: int, data: bytes | bytearray) -> None:
        bus = self.bus
        msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
        if self._bus_reports_off(bus):
            self._fail(
                CanBusOffError(f"CAN bus-off (controller state ERROR): 0x{frame_id:03X} not sent")
            )
        try:
            bus.send(msg, timeout=self.config.send_timeout_s)
        except can.CanError as e:
            if _is_bus_off_error(e) or self._bus_reports_off(bus):
                self._fail(CanBusOffError(f"CAN bus-off: 0x{frame_id:03X} not sent ({e})"))
            timeout = _is_timeout_error(e)
            if timeout:
                self.stats.send_timeouts += 1
            kind = "timed out" if timeout else "failed"
            self._fail(CanSendError(f"CAN send of 0x{frame_id:03X} {kind} ({e})"))
        if self.status is LinkStatus.BUS_OFF:
            self.stats.bus_off_recoveries += 1
        self.status = LinkStatus.OK
        self.stats.consecutive_failures = 0

    @staticmethod
    def _bus_reports_off(bus: can.BusABC) -> bool:
        try:
            return bool(bus.state == can.BusState.ERROR)
        except (NotImplementedError, can.CanError):
            return False

    def _enter_bus_off(self) -> None:
        if self.status is not LinkStatus.BUS_OFF:
            self.stats.bus_off_events += 1
        self.status = LinkStatus.BUS_OFF

    def _fail(self, err: CanSendError) -> NoReturn:
        """Count `err`, update `status`, and raise it (the only way out of a failed send)."""
        self.stats.send_errors += 1
        self.stats.consecutive_failures += 1
        if isinstance(err, CanBusOffError):
            self._enter_bus_off()
        elif self.status is not LinkStatus.BUS_OFF:
            self.status = LinkStatus.SEND_FAILING
        self.last_error = err
        raise err

    # -- the periodic part --------------------------------------------------------------------

    def poll(self, now_ns: int | None = None) -> None:
        """Call every loop iteration: reads what arrived (exo heartbeat, error frames), checks
        the exoskeleton's heartbeat timeout, and sends our heartbeat when it is due.

        Raises `CanSendError`/`CanBusOffError` if the heartbeat cannot be sent (after reading).
        """
        now = self._clock_ns() if now_ns is None else now_ns
        if self._first_poll_ns is None:
            self._first_poll_ns = now
        self._drain(now)
        timeout_ns = self.config.exo_heartbeat_timeout_s * 1e9
        if (
            self._exo_alive
            and self._exo_last_ns is not None
            and now - self._exo_last_ns > timeout_ns
        ):
            self._exo_alive = False
            self.stats.exo_heartbeat_timeouts += 1
        # Silent: heard before and timed out since, or never heard for a whole timeout after
        # the first poll (an exoskeleton that is off or unplugged at start-up).
        self._exo_silent = not self._exo_alive and (
            self._exo_last_ns is not None or now - self._first_poll_ns > timeout_ns
        )
        period_ns = round(self.config.heartbeat_period_s * 1e9)
        if self._next_hb_ns is None or now >= self._next_hb_ns:
            # On schedule: the next is one period after this one was due; after a stall of more
            # than a period, one period from now (no burst of catch-up heartbeats).
            due = now if self._next_hb_ns is None else self._next_hb_ns
            self._next_hb_ns = due + period_ns if now - due < period_ns else now + period_ns
            self.send_heartbeat()

    def _drain(self, now: int, max_frames: int = 64) -> None:
        bus = self.bus
        for _ in range(max_frames):
            try:
                msg = bus.recv(timeout=0.0)
            except can.CanError:
                return  # a receive error says nothing a send will not say more precisely
            if msg is None:
                return
            if msg.is_error_frame:
                self.stats.error_frames += 1
                if msg.arbitration_id & wire.CAN_ERR_BUSOFF:
                    self._enter_bus_off()
            elif msg.arbitration_id == self._exo_hb_id and not msg.is_extended_id and msg.dlc >= 1:
                self.stats.exo_heartbeats += 1
                self.exo_state = msg.data[0]
                self._exo_last_ns = now
                self._exo_alive = True

    @property
    def exo_alive(self) -> bool:
        """True while the exoskeleton's heartbeat keeps coming (as of the last `poll`)."""
        return self._exo_alive

    @property
    def exo_silent(self) -> bool:
        """True when the exoskeleton's heartbeat has stopped for longer than
        `exo_heartbeat_timeout_s` (or never came within it after the first `poll`). False
        before the first `poll`, and again from the first heartbeat that arrives."""
        return self._exo_silent
