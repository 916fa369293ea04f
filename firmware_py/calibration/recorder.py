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
trial is lost to polling lag. At the end it is the other way round: a device thread that runs
behind (a starved process) delivers the trial's last samples after the protocol said it ended,
so the disk thread closes the trial only once every stream has delivered a sample taken after
its end, or `lookback_s` later (`flush` waits for that).

Nothing is lost silently: each trial's `delivery` (firmware_py/calibration/delivery.py, written
into trial.json) counts what each device should have delivered in it (the trial's duration
times the device's rate, measured from its SEQ numbers on its own clock), what was written, the
SEQ gaps, what the queue dropped, the driver's rejected frames and the timeouts, and the longest
gap; a trial beyond the tolerance is marked lossy, with the causes. A read that times out is
judged by what comes next: if the device's samples kept their pace (no device-time gap, or the
SEQ numbers show they were taken and lost in its buffer), the device was not silent, this
process was late (starved of CPU, or a simulated device behind), and `last_problem` says so; the
driver's "check power, cable" hint is shown only for a device that stays silent.

The protocol must be driven on the clock that stamps the samples: `now_s()` is that clock
(`time.monotonic_ns` for real devices, a simulated session's `host_clock_ns` for sped-up ones).
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self

import numpy as np
import numpy.typing as npt

from hal.clock import ClockAligner
from hal.device import AngleSource, ClockNs, ProbeSource
from hal.errors import DeviceDisconnectedError, DeviceError, DeviceTimeoutError, SonojointError
from hal.types import AngleSample, Frame

from .delivery import MAX_LOST_FRACTION, SEQ_MODULUS, StreamDelivery, TrialDelivery
from .guided import ProtocolEvent, TrialTarget
from .session_file import SessionWriter

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

# Longer than any delay a reader falling behind could cause: an aligned time further before
# the arrival than this is not believed (a device clock that jumped), the arrival is used.
MAX_DELAY_NS = 10_000_000_000
CONTROL = frozenset({"begin", "end", "discard", "writer"})  # the disk thread's events, in order
LIVE_WINDOW_S = 2.0  # the live delivery figures look this far back (host clock)
STREAMS = ("probe", "goniometer")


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
    trials_written: int  # trials that ended complete
    trials_lossy: int = 0  # of those, the ones that lost more than the tolerance


@dataclass(frozen=True)
class LiveDelivery:
    """One stream over the last `LIVE_WINDOW_S`: the device's rate, the share of what it
    numbered that arrived, and how late the newest sample arrived (host clock seconds)."""

    rate_hz: float | None
    delivered_fraction: float
    behind_s: float

    @property
    def short(self) -> bool:
        """Delivering less than the tolerance allows (a trial recorded now would be lossy)."""
        return self.delivered_fraction < 1.0 - MAX_LOST_FRACTION


class _AngleRing:
    """The last `capacity` goniometer samples (host time s, channel 0 deg), preallocated."""

    def __init__(self, capacity: int) -> None:
        self._data = np.zeros((capacity, 2))
        self._n = 0  # samples ever written
        self._lock = threading.Lock()

    def extend(self, host_s: FloatArray, angle_deg: FloatArray) -> None:
        cap = len(self._data)
        host_s, angle_deg = host_s[-cap:], angle_deg[-cap:]
        with self._lock:
            idx = (self._n + np.arange(len(host_s))) % cap
            self._data[idx, 0] = host_s
            self._data[idx, 1] = angle_deg
            self._n += len(host_s)

    def last(self, n: int) -> FloatArray:
        cap = len(self._data)
        with self._lock:
            m = min(max(n, 0), self._n, cap)
            idx = (self._n - m + np.arange(m)) % cap
            return self._data[idx].copy()


class _Watch:
    """One device thread's view of its stream: the live delivery figures, and what a read that
    timed out meant (a silent device, or a reader that was late)."""

    def __init__(self, kind: str, read_timeout_s: float) -> None:
        self.kind = kind
        self.modulus = SEQ_MODULUS[kind]
        self.read_timeout_s = read_timeout_s
        self.last_seq: int | None = None
        self.last_device_s = 0.0
        self.last_arrival_ns = 0
        self.pending = 0  # timeouts since the last sample, not judged yet
        self.on_time = 0  # of those, the reads that returned on time
        self.timeout_ns = 0  # host time of the first of them
        self.received = 0
        self.steps = 0  # SEQ numbers the device used (lost ones included)
        self.history: deque[tuple[int, float, int, int]] = deque()  # (host ns, dev s, rx, steps)
        self.behind_ns = 0
        self.lock = threading.Lock()

    def on_samples(
        self, seq: IntArray, device_s: FloatArray, arrival_ns: IntArray, at_ns: IntArray
    ) -> tuple[str, int] | None:
        """Count a batch; after timeouts, return the verdict on them ("late" or "silent", how
        many) with the device's own evidence: did its SEQ numbers and clock keep going?"""
        first_seq = int(seq[0])
        steps = np.diff(seq) % self.modulus
        steps = np.where(steps >= self.modulus // 2, 1, steps)
        verdict = None
        if self.last_seq is not None:
            step = (first_seq - self.last_seq) % self.modulus
            step = 1 if step >= self.modulus // 2 else step
            if self.pending:
                device_gap_s = float(device_s[0]) - self.last_device_s
                waited_s = (self.timeout_ns - self.last_arrival_ns) * 1e-9
                # Taken (and numbered) while we waited: the device kept going and this
                # process was late; a device that was silent left a gap in its own clock.
                late = step > 1 or device_gap_s < 0.5 * max(waited_s, self.read_timeout_s)
                verdict = ("late" if late else "silent", self.pending)
            total = step + int(np.sum(steps))
        else:
            total = 1 + int(np.sum(steps))
        self.pending = 0
        self.last_seq = int(seq[-1])
        self.last_device_s = float(device_s[-1])
        self.last_arrival_ns = int(arrival_ns[-1])
        with self.lock:
            self.received += len(seq)
            self.steps += total
            self.behind_ns = int(arrival_ns[-1] - at_ns[-1])
            now = int(arrival_ns[-1])
            self.history.append((now, self.last_device_s, self.received, self.steps))
            while len(self.history) > 2 and self.history[1][0] < now - LIVE_WINDOW_S * 1e9:
                self.history.popleft()
        return verdict

    def on_timeout(self, now_ns: int, held_up: bool) -> int:
        """Count a timeout; returns how many in a row this thread waited for on time (from 2
        on: the device really is silent). A read that returned well after its timeout was a
        thread held up (a starved process): it says nothing about the device."""
        if self.pending == 0:
            self.timeout_ns = now_ns
            self.on_time = 0
        self.pending += 1
        self.on_time += 0 if held_up else 1
        return self.on_time

    def live(self) -> LiveDelivery:
        with self.lock:
            if len(self.history) < 2:
                return LiveDelivery(None, 1.0, self.behind_ns * 1e-9)
            (_, d0, r0, s0), (_, d1, r1, s1) = self.history[0], self.history[-1]
            rate = (s1 - s0) / (d1 - d0) if d1 > d0 else None
            fraction = (r1 - r0) / (s1 - s0) if s1 > s0 else 1.0
            return LiveDelivery(rate, min(1.0, fraction), self.behind_ns * 1e-9)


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
        nominal_rates_hz: Mapping[str, float] | None = None,
        late_grace_s: float = 5.0,
    ) -> None:
        """`lookback_s`: samples kept for a trial whose start is announced late.
        `late_grace_s`: how long (on `clock_ns`) a trial that ended waits for samples taken
        before its end and not delivered yet. `nominal_rates_hz`: each stream's rate
        ("probe", "goniometer") to count with until one is measured (the goniometer's set
        rate by default)."""
        self.probe = probe
        self.goniometer = goniometer
        self._writer = writer
        self._clock_ns = clock_ns
        self.read_timeout_s = read_timeout_s
        self.lookback_ns = round(lookback_s * 1e9)
        self.late_grace_ns = round(late_grace_s * 1e9)
        self.queue_limit = queue_limit
        self.nominal_rates_hz = dict(nominal_rates_hz or {})
        self._latest: Frame | None = None
        self._angles = _AngleRing(angle_capacity)
        self._queue: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._opened: list[ProbeSource | AngleSource] = []
        self._probe_clock = ClockAligner()
        self._gonio_clock = ClockAligner()
        self._watch = {k: _Watch(k, read_timeout_s) for k in STREAMS}
        # Per stream, what the queue refused and not told to the disk thread yet: (first and
        # last host ns when taken, how many).
        self._unsent_drops: dict[str, list[tuple[int, int, int]]] = {k: [] for k in STREAMS}
        self._lock = threading.Lock()  # counters and the error message
        self._n = dict.fromkeys(
            ("frames", "angles", "frames_written", "angles_written", "dropped",
             "probe_timeouts", "goniometer_timeouts", "trials_written", "trials_lossy"), 0,
        )  # fmt: skip
        # Timeouts judged: "silent" (the device sent nothing) or "late" (this process was).
        self._timeouts = {(k, v): 0 for k in STREAMS for v in ("silent", "late")}
        self._error: str | None = None
        self._last_problem: str | None = None
        self._problems: deque[str] = deque(maxlen=50)  # every problem said, oldest first
        self._deliveries: list[tuple[str, TrialDelivery]] = []  # (trial name, account)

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
        writer's `close`) decision. A trial waiting for its late samples is closed with what
        arrived (call `flush` first to give them their time).
        """
        if not self._threads:
            return
        self._stop.set()
        device_threads, disk = self._threads[:2], self._threads[2]
        for thread in device_threads:
            thread.join()
        for kind in STREAMS:
            self._send_drops(kind, force=True)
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

    def live(self) -> dict[str, LiveDelivery]:
        """Each stream over the last seconds: its rate, the share delivered, how far behind."""
        return {k: w.live() for k, w in self._watch.items()}

    def deliveries(self) -> list[tuple[str, TrialDelivery]]:
        """The account of each trial recorded so far (name, delivery), in recording order."""
        with self._lock:
            return list(self._deliveries)

    def timeouts(self) -> dict[str, dict[str, int]]:
        """Per device, the timeouts judged so far: "silent" (nothing came) or "late" (samples
        were waiting: this process was behind)."""
        with self._lock:
            return {k: {v: self._timeouts[k, v] for v in ("silent", "late")} for k in STREAMS}

    @property
    def last_problem(self) -> str | None:
        """The last transient device problem, with its cause, for a UI (None: none yet)."""
        return self._last_problem

    def problems(self) -> list[str]:
        """Every transient problem said so far (the last 50), oldest first: what a UI that
        polls may have missed between two looks."""
        with self._lock:
            return list(self._problems)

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
            "than 3 ms above that envelope left out as late",
            "probe": one(self._probe_clock),
            "goniometer": one(self._gonio_clock),
        }

    # -- protocol events --------------------------------------------------------------------

    def handle(self, event: ProtocolEvent) -> None:
        """A `GuidedProtocol` listener: trial boundaries go to the disk thread, in order."""
        if event.kind == "trial_started" and event.target is not None:
            self.begin_trial(event.trial_index, event.target, event.at_s)
        elif event.kind == "trial_ended":
            self.end_trial(event.status or "complete", event.at_s)
        elif event.kind == "trial_discarded":
            self._queue.put(("discard", event.trial_index))

    def begin_trial(self, index: int, target: TrialTarget, start_host_s: float) -> None:
        self._queue.put(("begin", (index, target, round(start_host_s * 1e9))))

    def end_trial(self, status: str, end_host_s: float | None = None) -> None:
        """End the open trial; `end_host_s` (an abort or a redo) cuts it short of its plan."""
        end_ns = None if end_host_s is None else round(end_host_s * 1e9)
        self._queue.put(("end", (status, end_ns)))

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until the disk thread has handled everything queued so far, including a trial
        that waits for its last late samples (at most `lookback_s` on the recorder's clock)."""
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

    def _offer(self, kind: str, item: Any, n: int, at_ns: tuple[int, int]) -> bool:
        """Queue samples for the disk thread unless it is too far behind (then drop, count:
        which samples, by when they were taken, goes to the disk thread once it has room)."""
        if self._writer is None:
            return False
        stream = "probe" if kind == "frame" else "goniometer"
        if self._queue.qsize() >= self.queue_limit:
            self._count("dropped", n)
            self._unsent_drops[stream].append((*at_ns, n))
            return False
        self._send_drops(stream)
        self._queue.put((kind, item))
        return True

    def _send_drops(self, stream: str, force: bool = False) -> None:
        drops = self._unsent_drops[stream]
        if drops and (force or self._queue.qsize() < self.queue_limit):
            self._unsent_drops[stream] = []
            self._queue.put(("dropped", (stream, drops)))

    @staticmethod
    def _host_ns(aligner: ClockAligner, device_s: FloatArray, arrival_ns: IntArray) -> IntArray:
        """When samples were taken, on the host clock: the aligned device time once the aligner
        has seen enough, else the arrival. A device thread that was held up (a scheduling
        hiccup) stamps late arrivals; the device's own clock says when they belong."""
        if not aligner.ready:
            return arrival_ns
        aligned = np.round(aligner.to_host(device_s) * 1e9).astype(np.int64)
        # A sample is never taken after it arrived: the arrival bounds an estimate still
        # settling. One far before it (a device clock that jumped) is not believed at all;
        # a second or two is what a starved reader's backlog looks like, and is kept.
        believed = arrival_ns - aligned < MAX_DELAY_NS
        return np.where(believed, np.minimum(aligned, arrival_ns), arrival_ns)

    def _timed_out(self, kind: str, err: DeviceError, waited_s: float) -> None:
        self._count(f"{kind}_timeouts")
        if isinstance(err, DeviceDisconnectedError):
            self._say(f"{kind}: {err}")  # the driver saw the port or device go away
            return
        held_up = waited_s > 1.5 * self.read_timeout_s
        if self._watch[kind].on_timeout(self._clock_ns(), held_up) >= 2:
            # Two reads in a row, each back on time, with nothing: the device itself is silent.
            self._say(f"{kind}: {err}")

    def _judge(self, kind: str, verdict: tuple[str, int] | None) -> None:
        if verdict is None:
            return
        what, n = verdict
        with self._lock:
            self._timeouts[kind, what] += n
        if what == "late":
            behind = self._watch[kind].live().behind_s
            self._say(
                f"{kind}: samples arrived up to {behind:.2f} s late: this process was starved "
                "of CPU (or a simulated device fell behind), the device kept sampling"
            )
        else:
            self._say(f"{kind}: was silent for {n} reads of {self.read_timeout_s:g} s")

    def _say(self, problem: str) -> None:
        with self._lock:
            self._last_problem = problem
            self._problems.append(problem)

    def _run_probe(self) -> None:
        probe = self.probe
        while not self._stop.is_set():
            asked = time.monotonic()
            try:
                frame = probe.read(self.read_timeout_s)
            except (DeviceTimeoutError, DeviceDisconnectedError) as err:
                self._timed_out("probe", err, time.monotonic() - asked)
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
            seq = np.array([frame.seq], dtype=np.int64)
            device_s = np.array([frame.device_time_s])
            arrival = np.array([frame.host_time_ns], dtype=np.int64)
            at = self._host_ns(self._probe_clock, device_s, arrival)
            self._judge("probe", self._watch["probe"].on_samples(seq, device_s, arrival, at))
            at_ns = int(at[0])
            self._offer("frame", (at_ns, frame), 1, (at_ns, at_ns))

    def _run_goniometer(self) -> None:
        gonio = self.goniometer
        read_many = getattr(gonio, "read_available", None)
        while not self._stop.is_set():
            asked = time.monotonic()
            try:
                if read_many is not None:
                    samples: list[AngleSample] = read_many(self.read_timeout_s)
                else:
                    samples = [gonio.read(self.read_timeout_s)]
            except (DeviceTimeoutError, DeviceDisconnectedError) as err:
                self._timed_out("goniometer", err, time.monotonic() - asked)
                continue
            except DeviceError as err:
                self._fail(f"goniometer: {err}")
                return
            except Exception as err:
                self._fail(f"goniometer: unexpected {type(err).__name__}: {err}")
                raise
            n = len(samples)
            seq = np.fromiter((a.seq for a in samples), np.int64, n)
            device_s = np.fromiter((a.device_time_s for a in samples), float, n)
            arrival = np.fromiter((a.host_time_ns for a in samples), np.int64, n)
            angle = np.fromiter((a.angle_deg[0] for a in samples), float, n)
            self._angles.extend(arrival.astype(np.float64) * 1e-9, angle)
            self._count("angles", n)
            self._gonio_clock.add_many(device_s, arrival * 1e-9)
            at = self._host_ns(self._gonio_clock, device_s, arrival)
            verdict = self._watch["goniometer"].on_samples(seq, device_s, arrival, at)
            self._judge("goniometer", verdict)
            batch = _Batch(at, seq, arrival, device_s, samples)
            self._offer("angles", batch, n, (int(at[0]), int(at[-1])))

    # -- disk thread ------------------------------------------------------------------------

    def _run_disk(self) -> None:
        disk = _DiskState(self._writer, self.lookback_ns, self.late_grace_ns)
        while True:
            try:
                kind, item = self._queue.get(timeout=0.05)
            except queue.Empty:
                kind, item = "idle", None
            ending = disk.closing is not None and not disk.failed
            if ending and (kind == "stop" or disk.all_past_end(self._clock_ns())):
                self._guarded(disk, self._close, disk)
            if disk.closing is None and disk.deferred and kind != "stop":
                # The trial before has closed: what waited behind it goes on, in order.
                deferred, disk.deferred = disk.deferred, []
                for waiting in deferred:
                    self._step(disk, *waiting)
            if kind == "stop":
                disk.release_syncs()
                return
            if kind == "sync":
                disk.syncs.append(item)
            elif kind != "idle":
                self._step(disk, kind, item)
            if (disk.closing is None and not disk.deferred) or disk.failed:
                disk.release_syncs()

    def _step(self, disk: _DiskState, kind: str, item: Any) -> None:
        """One item, unless it must wait: while a trial waits for its late samples, the
        next trial's begin (and every event after it) waits too, in order, and the samples
        that arrive meanwhile are kept for it."""
        if disk.failed:
            return  # the writer refused once: nothing more goes to it
        if kind in CONTROL and (disk.closing is not None or disk.deferred):
            disk.defer(kind, item)
            return
        self._guarded(disk, self._disk_step, disk, kind, item)

    def _guarded(self, disk: _DiskState, step: Any, *args: Any) -> None:
        try:
            step(*args)
        except (SonojointError, OSError) as err:  # disk full, folder gone, ...
            disk.failed = True
            disk.release_syncs()
            self._fail(f"session writer: {err}")
        except Exception as err:  # a bug: report it, and keep draining so stop() returns
            disk.failed = True
            disk.release_syncs()
            self._fail(f"session writer: unexpected {type(err).__name__}: {err}")

    def _disk_step(self, disk: _DiskState, kind: str, item: Any) -> None:
        if kind == "frame":
            self._count("frames_written", disk.frame(item))
        elif kind == "angles":
            self._count("angles_written", disk.angles(item))
        elif kind == "dropped":
            disk.dropped(*item)
        elif kind == "begin":
            index, target, start_ns = item
            frames, angles = disk.begin(index, target, start_ns, self._snapshot())
            self._count("frames_written", frames)
            self._count("angles_written", angles)
        elif kind == "end":
            disk.end(*item)
            if disk.closing is not None and disk.all_past_end(self._clock_ns()):
                self._close(disk)
        elif kind == "discard":
            disk.discard(item)
        elif kind == "writer":
            disk.writer = item

    def _snapshot(self) -> dict[str, int]:
        """The counters a trial's account takes the difference of (drivers', timeouts')."""
        with self._lock:
            snap = {f"{k}:{v}": n for (k, v), n in self._timeouts.items()}
        for kind, device in (("probe", self.probe), ("goniometer", self.goniometer)):
            h = device.health
            snap[f"{kind}:rejected"] = h.crc_errors + h.truncated
        return snap

    def _close(self, disk: _DiskState) -> None:
        """End the trial waiting in `disk.closing`, with its account."""
        rates = {k: self._rate_hz(disk, k) for k in STREAMS}
        clocks = (("probe", self._probe_clock), ("goniometer", self._gonio_clock))
        clock_map = {k: a.as_dict() for k, a in clocks} if all(a.ready for _, a in clocks) else None
        result = disk.close(rates, self._snapshot(), clock_map)
        if result is None:
            return
        name, status, delivery = result
        with self._lock:
            self._deliveries.append((name, delivery))
            if status == "complete":
                self._n["trials_written"] += 1
                self._n["trials_lossy"] += int(delivery.lossy)
        if disk.writer is not None:
            disk.writer.update_metadata({"clock_alignment": self.clock_alignment()})

    def _rate_hz(self, disk: _DiskState, kind: str) -> tuple[float | None, str]:
        measured = disk.meters[kind].rate_hz()
        if measured is not None:
            return measured, "measured"
        nominal = self.nominal_rates_hz.get(kind)
        if nominal is None and kind == "goniometer":
            nominal = getattr(self.goniometer, "rate_hz", None)
        return (float(nominal), "nominal") if nominal else (None, "unknown")


@dataclass(frozen=True)
class _Batch:
    """Goniometer samples as read in one go, with when each was taken (host ns)."""

    at_ns: IntArray
    seq: IntArray
    arrival_ns: IntArray
    device_s: FloatArray
    samples: list[AngleSample]

    def take(self, rows: IntArray) -> _Batch:
        return _Batch(self.at_ns[rows], self.seq[rows], self.arrival_ns[rows],
                      self.device_s[rows], [self.samples[i] for i in rows.tolist()])  # fmt: skip


class _RateMeter:
    """A stream's rate on its own clock: SEQ numbers per device second since the stream began
    (the lost samples are numbered too, so this is what the device produced, not what came)."""

    def __init__(self, modulus: int) -> None:
        self.modulus = modulus
        self.first_s: float | None = None
        self.last_s = 0.0
        self.last_seq = 0
        self.steps = 0

    def add(self, seq: IntArray, device_s: FloatArray) -> None:
        if self.first_s is None:
            self.first_s, self.last_seq = float(device_s[0]), int(seq[0])
        steps = np.diff(np.concatenate([[self.last_seq], seq])) % self.modulus
        back = steps >= self.modulus // 2
        if np.any(back) or device_s[-1] < self.last_s:  # a restarted device: measure anew
            self.first_s, self.steps = float(device_s[-1]), 0
        else:
            self.steps += int(np.sum(steps))
        self.last_s, self.last_seq = float(device_s[-1]), int(seq[-1])

    def rate_hz(self) -> float | None:
        if self.first_s is None or self.last_s - self.first_s < 1.0:
            return None
        return self.steps / (self.last_s - self.first_s)


class _Tally:
    """One stream's counts in the open trial (written rows, SEQ gaps, gaps in time)."""

    def __init__(self, kind: str, start_ns: int, seq_before: int | None) -> None:
        self.modulus = SEQ_MODULUS[kind]
        self.start_ns = start_ns
        self.received = 0
        self.seq_gaps = 0  # between the rows written
        self.queue_dropped = 0
        # The SEQ of the sample seen just before the trial, and just after it: the samples lost
        # at its edges show as the steps from those to the first and last rows written.
        self.seq_before = seq_before
        self.seq_after: int | None = None
        self.edge_steps = [0, 0]  # SEQ numbers skipped before the first row, after the last
        self.last_seq: int | None = None
        self.first_at_ns: int | None = None
        self.last_at_ns = start_ns
        self.longest_gap_ns = 0
        self.max_late_ns = 0

    def _step(self, a: int, b: int) -> int:
        step = (b - a) % self.modulus
        return step - 1 if 1 <= step < self.modulus // 2 else 0

    def add(self, at_ns: IntArray, seq: IntArray, arrival_ns: IntArray) -> None:
        if not len(at_ns):
            return
        if self.first_at_ns is None:
            self.first_at_ns = int(at_ns[0])
            if self.seq_before is not None:
                self.edge_steps[0] = self._step(self.seq_before, int(seq[0]))
        self.received += len(at_ns)
        seqs = seq if self.last_seq is None else np.concatenate([[self.last_seq], seq])
        steps = np.diff(seqs) % self.modulus
        steps = steps[(steps >= 1) & (steps < self.modulus // 2)]
        self.seq_gaps += int(np.sum(steps - 1))
        gaps = np.diff(np.concatenate([[self.last_at_ns], at_ns]))
        self.longest_gap_ns = max(self.longest_gap_ns, int(np.max(gaps)))
        self.max_late_ns = max(self.max_late_ns, int(np.max(arrival_ns - at_ns)))
        self.last_seq, self.last_at_ns = int(seq[-1]), int(at_ns[-1])

    def delivery(
        self, end_ns: int, duration_s: float, rate: tuple[float | None, str],
        rejected: int, timeouts: int, late_timeouts: int,
    ) -> StreamDelivery:  # fmt: skip
        rate_hz, source = rate
        last_gap = end_ns - self.last_at_ns
        if self.seq_after is not None and self.last_seq is not None:
            self.edge_steps[1] = self._step(self.last_seq, self.seq_after)
        gaps = self.seq_gaps
        if rate_hz is not None and self.first_at_ns is not None:
            # An edge step also spans samples taken outside the trial (the one seen before it
            # may be long before, if the queue dropped those between): only as many as the
            # device took between the trial's edge and the first (last) row count.
            head = (self.first_at_ns - self.start_ns) * 1e-9 * rate_hz
            tail = (end_ns - self.last_at_ns) * 1e-9 * rate_hz
            gaps += min(self.edge_steps[0], round(head)) + min(self.edge_steps[1], round(tail))
        return StreamDelivery(
            rate_hz=rate_hz, rate_source=source,
            expected=None if rate_hz is None else round(duration_s * rate_hz),
            received=self.received, seq_gaps=gaps, queue_dropped=self.queue_dropped,
            rejected=rejected, timeouts=timeouts, late_timeouts=late_timeouts,
            longest_gap_s=max(self.longest_gap_ns, last_gap) * 1e-9,
            max_late_s=self.max_late_ns * 1e-9,
        )  # fmt: skip


class _DiskState:
    """The disk thread's view: the trial window, the recent unwritten samples, the takes, and
    the counts of the open trial."""

    def __init__(self, writer: SessionWriter | None, lookback_ns: int, grace_ns: int) -> None:
        self.writer = writer
        self.lookback_ns = lookback_ns
        self.grace_ns = grace_ns
        self.window: tuple[int, int] | None = None  # host ns [start, end) of the open trial
        self.open = False
        # (host ns when taken, sample) of the last `lookback_ns` not written
        self.frames_back: deque[tuple[int, Frame]] = deque()
        self.angles_back: deque[_Batch] = deque()  # batches, with the samples not written
        self.recordings: dict[int, int] = {}  # trial index -> its latest recording number
        self.current = 0  # the recording number of the open trial
        self.failed = False
        self.meters = {k: _RateMeter(SEQ_MODULUS[k]) for k in STREAMS}
        self.latest_ns = dict.fromkeys(STREAMS, 0)  # the newest sample seen, when taken
        self.tally: dict[str, _Tally] = {}
        self.start_snapshot: dict[str, int] = {}
        self.closing: tuple[str, int] | None = None  # (status, end ns) of a trial ending
        self.deferred: list[tuple[str, Any]] = []  # events waiting for that trial to close
        self.keep_from_ns: int | None = None  # a deferred trial's start: keep samples from it
        self.syncs: list[threading.Event] = []

    def defer(self, kind: str, item: Any) -> None:
        self.deferred.append((kind, item))
        if kind == "begin" and self.keep_from_ns is None:
            self.keep_from_ns = int(item[2])

    def _oldest_kept(self, newest_ns: int) -> int:
        floor = newest_ns - self.lookback_ns
        return floor if self.keep_from_ns is None else min(floor, self.keep_from_ns)

    def _inside(self, host_ns: int) -> bool:
        w = self.window
        return w is not None and w[0] <= host_ns < w[1]

    def _keep(self, at_ns: int, frame: Frame) -> None:
        back = self.frames_back
        back.append((at_ns, frame))
        oldest = self._oldest_kept(at_ns)
        while back and back[0][0] < oldest:
            back.popleft()

    def _after_end(self, stream: str, at_ns: IntArray, seq: IntArray) -> None:
        """The first SEQ seen after the open trial's end (before or after the protocol said it
        ended): with the last one written, it shows what the trial lost at its end."""
        tally = self.tally.get(stream)
        if not self.open or self.window is None or tally is None or tally.seq_after is not None:
            return
        after = np.flatnonzero(at_ns >= self.window[1])
        if len(after):
            tally.seq_after = int(seq[after[0]])

    def frame(self, item: tuple[int, Frame]) -> int:
        at_ns, frame = item
        self.meters["probe"].add(np.array([frame.seq]), np.array([frame.device_time_s]))
        self.latest_ns["probe"] = at_ns
        self._after_end("probe", np.array([at_ns]), np.array([frame.seq]))
        if self.writer is not None and self._inside(at_ns):
            self._write_frames([(at_ns, frame)])
            return 1
        self._keep(at_ns, frame)
        return 0

    def _write_frames(self, items: list[tuple[int, Frame]]) -> None:
        assert self.writer is not None
        for _, f in items:
            self.writer.add_frame(f)
        at = np.array([a for a, _ in items], dtype=np.int64)
        seq = np.array([f.seq for _, f in items], dtype=np.int64)
        arrival = np.array([f.host_time_ns for _, f in items], dtype=np.int64)
        self.tally["probe"].add(at, seq, arrival)

    def angles(self, batch: _Batch) -> int:
        self.meters["goniometer"].add(batch.seq, batch.device_s)
        self.latest_ns["goniometer"] = int(batch.at_ns[-1])
        self._after_end("goniometer", batch.at_ns, batch.seq)
        w = self.window
        if w is None or self.writer is None:
            inside = np.zeros(len(batch.at_ns), dtype=bool)
        else:
            inside = (batch.at_ns >= w[0]) & (batch.at_ns < w[1])
        written = int(np.count_nonzero(inside))
        if written:
            self._write_angles(batch.take(np.flatnonzero(inside)))
        if written < len(inside):
            kept = batch if not written else batch.take(np.flatnonzero(~inside))
            self.angles_back.append(kept)
            oldest = self._oldest_kept(int(batch.at_ns[-1]))
            while self.angles_back and self.angles_back[0].at_ns[-1] < oldest:
                self.angles_back.popleft()
        return written

    def _write_angles(self, batch: _Batch) -> None:
        assert self.writer is not None
        self.writer.add_angles(batch.samples)
        self.tally["goniometer"].add(batch.at_ns, batch.seq, batch.arrival_ns)

    def dropped(self, stream: str, drops: list[tuple[int, int, int]]) -> None:
        """Samples the queue refused: those taken inside the open trial count against it (of a
        batch that straddles its edge, the share inside)."""
        tally, w = self.tally.get(stream), self.window
        if tally is None or w is None:
            return
        for first, last, n in drops:
            if last <= first:
                tally.queue_dropped += n if w[0] <= first < w[1] else 0
            else:
                overlap = min(last, w[1]) - max(first, w[0])
                tally.queue_dropped += round(n * max(0, overlap) / (last - first))

    def begin(
        self, index: int, target: TrialTarget, start_ns: int, snapshot: dict[str, int]
    ) -> tuple[int, int]:
        if self.writer is None:
            return 0, 0
        if self.open:
            self.writer.end_trial("aborted")  # a begin without an end: the protocol skipped it
        self.keep_from_ns = None
        number = self.writer.begin_trial(index, target, start_ns)
        self.recordings[index] = number
        self.current = number
        self.open = True
        self.window = (start_ns, start_ns + round(target.duration_s * 1e9))
        before_frames = [f.seq for a, f in self.frames_back if a < start_ns]
        before_angles = [int(b.seq[b.at_ns < start_ns][-1]) for b in self.angles_back
                         if np.any(b.at_ns < start_ns)]  # fmt: skip
        self.tally = {
            "probe": _Tally("probe", start_ns, before_frames[-1] if before_frames else None),
            "goniometer": _Tally(
                "goniometer", start_ns, before_angles[-1] if before_angles else None
            ),
        }
        self.start_snapshot = snapshot
        frames = [(a, f) for a, f in self.frames_back if self._inside(a)]
        n_angles = 0
        for batch in self.angles_back:
            rows = np.flatnonzero((batch.at_ns >= self.window[0]) & (batch.at_ns < self.window[1]))
            if len(rows):
                self._write_angles(batch.take(rows))
                n_angles += len(rows)
        self.frames_back.clear()
        self.angles_back.clear()
        if frames:
            self._write_frames(frames)
        return len(frames), n_angles

    def end(self, status: str, end_ns: int | None) -> None:
        """The protocol ended the trial: it closes once its late samples are in (`close`)."""
        if self.writer is None or not self.open or self.window is None:
            self.window = None
            return
        start, planned_end = self.window
        end = planned_end if end_ns is None else max(start, min(planned_end, end_ns))
        if end != planned_end:  # cut short: what came after it was written, its edge is moot
            for tally in self.tally.values():
                tally.seq_after = None
        self.window = (start, end)
        self.closing = (status, end)

    def all_past_end(self, now_ns: int) -> bool:
        """Every stream has delivered a sample taken after the trial's end, or it waited long
        enough (`grace_ns` on the recorder's clock): nothing more of the trial will come."""
        if self.closing is None:
            return False
        end = self.closing[1]
        return all(t >= end for t in self.latest_ns.values()) or now_ns >= end + self.grace_ns

    def close(
        self,
        rates: dict[str, tuple[float | None, str]],
        snapshot: dict[str, int],
        clock_map: dict[str, dict[str, float]] | None,
    ) -> tuple[str, str, TrialDelivery] | None:
        closing, self.closing = self.closing, None
        window, self.window = self.window, None
        if closing is None or window is None or self.writer is None or not self.open:
            return None
        status, end = closing
        start = window[0]
        # A trial cut short (a redo, an abort) took in what came before its end was known.
        end = max(end, *(t.last_at_ns for t in self.tally.values()))
        duration_s = (end - start) * 1e-9

        def diff(key: str) -> int:
            return snapshot.get(key, 0) - self.start_snapshot.get(key, 0)

        streams = {
            k: self.tally[k].delivery(
                end, duration_s, rates[k], diff(f"{k}:rejected"), diff(f"{k}:silent"),
                diff(f"{k}:late"),
            )
            for k in STREAMS
        }  # fmt: skip
        delivery = TrialDelivery(duration_s, streams["probe"], streams["goniometer"])
        self.open = False
        name = self.writer.trial_name(self.current)
        self.writer.end_trial(status, delivery, clock_map)
        return name, status, delivery

    def release_syncs(self) -> None:
        for event in self.syncs:
            event.set()
        self.syncs = []

    def discard(self, index: int) -> None:
        number = self.recordings.get(index)
        if self.writer is not None and number is not None:
            self.writer.set_trial_status(number, "redone")
