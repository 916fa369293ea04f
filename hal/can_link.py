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

Receiving: `poll` reads every frame that is pending, up to a budget. python-can's
`BusABC.recv(timeout=0)` returns None at the first frame a *software* filter rejects (`recv`
gives up once its timeout has passed, and a timeout of 0 has always passed), so a bus with
software filters would yield about one frame per poll while other traffic (a CiA 402 drive's
PDOs at 1 kHz, our own frames looped back by udp_multicast) piles up in front of the
exoskeleton's heartbeat. So the link installs no software filters and filters every frame
itself (the exoskeleton's heartbeat, error frames; everything else is read and dropped). On
socketcan it still hands python-can the heartbeat filter, because python-can puts it into the
kernel (CAN_RAW_FILTER) and reports the frames as already filtered: the kernel then passes only
the heartbeat and error frames (CAN_RAW_ERR_FILTER is separate), and `recv` returns None only on
an empty queue. Every other interface is opened without filters (virtual and udp_multicast
filter only in Python; hardware interfaces may filter in the driver or fall back to Python,
frame by frame). Reading past python-can's filters with its private `_recv_internal` would also
work, but that method is documented as never to be called directly, and plug-in interfaces may
implement only `recv`. A bus handed in must not carry software filters (refused).

The budget (`CanConfig.rx_budget_frames`, 256) bounds one poll's work, so a flood cannot starve
the loop: 256 frames at 63 polls/s is 16 000 frames/s, more than a 500 kbit/s bus carries at
any frame length and more than 1 Mbit/s carries with 2 or more data bytes (a 1 kHz flood plus
our own loop-back is about 17 frames a poll). A poll that reads its whole budget without
finding the queue empty is counted (`stats.rx_budget_exhausted`); the rest is read by the next
polls. `stats.rx_frames` counts every frame read, whatever its ID.

Frame losses below the link: python-can does not tell when the kernel drops frames because a
receive queue is full (socketcan does not request SO_RXQ_OVFL, udp_multicast's datagrams are
dropped by the socket layer unseen, the virtual bus's queue is unbounded), so the link cannot
count those; `rx_budget_exhausted` going up poll after poll is the warning that comes first. A
CAN controller's own receive overrun arrives as an error frame on socketcan (controller
problem, RX overflow) and is counted in `stats.rx_overflows`.

The exoskeleton's heartbeat time: message time stamps are not on the link's clock (python-can
stamps frames with the wall clock, `time.time()` or the kernel's CLOCK_REALTIME, and the link
runs on `time.monotonic_ns` or on the loop's stream time), so a heartbeat is dated by the poll
that reads it. When the previous poll emptied the queue, the frame arrived since then, so the
poll time is late by less than one poll period, and silence is flagged at most two poll
periods after the timeout has passed since the last heartbeat (its date, then the poll that
notices). When the previous poll left frames pending, a frame read now may have waited since
the last poll that found the queue empty, and is dated by that poll instead, the earliest it
can have arrived: a backlog can make the exoskeleton look silent early, never alive late. A
heartbeat so dated never moves the last-heard time backwards, and one older than the timeout
when it is read does not make the exoskeleton alive.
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


# 256 frames a poll: 16 000 frames/s at 63 polls/s (module docstring).
RX_BUDGET_FRAMES = 256

# Interfaces whose filters python-can hands to the kernel, so that `recv` never stops at a
# frame it rejects itself (socketcan: CAN_RAW_FILTER, frames reported as already filtered).
KERNEL_FILTER_INTERFACES = frozenset({"socketcan"})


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
    rx_budget_frames: int = RX_BUDGET_FRAMES  # at most this many frames read per poll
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
        if self.rx_budget_frames < 1:
            raise CanConfigError(f"CAN rx_budget_frames must be >= 1, got {self.rx_budget_frames}")
        if "can_filters" in self.extra:
            raise CanConfigError(
                "CAN option can_filters is not supported: the link filters the frames itself"
            )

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
        # Filters only where python-can applies them in the kernel (module docstring): given
        # explicitly, None included, so that no CAN_CONFIG or can.ini filter can sneak in.
        filters: list[can.typechecking.CanFilter] | None = None
        if self.interface in KERNEL_FILTER_INTERFACES:
            filters = [{"can_id": wire.heartbeat_id(self.exo_node_id), "can_mask": 0x7FF}]
        try:
            return can.Bus(
                interface=self.interface,
                channel=self.channel,
                bitrate=self.bitrate,
                can_filters=filters,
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
    rx_frames: int = 0  # every frame read, whatever its ID (our own looped back included)
    rx_budget_exhausted: int = 0  # polls that read their whole budget, the queue not yet empty
    rx_overflows: int = 0  # error frames saying the controller's receive buffer overflowed

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


def _filters_in_kernel(bus: can.BusABC) -> bool:
    """Whether python-can applies `bus`'s filters below itself (KERNEL_FILTER_INTERFACES)."""
    return type(bus).__module__.startswith("can.interfaces.socketcan")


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
        if bus is not None and bus.filters and not _filters_in_kernel(bus):
            raise CanConfigError(
                "a bus handed to CanLink must have no can_filters: python-can applies them in "
                "software, where recv(timeout=0) stops at the first frame they reject"
            )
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
        self._rx_backlog = False  # the last poll left frames pending (or ended in an error)
        self._rx_empty_ns: int | None = None  # when a poll last found the receive queue empty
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
        # Alive: heard within the timeout. Decided here, after the read, not per frame: a
        # heartbeat read out of a backlog may already be older than the timeout.
        heard = self._exo_last_ns is not None and now - self._exo_last_ns <= timeout_ns
        if self._exo_alive and not heard:
            self.stats.exo_heartbeat_timeouts += 1
        self._exo_alive = heard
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

    def _drain(self, now: int) -> None:
        """Read what is pending, at most `rx_budget_frames` frames (module docstring)."""
        bus = self.bus
        # When the frames read now arrived at the earliest: after the last poll that found the
        # queue empty; with no backlog that was the previous poll, and the poll time is used.
        since = self._rx_empty_ns if self._rx_empty_ns is not None else self._first_poll_ns
        heard_ns = since if self._rx_backlog and since is not None else now
        self._rx_backlog = True  # until the queue is seen empty
        for _ in range(self.config.rx_budget_frames):
            try:
                msg = bus.recv(timeout=0.0)
            except can.CanError:
                return  # a receive error says nothing a send will not say more precisely
            if msg is None:
                self._rx_backlog = False
                self._rx_empty_ns = now
                return
            self.stats.rx_frames += 1
            self._receive(msg, heard_ns)
        self.stats.rx_budget_exhausted += 1

    def _receive(self, msg: can.Message, heard_ns: int) -> None:
        if msg.is_error_frame:
            self.stats.error_frames += 1
            if msg.arbitration_id & wire.CAN_ERR_BUSOFF:
                self._enter_bus_off()
            if (
                msg.arbitration_id & wire.CAN_ERR_CRTL
                and msg.dlc >= 2
                and msg.data[1] & wire.CAN_ERR_CRTL_RX_OVERFLOW
            ):
                self.stats.rx_overflows += 1
        elif msg.arbitration_id == self._exo_hb_id and not msg.is_extended_id and msg.dlc >= 1:
            self.stats.exo_heartbeats += 1
            self.exo_state = msg.data[0]
            last = self._exo_last_ns
            self._exo_last_ns = heard_ns if last is None else max(last, heard_ns)

    def receive_note(self) -> str | None:
        """One line for the user if frames were read late or lost on the way in, else None."""
        s = self.stats
        parts = []
        if s.rx_budget_exhausted:
            parts.append(
                f"{s.rx_budget_exhausted} polls read their whole budget of "
                f"{self.config.rx_budget_frames} frames with more pending (the bus carries more "
                "than the link reads: frames read late, and the kernel may have dropped some)"
            )
        if s.rx_overflows:
            parts.append(f"{s.rx_overflows} receive overflows reported by the CAN controller")
        return "CAN receive: " + "; ".join(parts) if parts else None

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
