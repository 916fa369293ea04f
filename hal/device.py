"""The one shape every device has: open/close, start/stop, read with a timeout, info, health.

In the spirit of opensourceleg's small device base classes: the base class owns the life cycle
(so every driver refuses a read before `start()` the same way, and closing always stops first),
a driver implements only the `_open/_close/_start/_stop/_read` steps. Counters are plain
integers that a driver bumps; nothing here allocates per sample.
"""

from __future__ import annotations

import time
from abc import abstractmethod
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import ClassVar, Generic, TypeVar

from .errors import DeviceError
from .lifecycle import Closeable
from .types import AngleSample, Frame

T = TypeVar("T")

ClockNs = Callable[[], int]
"""A host clock in integer nanoseconds; `time.monotonic_ns` unless a test injects a virtual one."""


@dataclass(slots=True)
class HealthCounters:
    """What went wrong, counted, so that nothing is lost silently.

    `samples` counts what was delivered; `drops` what the sequence numbers say never arrived;
    `duplicates` repeats that were discarded; `crc_errors` frames rejected by their checksum;
    `resyncs` times the decoder threw bytes away to find the next frame (`bytes_discarded` how
    many); `truncated` frames shorter than their header said; `timeouts` reads that gave up;
    `stalls` endpoint halts cleared; `reconnects` times the device was found again after going away;
    `skipped` samples received but passed over because a newer one was already waiting (the
    reader was late: it gets the newest, never a backlog). A driver with more to count extends
    it (the goniometer's `hal.gonio_track.GoniometerHealth`); `as_dict` includes every field.
    """

    samples: int = 0
    drops: int = 0
    duplicates: int = 0
    crc_errors: int = 0
    resyncs: int = 0
    bytes_discarded: int = 0
    truncated: int = 0
    timeouts: int = 0
    stalls: int = 0
    reconnects: int = 0
    skipped: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    """What a device says about itself, for logs, recordings and `sonojoint devices`."""

    kind: str
    model: str
    serial: str
    firmware: str
    address: str
    settings: dict[str, float] = field(default_factory=dict)


class Device(Closeable, Generic[T]):
    """Base class of every source of samples (probe, goniometer, video file).

    Life cycle: `open()` -> `start()` -> `read(timeout_s)`... -> `stop()` -> `close()`; as a
    context manager, `with dev:` opens and always closes. `open`, `close`, `start` and `stop`
    are idempotent, so clean-up code can call them without tracking state.
    """

    kind: ClassVar[str] = "device"

    def __init__(self, clock_ns: ClockNs = time.monotonic_ns) -> None:
        self.health = HealthCounters()
        self._clock_ns = clock_ns
        self._is_open = False
        self._is_streaming = False

    @property
    def is_open(self) -> bool:
        return self._is_open

    @property
    def is_streaming(self) -> bool:
        return self._is_streaming

    def open(self) -> None:
        if not self._is_open:
            self._open()
            self._is_open = True

    def close(self) -> None:
        if not self._is_open:
            return
        try:
            if self._is_streaming:
                self.stop()
        except DeviceError:
            pass  # a device that went away cannot be stopped; closing must still release it
        finally:
            self._is_streaming = False
            self._is_open = False
            self._close()

    def start(self) -> None:
        if not self._is_open:
            raise DeviceError(f"{self.kind}: start() before open()")
        if not self._is_streaming:
            self._start()
            self._is_streaming = True

    def stop(self) -> None:
        if self._is_streaming:
            self._is_streaming = False
            self._stop()

    def read(self, timeout_s: float) -> T:
        """The next sample; raises `DeviceTimeoutError` if none arrives within `timeout_s`."""
        if not self._is_streaming:
            raise DeviceError(f"{self.kind}: read() before start()")
        return self._read(timeout_s)

    @abstractmethod
    def info(self) -> DeviceInfo: ...

    @abstractmethod
    def _open(self) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...

    @abstractmethod
    def _start(self) -> None: ...

    @abstractmethod
    def _stop(self) -> None: ...

    @abstractmethod
    def _read(self, timeout_s: float) -> T: ...


class ProbeSource(Device[Frame]):
    """An ultrasound source: the Telemed probe, the vendor SDK seam, a video file."""

    kind: ClassVar[str] = "probe"

    def set_parameter(self, name: str, value: float) -> float:
        """Ask for a setting; returns the value the device actually applied (read back)."""
        raise DeviceError(f"{self.kind}: parameter {name!r} cannot be set on this source")

    def parameters(self) -> dict[str, float]:
        """The settings in force, as the device reports them."""
        return {}


class AngleSource(Device[AngleSample]):
    """A joint-angle reference: the goniometer, or a recording of one."""

    kind: ClassVar[str] = "goniometer"
