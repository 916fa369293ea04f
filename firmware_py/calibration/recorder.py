"""The recorder: device threads read the probe and the goniometer; a disk thread writes trials.

Three threads, so that nothing waits on anything slower than itself:

- one thread per device blocks in the driver's `read` (bounded by a read timeout), keeps the
  live view up to date (the latest frame, a fixed-size ring of recent angles: what a UI timer
  reads, never blocking) and the clock alignment of that device, and hands each sample to
- the disk thread, through a queue bounded in samples (if the disk falls behind by more than
  `queue_limit` items, samples are dropped and counted, never the device thread blocked), which
  writes the samples that fall inside the current trial to the `SessionWriter`. An fsync that
  takes 100 ms on an SD card delays the disk thread only.

Trials are cut by host time, when each sample was taken (its device time through the clock
alignment, which a device thread held up by the scheduler does not shift): `handle(event)` (a
`GuidedProtocol` listener) queues "trial i starts at host time T" and the disk thread writes
every sample taken from T to T + the trial's duration. A UI that polls the protocol late
delivers that event late, so the disk thread keeps the last `lookback_s` of samples it did not
write and replays those taken after T when the trial begins: no sample at the start of a
trial is lost to polling lag.

The protocol must be driven on the clock that stamps the samples: `now_s()` is that clock
(`time.monotonic_ns` for real devices, a simulated session's `host_clock_ns` for sped-up ones).
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self

import numpy as np
import numpy.typing as npt

from hal.clock import ClockAligner
from hal.device import AngleSource, ClockNs, ProbeSource
from hal.errors import DeviceDisconnectedError, DeviceError, DeviceTimeoutError, SonojointError
from hal.types import AngleSample, Frame

from .guided import ProtocolEvent, TrialTarget
from .session_file import SessionWriter

FloatArray = npt.NDArray[np.float64]

MAX_DELAY_NS = 1_000_000_000  # longer than any transport delay: beyond it, use the arrival


@dataclass(frozen=True)
class RecorderCounters:
    """A snapshot of what went through the recorder (for a UI or a summary line)."""

    frames: int  # frames received from the probe
    angles: int  # goniometer samples received
    frames_written: int  # frames written to the session (inside a trial)
    angles_written: int
    dropped: int  # samples not written: the disk thread was `queue_limit` items behind
    probe_timeouts: int  # reads that gave up (the device kept going)
    goniometer_timeouts: int
    trials_written: int


class _AngleRing:
    """The last `capacity` goniometer samples (host time s, channel 0 deg), preallocated."""

    def __init__(self, capacity: int) -> None:
        self._data = np.zeros((capacity, 2))
        self._n = 0  # samples ever written
        self._lock = threading.Lock()

    def extend(self, samples: list[AngleSample]) -> None:
        cap = len(self._data)
        with self._lock:
            for s in samples[-cap:]:
                i = self._n % cap
                self._data[i, 0] = s.host_time_ns * 1e-9
                self._data[i, 1] = s.angle_deg[0]
                self._n += 1

    def last(self, n: int) -> FloatArray:
        cap = len(self._data)
        with self._lock:
            m = min(max(n, 0), self._n, cap)
            idx = (self._n - m + np.arange(m)) % cap
            return self._data[idx].copy()


class Recorder:
    """Streams a probe and a goniometer, writes the trials, and keeps a live view for UIs."""

    def __init__(
        self,
        probe: ProbeSource,
        goniometer: AngleSource,
        writer: SessionWriter | None = None,
        *,
        clock_ns: ClockNs = time.monotonic_ns,
        read_timeout_s: float = 0.25,
        angle_capacity: int = 5000,
        lookback_s: float = 2.0,
        queue_limit: int = 4096,
    ) -> None:
        self.probe = probe
        self.goniometer = goniometer
        self._writer = writer
        self._clock_ns = clock_ns
        self.read_timeout_s = read_timeout_s
        self.lookback_ns = round(lookback_s * 1e9)
        self.queue_limit = queue_limit
        self._latest: Frame | None = None
        self._angles = _AngleRing(angle_capacity)
        self._queue: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._opened: list[ProbeSource | AngleSource] = []
        self._probe_clock = ClockAligner()
        self._gonio_clock = ClockAligner()
        self._lock = threading.Lock()  # counters and the error message
        self._n = dict.fromkeys(
            ("frames", "angles", "frames_written", "angles_written", "dropped",
             "probe_timeouts", "goniometer_timeouts", "trials_written"), 0,
        )  # fmt: skip
        self._error: str | None = None
        self.last_problem: str | None = None  # the last transient device problem, for a UI

    # -- life cycle -------------------------------------------------------------------------

    def start(self) -> None:
        """Open (if needed) and start both devices, then the threads."""
        if self._threads:
            return
        self._stop.clear()
        for device in (self.probe, self.goniometer):
            if not device.is_open:
                device.open()
                self._opened.append(device)
            device.start()
        self._threads = [
            threading.Thread(target=self._run_probe, name="recorder-probe", daemon=True),
            threading.Thread(target=self._run_goniometer, name="recorder-gonio", daemon=True),
            threading.Thread(target=self._run_disk, name="recorder-disk", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def stop(self) -> None:
        """Stop reading, write out everything queued, stop the devices (close those we opened).

        A trial still open in the writer stays open: ending it is the protocol's (or the
        writer's `close`) decision.
        """
        if not self._threads:
            return
        self._stop.set()
        device_threads, disk = self._threads[:2], self._threads[2]
        for thread in device_threads:
            thread.join()
        self._queue.put(("stop", None))
        disk.join()
        self._threads = []
        for device in (self.probe, self.goniometer):
            try:
                device.stop()
            except DeviceError as err:
                self._fail(f"{device.kind}: {err}")
        for device in self._opened:
            device.close()
        self._opened = []

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def set_writer(self, writer: SessionWriter | None) -> None:
        """Start (or stop) handing samples to a session writer; takes effect in stream order."""
        self._queue.put(("writer", writer))
        self._writer = writer

    # -- what a UI reads (never blocks on a device) ----------------------------------------

    def now_s(self) -> float:
        """The host clock that stamps the samples: drive the guided protocol with it."""
        return self._clock_ns() * 1e-9

    def latest_frame(self) -> Frame | None:
        return self._latest

    def recent_angles(self, n: int) -> FloatArray:
        """The last `n` (or fewer) goniometer channel-0 angles, oldest first (deg)."""
        return self._angles.last(n)[:, 1].copy()

    def recent_angle_samples(self, n: int) -> FloatArray:
        """The last `n` samples as (m, 2): host time (s) and channel-0 angle (deg)."""
        return self._angles.last(n)

    def counters(self) -> RecorderCounters:
        with self._lock:
            return RecorderCounters(**self._n)

    @property
    def error(self) -> str | None:
        """Why a thread stopped (a device that failed for good, a disk that refused)."""
        return self._error

    @property
    def running(self) -> bool:
        return bool(self._threads) and self._error is None

    def clock_alignment(self) -> dict[str, Any]:
        """Both devices' clocks against the host's, as estimated so far (session metadata)."""

        def one(aligner: ClockAligner) -> dict[str, Any]:
            return {
                "offset_s": aligner.offset_s if aligner.blocks else None,
                "drift_ppm": aligner.drift_ppm if aligner.ready else None,
                "blocks": aligner.blocks,
                "late_blocks": aligner.late_blocks,
            }

        return {
            "method": "hal.clock.ClockAligner: host = offset + device + drift * (device - first "
            "device time), fitted to the smallest transport delay per 0.5 s block, blocks more "
            "than 20 ms above that envelope left out as late",
            "probe": one(self._probe_clock),
            "goniometer": one(self._gonio_clock),
        }

    # -- protocol events --------------------------------------------------------------------

    def handle(self, event: ProtocolEvent) -> None:
        """A `GuidedProtocol` listener: trial boundaries go to the disk thread, in order."""
        if event.kind == "trial_started" and event.target is not None:
            self.begin_trial(event.trial_index, event.target, event.at_s)
        elif event.kind == "trial_ended":
            self.end_trial(event.status or "complete")
        elif event.kind == "trial_discarded":
            self._queue.put(("discard", event.trial_index))

    def begin_trial(self, index: int, target: TrialTarget, start_host_s: float) -> None:
        self._queue.put(("begin", (index, target, round(start_host_s * 1e9))))

    def end_trial(self, status: str) -> None:
        self._queue.put(("end", status))

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until the disk thread has handled everything queued so far."""
        done = threading.Event()
        self._queue.put(("sync", done))
        return done.wait(timeout_s)

    # -- device threads ---------------------------------------------------------------------

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._n[name] += n

    def _fail(self, message: str) -> None:
        with self._lock:
            if self._error is None:
                self._error = message

    def _offer(self, kind: str, item: Any, n: int) -> bool:
        """Queue samples for the disk thread unless it is too far behind (then drop, count)."""
        if self._writer is None:
            return False
        if self._queue.qsize() >= self.queue_limit:
            self._count("dropped", n)
            return False
        self._queue.put((kind, item))
        return True

    @staticmethod
    def _host_ns(aligner: ClockAligner, device_s: FloatArray, arrival_ns: FloatArray) -> list[int]:
        """When samples were taken, on the host clock: the aligned device time once the aligner
        has seen enough, else the arrival. A device thread that was held up (a scheduling
        hiccup) stamps late arrivals; the device's own clock says when they belong."""
        if not aligner.ready:
            return [int(a) for a in arrival_ns]
        aligned = aligner.to_host(device_s) * 1e9
        # A transport delay is never negative and never seconds long: an estimate that says
        # otherwise (the fit still settling, or thrown by a long stall) is not trusted.
        plausible = (aligned <= arrival_ns) & (arrival_ns - aligned < MAX_DELAY_NS)
        return [int(a) for a in np.where(plausible, aligned, arrival_ns)]

    def _run_probe(self) -> None:
        probe = self.probe
        while not self._stop.is_set():
            try:
                frame = probe.read(self.read_timeout_s)
            except (DeviceTimeoutError, DeviceDisconnectedError) as err:
                self._count("probe_timeouts")
                self.last_problem = f"probe: {err}"
                continue
            except DeviceError as err:
                self._fail(f"probe: {err}")
                return
            except Exception as err:  # a driver bug must still reach the UI, not kill silently
                self._fail(f"probe: unexpected {type(err).__name__}: {err}")
                raise
            self._latest = frame
            self._count("frames")
            self._probe_clock.add(frame.device_time_s, frame.host_time_ns * 1e-9)
            (at_ns,) = self._host_ns(
                self._probe_clock, np.array([frame.device_time_s]), np.array([frame.host_time_ns])
            )
            self._offer("frame", (at_ns, frame), 1)

    def _run_goniometer(self) -> None:
        gonio = self.goniometer
        read_many = getattr(gonio, "read_available", None)
        while not self._stop.is_set():
            try:
                if read_many is not None:
                    samples: list[AngleSample] = read_many(self.read_timeout_s)
                else:
                    samples = [gonio.read(self.read_timeout_s)]
            except (DeviceTimeoutError, DeviceDisconnectedError) as err:
                self._count("goniometer_timeouts")
                self.last_problem = f"goniometer: {err}"
                continue
            except DeviceError as err:
                self._fail(f"goniometer: {err}")
                return
            except Exception as err:
                self._fail(f"goniometer: unexpected {type(err).__name__}: {err}")
                raise
            self._angles.extend(samples)
            self._count("angles", len(samples))
            self._gonio_clock.add_samples(samples)
            device_s = np.fromiter((a.device_time_s for a in samples), float, len(samples))
            arrival = np.fromiter((a.host_time_ns for a in samples), float, len(samples))
            at_ns = self._host_ns(self._gonio_clock, device_s, arrival)
            self._offer("angles", list(zip(at_ns, samples, strict=True)), len(samples))

    # -- disk thread ------------------------------------------------------------------------

    def _run_disk(self) -> None:
        disk = _DiskState(self._writer, self.lookback_ns)
        while True:
            kind, item = self._queue.get()
            if kind == "stop":
                return
            if kind == "sync":
                item.set()
                continue
            if disk.failed:
                continue  # the writer refused once: nothing more goes to it
            try:
                self._disk_step(disk, kind, item)
            except (SonojointError, OSError) as err:  # disk full, folder gone, ...
                disk.failed = True
                self._fail(f"session writer: {err}")
            except Exception as err:  # a bug: report it, and keep draining so stop() returns
                disk.failed = True
                self._fail(f"session writer: unexpected {type(err).__name__}: {err}")

    def _disk_step(self, disk: _DiskState, kind: str, item: Any) -> None:
        if kind == "frame":
            self._count("frames_written", disk.frame(item))
        elif kind == "angles":
            self._count("angles_written", disk.angles(item))
        elif kind == "begin":
            index, target, start_ns = item
            frames, angles = disk.begin(index, target, start_ns)
            self._count("frames_written", frames)
            self._count("angles_written", angles)
        elif kind == "end":
            if disk.end(item):
                self._count("trials_written")
                if disk.writer is not None:
                    disk.writer.update_metadata({"clock_alignment": self.clock_alignment()})
        elif kind == "discard":
            disk.discard(item)
        elif kind == "writer":
            disk.writer = item


class _DiskState:
    """The disk thread's view: the trial window, the recent unwritten samples, the takes."""

    def __init__(self, writer: SessionWriter | None, lookback_ns: int) -> None:
        self.writer = writer
        self.lookback_ns = lookback_ns
        self.window: tuple[int, int] | None = None  # host ns [start, end) of the open trial
        self.open = False
        # (host ns when taken, sample) of the last `lookback_ns` not written
        self.frames_back: deque[tuple[int, Frame]] = deque()
        self.angles_back: deque[tuple[int, AngleSample]] = deque()
        self.recordings: dict[int, int] = {}  # trial index -> its latest recording number
        self.failed = False

    def _inside(self, host_ns: int) -> bool:
        w = self.window
        return w is not None and w[0] <= host_ns < w[1]

    def _keep(self, back: deque[tuple[int, Any]], at_ns: int, item: Any) -> None:
        back.append((at_ns, item))
        while back and back[0][0] < at_ns - self.lookback_ns:
            back.popleft()

    def frame(self, item: tuple[int, Frame]) -> int:
        at_ns, frame = item
        if self.writer is not None and self._inside(at_ns):
            self.writer.add_frame(frame)
            return 1
        self._keep(self.frames_back, at_ns, frame)
        return 0

    def angles(self, items: list[tuple[int, AngleSample]]) -> int:
        written = 0
        for at_ns, s in items:
            if self.writer is not None and self._inside(at_ns):
                self.writer.add_angle(s)
                written += 1
            else:
                self._keep(self.angles_back, at_ns, s)
        return written

    def begin(self, index: int, target: TrialTarget, start_ns: int) -> tuple[int, int]:
        if self.writer is None:
            return 0, 0
        if self.open:
            self.writer.end_trial("aborted")  # a begin without an end: the protocol skipped it
        self.recordings[index] = self.writer.begin_trial(index, target, start_ns)
        self.open = True
        self.window = (start_ns, start_ns + round(target.duration_s * 1e9))
        frames = [f for at_ns, f in self.frames_back if self._inside(at_ns)]
        angles = [s for at_ns, s in self.angles_back if self._inside(at_ns)]
        self.frames_back.clear()
        self.angles_back.clear()
        for f in frames:
            self.writer.add_frame(f)
        for s in angles:
            self.writer.add_angle(s)
        return len(frames), len(angles)

    def end(self, status: str) -> bool:
        self.window = None
        if self.writer is None or not self.open:
            return False
        self.open = False
        self.writer.end_trial(status)
        return status == "complete"

    def discard(self, index: int) -> None:
        number = self.recordings.get(index)
        if self.writer is not None and number is not None:
            self.writer.set_trial_status(number, "redone")
