"""The soft real-time loop: frames in, angle frames out, at whatever rate the frames arrive.

Per iteration: read a frame (timeout: one frame period), estimate (`Estimator.observe`: track
with the health checks, features, predict), measure health, update the state machine, send the
fault frames the transition calls for, send the angle frame (Valid only in RUNNING), with
`link.poll()` before the decision and after the send (it reads the exoskeleton's heartbeat, so
its timeout is judged on this frame, and sends ours at 10 Hz: a loop that hangs stops its
heartbeat), and last the frame's drift control (`Estimator.settle`: keyframe registration),
which the next frame tracks from but this frame's angle need not wait for. When no frame comes,
the iteration still runs, on the read's timeout: that is how stale frames are noticed, and the
heartbeat keeps going.

Time: latency is measured on the host clock (`Frame.host_time_ns` to just after the angle
frame's send). Everything the state machine and the bus see (stale detection, heartbeat
schedule, time in each state) runs on the loop's *time base*: the wall clock for a live probe,
or stream time for sources replayed faster than real time (frame device times, advanced by the
read timeout when no frame comes), so a replay behaves as the same session would live.

Memory: everything is allocated at start (histogram, image buffer, counters); the only lists are
the transitions (capped) and what a caller's `on_iteration` hook keeps.

Nothing is only logged: CAN send errors are counted here and by the link, and reach the state
machine through `CanLink.status` on the next iteration.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol

from firmware_py.cores import with_one_blas_thread
from firmware_py.estimation.estimator import Estimate, Estimator
from hal import can_wire as wire
from hal.can_link import CanLink, CanSendError, LinkStatus
from hal.device import ClockNs
from hal.errors import DeviceDisconnectedError, DeviceError
from hal.types import Frame, GreyImage
from hal.video_source import EndOfStreamError

from .health import ImageCheck, ImageCheckConfig, ImageClock, LatencyHistogram
from .plausibility import ImageContent, PlausibilityConfig
from .registration import (
    Registration,
    RegistrationConfig,
    RegistrationError,
    reacquire_verified,
    register,
)
from .state import Health, StateConfig, StateMachine, Transition
from .watchdog import Watchdog

TimeBase = Literal["wall", "stream"]
MAX_TRANSITIONS = 1000  # kept for the report; beyond that only counted
MAX_PENDING_FAULTS = 8


class FrameSource(Protocol):
    """Anything that hands out frames like a HAL probe."""

    def read(self, timeout_s: float) -> Frame: ...


@dataclass(frozen=True, slots=True)
class LoopConfig:
    period_s: float = 1 / 63  # nominal frame period: read timeout and per-frame deadline
    stale_periods: int = 2  # N: no frame for more than N periods is stale
    time_base: TimeBase = "wall"
    max_seconds: float | None = None  # stop after this much time (on the time base)
    max_frames: int | None = None
    # No frame older than this many periods (from imaging to its angle's CAN send, on the
    # host clock) is sent Valid, on the wall time base; frames older than it are skipped while
    # a newer one waits. Behind (a late frame, or frames skipped to reach it) for
    # `late_window` frames in a row: DEGRADED (IMAGE_TOO_OLD).
    # Start-up registration is tried on this many frames (1 s at 63 Hz) before the node
    # refuses to run (FAULT, REGISTRATION_FAILED): a poor first frame is not a poor placement.
    startup_attempts: int = 63
    max_age_periods: float = 2.0
    late_window: int = 6
    # Of the model's kept points: the share the re-verification accepts (registration.py),
    # so that a frame verified with a quarter of its points is not refused for that at once.
    min_healthy_share: float = 0.25
    min_healthy_points: int = 20
    angle_limit_deg: float = 100.0  # beyond the physiological range: out of range
    exo_heartbeat: bool = True  # act on the exoskeleton's heartbeat (False: benches, no exo)
    watchdog_periods: float | None = 5.0  # an iteration longer than this many periods: DEGRADED
    image: ImageCheckConfig = field(default_factory=ImageCheckConfig)
    state: StateConfig = field(default_factory=StateConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    plausibility: PlausibilityConfig = field(default_factory=PlausibilityConfig)

    @property
    def max_age_s(self) -> float:
        """The age bound: no frame older than this leaves Valid (wall time base)."""
        return self.max_age_periods * self.period_s


@dataclass(frozen=True, slots=True)
class Iteration:
    """What one iteration did, for the `on_iteration` hook (tests, the simulated exoskeleton)."""

    index: int
    t_s: float  # on the loop's time base
    frame: Frame | None
    estimate: Estimate | None
    health: Health
    state: wire.State  # what its angle frame said (at the send)
    transition: Transition | None
    angle_sent: bool  # an angle frame left (the send did not fail)
    valid: bool  # ... flagged valid
    latency_ms: float | None  # frame host time to just after its angle frame was sent, or None
    # From imaging (the device's time stamp on the host clock) to just before the angle
    # frame's send, or None without a frame; on the stream time base, from the frame's receipt.
    image_age_ms: float | None = None
    report: wire.AngleReport | None = None  # what the angle frame said (None: none sent)
    counter: int | None = None  # the angle frame's E2E alive counter (None: none sent)
    skipped: int = 0  # late frames passed over before this one
    reverified: bool | None = None  # this frame re-acquired and verified the points: passed?
    cause: wire.ErrorCode = wire.ErrorCode.NO_ERROR  # what holds DEGRADED or FAULT (at the send)


@dataclass
class RunStats:
    frames: int = 0
    iterations: int = 0
    timeouts: int = 0
    disconnects: int = 0
    overruns: int = 0  # iterations whose work took longer than a frame period
    reacquisitions: int = 0  # verified re-acquisitions the loop ran after an interruption
    reverify_failures: int = 0  # ... that did not pass (the angle stayed not valid)
    late_skipped: int = 0  # frames older than the age bound, passed over for a newer one
    late_frames: int = 0  # frames processed but older than the bound at their send
    jumps: int = 0  # estimates that jumped as no wrist moves (each starts a hold)
    geometry_changes: int = 0  # frames of another size than the model's (FAULT)
    startup_retries: int = 0  # frames the start-up registration refused before one passed
    quality_sum: float = 0.0  # of the angle frames' quality, over the frames with an estimate
    quality_min: float = math.inf
    angle_frames_sent: int = 0
    valid_frames_sent: int = 0
    can_send_errors: int = 0
    fault_frames_sent: int = 0
    fault_frames_lost: int = 0  # pending fault frames dropped (queue full)
    watchdog_expiries: int = 0  # iterations that took longer than the watchdog limit
    watchdog_blocked: int = 0  # expiries that could not act (the loop held the send lock)
    wall_s: float = 0.0
    time_base_s: float = 0.0
    # How far the frames ran ahead of the device's clock: the largest (device time since the
    # first frame) - (host time since then). About 0 for a live or paced source (a frame
    # cannot arrive before it was imaged), the replay's head start for a fast one.
    device_lead_s: float = 0.0
    state_iterations: dict[str, int] = field(default_factory=dict)
    state_seconds: dict[str, float] = field(default_factory=dict)
    transitions: list[tuple[float, str, str, str]] = field(default_factory=list)
    n_transitions: int = 0
    registration: Registration | None = None
    stop_reason: str = ""


class RuntimeLoop:
    """One source, one estimator, one link. `run()` until `request_stop()` (or a limit)."""

    def __init__(
        self,
        source: FrameSource,
        estimator: Estimator,
        link: CanLink,
        config: LoopConfig | None = None,
        on_iteration: Callable[[Iteration], None] | None = None,
        clock_ns: ClockNs = time.monotonic_ns,
    ) -> None:
        self.source = source
        self.estimator = estimator
        self.link = link
        self.config = config or LoopConfig()
        self.on_iteration = on_iteration
        self._clock_ns = clock_ns
        self.sm = StateMachine(self.config.state)
        self.images = ImageCheck(self.config.image)
        self.latency = LatencyHistogram()
        # Imaging to CAN send: the bins of the latency histogram reach 100 ms; a backlog's age
        # lands in the overflow bin, and its true size in `max_ms`.
        self.age = LatencyHistogram()
        self.image_clock = ImageClock()
        keyframes = estimator.tracker.keyframes
        self.content = ImageContent(
            keyframes.images, self.config.period_s, self.config.plausibility
        )
        self._shape = keyframes.images[0].shape
        # Set by every interruption (a condition on the image or the estimate, a gap, skipped
        # frames): the next clean frame re-acquires every point and verifies it forward-backward
        # before its angle may be valid ("recovery is verified, not timed").
        self._interrupted = False
        self._late_streak = 0
        self._skipped = 0
        self._last_report: wire.AngleReport | None = None
        # The last two estimates of consecutive tracked frames (t, angle), for the jump test,
        # and the end of the hold after a jump (`_implausible`).
        self._trajectory: deque[tuple[float, float]] = deque(maxlen=2)
        self._hold_until_s = -math.inf
        # Each frame's whole work, the drift control after the send included: the margin to
        # the frame period (the deadline) that the latency alone no longer shows.
        self.work = LatencyHistogram()
        self.stats = RunStats(
            state_iterations={s.name: 0 for s in wire.State},
            state_seconds={s.name: 0.0 for s in wire.State},
        )
        self.n_kept = int(estimator.kept.sum())
        self._stop = False
        self._pending: deque[Transition] = deque()
        self._t_s = 0.0
        self._last_frame_t_s = 0.0
        self._last_device_t: float | None = None
        self._first_frame: tuple[float, int] | None = None  # (device s, host ns)
        self._last_angle = 0.0
        self._last_angle_t: float | None = None
        self._velocity = 0.0
        # The state machine and the link are shared with the watchdog thread: the loop holds
        # this lock while it decides and sends (never while it reads, estimates or runs hooks).
        self._lock = threading.Lock()
        self.watchdog: Watchdog | None = None
        if self.config.watchdog_periods is not None:
            limit_s = self.config.watchdog_periods * self.config.period_s
            self.watchdog = Watchdog(limit_s, self._on_watchdog)
        self._disconnected = False
        self._iteration = 0
        self._wall0 = time.monotonic()
        self._t0_ns = clock_ns()

    # -- control --------------------------------------------------------------------------

    def request_stop(self) -> None:
        """Safe from a signal handler: only sets a flag, read at the top of each iteration."""
        self._stop = True

    @property
    def state(self) -> wire.State:
        return self.sm.state

    def start(self, first: Frame, final: bool = True) -> Registration:
        """Start-up registration on `first`, then READY -> RUNNING. Raises `RegistrationError`
        if the registration is too poor, after telling the bus (FAULT, REGISTRATION_FAILED)
        unless another frame is still to be tried (`final` False: the bus hears BOOT)."""
        self.link.state = self.sm.state
        try:
            registration = register(self.estimator, first.pixels, self.config.registration)
        except Exception:
            if not final:
                self._heartbeat()  # BOOT: a node that is starting, not a silent one
                raise
            transition = self.sm.fault(wire.ErrorCode.REGISTRATION_FAILED)
            if transition is not None:
                self._pending.append(transition)
            self._send_pending()
            self.link.state = self.sm.state
            try:  # now, not when the schedule says: a BOOT heartbeat may have just gone out
                self.link.send_heartbeat(self.sm.state)
            except CanSendError:
                self.stats.can_send_errors += 1
            raise
        self.stats.registration = registration
        self._note(self.sm.boot_done())
        self._note(self.sm.start())
        self._last_device_t = first.device_time_s
        self._wall0 = time.monotonic()
        self._t0_ns = self._clock_ns()
        return registration

    @with_one_blas_thread
    def run(self, first: Frame | None = None) -> RunStats:
        """Read the first frame (if not given), register, and loop until stopped."""
        if first is None:
            first = self.source.read(max(self.config.period_s * 50, 1.0))
        first = self._start_on_a_good_frame(first)
        if self.watchdog is not None:
            self.watchdog.start()
        try:
            self._process(first)
            while not self._stop and not self._limit_reached():
                self.step()
        except EndOfStreamError:
            self.stats.stop_reason = "end of stream"
        finally:
            self.finish()
        return self.stats

    def _start_on_a_good_frame(self, first: Frame) -> Frame:
        """`start` on `first`, or on one of the next `startup_attempts - 1` frames: the first
        frame may show a posture far from every keyframe while a later one registers (two of
        the 22 real test clips refused their first frame and registered 0.4 s later). Returns
        the frame that registered; raises as `start` does once the last has failed."""
        attempts = max(1, self.config.startup_attempts)
        frame = first
        for attempt in range(1, attempts + 1):
            try:
                self.start(frame, final=attempt == attempts)
                return frame
            except RegistrationError:
                if attempt == attempts:
                    raise
            self.stats.startup_retries += 1
            try:
                frame = self.source.read(max(self.config.period_s * 50, 1.0))
            except DeviceError:  # no next frame (a recording ended, the probe went): refuse now
                self.start(frame, final=True)
        raise AssertionError("unreachable")  # the loop returns or raises

    def _limit_reached(self) -> bool:
        c = self.config
        if c.max_frames is not None and self.stats.frames >= c.max_frames:
            self.stats.stop_reason = "max frames"
            return True
        if c.max_seconds is not None and self._t_s >= c.max_seconds:
            self.stats.stop_reason = "max seconds"
            return True
        return False

    def finish(self) -> None:
        """To STOPPED: the error reset if it leaves an alarm, then a last angle frame and a
        heartbeat that say STOPPED. Send errors here are counted, never raised."""
        if not self.stats.stop_reason:
            self.stats.stop_reason = "stop requested" if self._stop else "error"
        if self.watchdog is not None:
            self.watchdog.stop()
        self.stats.wall_s = time.monotonic() - self._wall0
        self.stats.time_base_s = self._t_s
        transition = self.sm.stop()
        if transition is None:
            return
        self._note(transition)
        self._send_pending()
        self._send_angle(valid=False, stale=False, out_of_range=False)
        self.link.state = self.sm.state
        try:
            self.link.send_heartbeat(self.sm.state)
        except CanSendError:
            self.stats.can_send_errors += 1

    # -- one iteration --------------------------------------------------------------------

    def step(self) -> Iteration:
        """Read one frame (or time out) and process it."""
        if self.watchdog is not None:
            self.watchdog.kick()
        try:
            frame: Frame | None = self.source.read(self.config.period_s)
            self._disconnected = False
        except EndOfStreamError:
            raise
        except DeviceDisconnectedError:
            frame = None
            self._disconnected = True  # the driver knows the probe is gone: stale at once
            self.stats.disconnects += 1
        except DeviceError:
            frame = None  # a timeout, or a frame the driver could not use
            self.stats.timeouts += 1
        if frame is not None:
            frame = self._newest(frame)
        return self._process(frame)

    def _newest(self, frame: Frame) -> Frame:
        """`frame`, or a newer one if it is already older than the age bound and more wait.

        A loop that fell behind must not work through a backlog: each late frame would be
        estimated and sent (not valid) one period late, and it would stay behind. So while the
        frame in hand is too old, the next is read at once (as long as one is waiting, and for
        at most one frame period), and the old one is counted and passed over. Skipping breaks
        the frame-to-frame tracking, so the frame kept is an interruption's end: its points are
        re-acquired and verified (`_process`)."""
        self.image_clock.observe(frame.device_time_s, frame.host_time_ns)
        if self.config.time_base != "wall":
            return frame  # a replay faster than real time is never late
        bound_s = self.config.max_age_s
        deadline = time.perf_counter() + self.config.period_s
        while (
            self.image_clock.age_s(frame.device_time_s, self._clock_ns()) > bound_s
            and time.perf_counter() < deadline
        ):
            try:
                newer = self.source.read(0.001)
            except DeviceError:  # nothing waiting (or the source ended): keep this one
                break
            self.image_clock.observe(newer.device_time_s, newer.host_time_ns)
            self.stats.late_skipped += 1
            self._skipped += 1
            self._interrupted = True
            frame = newer
        return frame

    def _advance_time(self, frame: Frame | None) -> float:
        """The time base: wall clock, or stream time (device time steps, timeout steps)."""
        previous = self._t_s
        if self.config.time_base == "wall":
            self._t_s = (self._clock_ns() - self._t0_ns) * 1e-9
        elif frame is None:
            self._t_s += self.config.period_s
        else:
            dt = self.config.period_s
            if self._last_device_t is not None:
                step = frame.device_time_s - self._last_device_t
                if 0.0 < step < 1.0:  # a device clock that jumps or repeats is not trusted
                    dt = step
            self._last_device_t = frame.device_time_s
            if self._iteration > 0:
                self._t_s += dt
        return self._t_s - previous

    def _process(self, frame: Frame | None) -> Iteration:
        c = self.config
        work_start = time.perf_counter()
        dt = self._advance_time(frame)
        state_before = self.sm.state
        self.stats.state_seconds[state_before.name] += dt
        estimate = None
        reverified: bool | None = None
        frame_late = False
        age_s: float | None = None
        # No frame for longer than the stale bound: with no frame now, stale; with one, the
        # frame after a gap, which ends an interruption.
        gap = self._t_s - self._last_frame_t_s > c.stale_periods * c.period_s + 1e-9
        if frame is None:
            stale = self._disconnected or gap
            if stale:
                self._interrupted = True
            health = Health(frame=False, stale=stale)
            out_of_range = False
        elif frame.pixels.shape != self._shape:
            return self._geometry_changed(frame, work_start)
        else:
            self.stats.frames += 1
            self._last_frame_t_s = self._t_s
            self._measure_lead(frame)
            pixels = frame.pixels
            blank = self.images.blank(pixels)
            frozen = self.images.frozen(pixels)
            if gap:
                self._interrupted = True
                self.content.forget()
            unexpected = self.content.judge(pixels)
            continuous = not self._interrupted
            holding = self._t_s < self._hold_until_s
            if self._interrupted and not (blank or frozen or unexpected or holding):
                estimate, reverified = self._reverify(pixels)
            else:
                estimate = self.estimator.observe(pixels, self._t_s)
                if estimate.reacquired:  # the tracker's own, after a pause: verify it too
                    estimate, reverified = self._reverify(pixels)
                    continuous = False
            angle = estimate.angle_deg
            out_of_range = not (math.isfinite(angle) and abs(angle) <= c.angle_limit_deg)
            quality = self._quality(estimate)
            # A jump on a frame that shows no tissue, or not the calibrated tissue, is that
            # fault's; one on a frame that looks right is the stream's (a replay, a cut), even if
            # tracking across it lowered the quality. A replay seen as such is one too.
            explained = blank or frozen or self.content.unlike
            implausible = self._implausible(angle, continuous, explained)
            if self.content.replayed:
                self._hold(c.plausibility.jump_hold_s)
            holding = self._t_s < self._hold_until_s
            age_s = self.image_clock.age_s(frame.device_time_s, self._clock_ns())
            frame_late = c.time_base == "wall" and age_s > c.max_age_s
            self.stats.late_frames += int(frame_late)
            # Behind: this frame is too old, or older ones had to be skipped to reach it. A
            # short spell costs only those frames' validity; a longer one is a state.
            behind = frame_late or self._skipped > 0
            self._late_streak = self._late_streak + 1 if behind else 0
            health = Health(
                frame=True,
                late=self._late_streak >= c.late_window,
                blank=blank,
                frozen=frozen,
                unexpected=unexpected,
                too_few_points=estimate.n_healthy
                < max(c.min_healthy_points, c.min_healthy_share * self.n_kept),
                low_quality=quality < c.plausibility.min_quality,
                implausible=implausible,
                holding=holding,
                unverified=reverified is False,
                out_of_range=out_of_range,
            )
            self._update_angle(angle)
            if _image_condition(health):
                self._interrupted = True  # verified again on the next clean frame
                # The replay check compares a frame with its predecessor: only an unbroken run
                # of good frames is a reference (after a freeze or a mirror, the next live frame
                # is far from the last one and looks like a replay of some older frame).
                self.content.forget()
        with self._lock:
            # What the bus says now, not at the end of the last iteration: the exoskeleton's
            # heartbeat timeout is judged on this very frame (a poll sends our heartbeat only
            # when it is due, so polling twice an iteration changes nothing else).
            self._heartbeat()
            health = dataclasses.replace(health, **self._link_health())
            transition = self.sm.update(health)
            self._note(transition)
            self._send_pending()
            # The state the angle frame carries: the watchdog thread may change it before
            # this iteration's record is made, and the record must say what was sent.
            sent_state, sent_cause = self.sm.state, self.sm.cause
            sent = valid = False
            counter = None
            if frame is not None or health.stale:
                valid = self.sm.valid_now and frame is not None and not frame_late
                if frame is not None:  # its age just before the send, for the report
                    age_s = self._age_before_send(frame)
                    if c.time_base == "wall" and age_s > c.max_age_s:
                        valid = False  # the pending fault frames took the last of its time
                counter = self._send_angle(valid, health.stale, out_of_range, estimate)
                sent = counter is not None
            latency_ms = None
            if frame is not None:
                latency_ms = (self._clock_ns() - frame.host_time_ns) * 1e-6
                self.latency.add(latency_ms)
                if age_s is not None:
                    self.age.add(age_s * 1e3)
            self._heartbeat()
        if frame is not None:
            # The drift control of this frame, after its angle is out: off the latency path,
            # inside the iteration (the deadline and the watchdog cover it).
            self.estimator.settle()
        self.stats.iterations += 1
        self.stats.state_iterations[self.sm.state.name] += 1
        if frame is not None:
            work_s = time.perf_counter() - work_start
            self.work.add(work_s * 1e3)
            if work_s > c.period_s:
                self.stats.overruns += 1
        record = Iteration(
            self._iteration, self._t_s, frame, estimate, health, sent_state, transition,
            sent, valid and sent, latency_ms, None if age_s is None else age_s * 1e3,
            self._last_report if sent else None, counter, self._skipped, reverified, sent_cause,
        )  # fmt: skip
        return self._emit(record)

    def _emit(self, record: Iteration) -> Iteration:
        """The iteration is over: counters for the next, then the caller's hook."""
        self._skipped = 0
        self._iteration += 1
        if self.on_iteration is not None:
            self.on_iteration(record)
        return record

    def _age_before_send(self, frame: Frame) -> float:
        """The frame's age now (wall time base), or since its receipt (stream time base: a
        replay's device times run ahead of the host clock, so only the host part is an age)."""
        now_ns = self._clock_ns()
        if self.config.time_base == "wall":
            return self.image_clock.age_s(frame.device_time_s, now_ns)
        return (now_ns - frame.host_time_ns) * 1e-9

    def _reverify(self, pixels: GreyImage) -> tuple[Estimate, bool]:
        """Re-acquire every point on `pixels` and verify each forward-backward (the start-up
        registration's check, registration.py); the estimate from the points found. Passed:
        the interruption is over, and this frame counts towards recovery like any other."""
        result = reacquire_verified(self.estimator, pixels, self.config.registration)
        self.stats.reacquisitions += 1
        self.stats.reverify_failures += int(not result.passed)
        self._interrupted = not result.passed
        return self.estimator.estimate(reacquired=True), result.passed

    def _quality(self, estimate: Estimate) -> float:
        """The estimate's overall quality (points, LK residual, features' range; quality.py),
        or the healthy share for a model file without the quality reference."""
        if estimate.quality is not None:
            return estimate.quality.overall
        return estimate.n_healthy / self.n_kept if self.n_kept else 0.0

    def _implausible(self, angle: float, continuous: bool, explained: bool) -> bool:
        """Did the estimate move in a way no wrist moves? Judged only between consecutive
        tracked frames (`continuous`): after an interruption the angle may have moved while
        nothing was measured.

        Two tests: the rate since the last frame (`max_rate_deg_s`), and the jump off the
        recent trajectory (the angle extrapolated from the last two frames, `max_jump_deg`).
        A jump on a frame that otherwise looks right (not `explained` by a blank or frozen
        image, or one unlike every keyframe) is a stream that jumped: frames dropped without a
        gap in their time stamps, or a bridge replaying its buffer. After a replay's first
        frame the frames run on smoothly, the wrong moment, and nothing in them tells
        (re-encoded, they are not even close copies of the originals): so such a jump starts
        a hold, `jump_hold_s` (the longest replay defended against) during which Valid stays
        off (`Health.holding`), and after which it returns only through the usual verified
        re-acquisition."""
        c = self.config.plausibility
        history = self._trajectory
        jumped = False
        # Frames come one period apart; their time stamps may not (a recording's clock ticks
        # in 10 ms, so its steps read 10 and 20 ms in turn): a step shorter than a period is
        # taken as one period, and only a step of over 1.5 periods (frames lost) is a longer one.
        period_s = self.config.period_s
        if continuous and math.isfinite(angle) and history:
            t1, a1 = history[-1]
            dt = max(self._t_s - t1, period_s)
            jumped = abs(angle - a1) / dt > c.max_rate_deg_s
            if len(history) == 2 and not jumped and dt <= 1.5 * period_s:
                a0 = history[0][1]
                jumped = abs(angle - (2 * a1 - a0)) > c.max_jump_deg
        if jumped or not continuous or not math.isfinite(angle):
            history.clear()
        elif history and self._t_s - history[-1][0] > 1.5 * period_s:
            history.clear()  # frames lost: the line through the last two is no prediction
        if math.isfinite(angle) and not jumped:
            history.append((self._t_s, angle))
        if jumped:
            self.stats.jumps += 1
            if not explained:
                self._hold(c.jump_hold_s)
        return jumped

    def _hold(self, seconds: float) -> None:
        """Valid stays off for `seconds` from now (`Health.holding`), however the frames look."""
        self._hold_until_s = max(self._hold_until_s, self._t_s + seconds)

    def _geometry_changed(self, frame: Frame, work_start: float) -> Iteration:
        """A frame of another size than the model's: the probe's depth or the crop changed
        under a running model, which cannot track it. FAULT (GEOMETRY_CHANGED, latched: the
        model must be re-checked or recalibrated), angle frames not valid, heartbeat on."""
        self.stats.geometry_changes += 1
        health = Health(frame=True, **self._link_health())
        with self._lock:
            transition = self.sm.fault(wire.ErrorCode.GEOMETRY_CHANGED)
            self._note(transition)
            self._send_pending()
            counter = self._send_angle(valid=False, stale=False, out_of_range=False)
            self._heartbeat()
        self.stats.iterations += 1
        self.stats.state_iterations[self.sm.state.name] += 1
        self.work.add((time.perf_counter() - work_start) * 1e3)
        record = Iteration(
            self._iteration, self._t_s, frame, None, health, self.sm.state, transition,
            counter is not None, False, None, None,
            self._last_report if counter is not None else None, counter, self._skipped, None,
            self.sm.cause,
        )  # fmt: skip
        return self._emit(record)

    def _measure_lead(self, frame: Frame) -> None:
        if self._first_frame is None:
            self._first_frame = (frame.device_time_s, frame.host_time_ns)
            return
        device0, host0 = self._first_frame
        lead = (frame.device_time_s - device0) - (frame.host_time_ns - host0) * 1e-9
        self.stats.device_lead_s = max(self.stats.device_lead_s, lead)

    def _on_watchdog(self) -> None:
        """From the watchdog thread: an iteration overran the limit. Tell the exoskeleton now:
        DEGRADED (SOFTWARE 0x6000) through the state machine's usual rules, its fault frame and
        one angle frame flagged not valid. No heartbeat: a hung loop must still stop it."""
        if not self._lock.acquire(timeout=self.config.period_s):
            self.stats.watchdog_blocked += 1  # hung inside a send: the heartbeat stops anyway
            return
        try:
            self.stats.watchdog_expiries += 1
            self._note(self.sm.update(Health(frame=False, watchdog=True)))
            self._send_pending()
            self._send_angle(valid=False, stale=False, out_of_range=False)
        finally:
            self._lock.release()

    def _link_health(self) -> dict[str, bool]:
        status = self.link.status
        return {
            "can_send_failed": status is LinkStatus.SEND_FAILING,
            "bus_off": status is LinkStatus.BUS_OFF,
            "exo_silent": self.config.exo_heartbeat and self.link.exo_silent,
        }

    def _update_angle(self, angle: float) -> None:
        if not math.isfinite(angle):
            return
        if self._last_angle_t is not None and self._t_s > self._last_angle_t:
            self._velocity = (angle - self._last_angle) / (self._t_s - self._last_angle_t)
        self._last_angle, self._last_angle_t = angle, self._t_s

    # -- sending --------------------------------------------------------------------------

    def _note(self, transition: Transition | None) -> None:
        if transition is None:
            return
        self.link.state = transition.target
        self.stats.n_transitions += 1
        if len(self.stats.transitions) < MAX_TRANSITIONS:
            self.stats.transitions.append(
                (self._t_s, transition.source.name, transition.target.name, transition.cause.name)
            )
        if transition.fault_code is not None:
            if len(self._pending) >= MAX_PENDING_FAULTS:
                self._pending.popleft()
                self.stats.fault_frames_lost += 1
            self._pending.append(transition)

    def _send_pending(self) -> None:
        """Fault frames in order; one that fails stays (and the rest behind it) for next time."""
        while self._pending:
            t = self._pending[0]
            assert t.fault_code is not None
            try:
                self.link.send_fault(t.fault_code, t.register, t.target)
            except CanSendError:
                self.stats.can_send_errors += 1
                return
            self._pending.popleft()
            self.stats.fault_frames_sent += 1

    def _send_angle(
        self, valid: bool, stale: bool, out_of_range: bool, estimate: Estimate | None = None
    ) -> int | None:
        """One angle frame; its E2E alive counter, or None if the send failed (counted)."""
        quality = 0.0 if estimate is None else self._quality(estimate)
        if estimate is not None:
            self.stats.quality_sum += quality
            self.stats.quality_min = min(self.stats.quality_min, quality)
        report = wire.AngleReport(
            self.sm.state,
            self._last_angle,
            self._velocity if estimate is not None else 0.0,
            quality,
            wire.AngleFlags(
                valid=valid, calibrated=True, sensor_timeout=stale, out_of_range=out_of_range
            ),
        )
        self._last_report = report
        try:
            counter = self.link.send_angle(report)
        except CanSendError:
            self.stats.can_send_errors += 1
            return None
        self.stats.angle_frames_sent += 1
        self.stats.valid_frames_sent += int(valid)
        return counter

    def _heartbeat(self) -> None:
        self.link.state = self.sm.state
        now_ns = None if self.config.time_base == "wall" else round(self._t_s * 1e9)
        try:
            self.link.poll(now_ns)
        except CanSendError:
            self.stats.can_send_errors += 1

    # -- report ---------------------------------------------------------------------------

    def summary(self) -> dict[str, object]:
        """Run statistics as plain data (for `--json`)."""
        s = self.stats
        return {
            "frames": s.frames,
            "iterations": s.iterations,
            "timeouts": s.timeouts,
            "disconnects": s.disconnects,
            "rate_hz": s.frames / s.wall_s if s.wall_s > 0 else 0.0,
            "stream_rate_hz": s.frames / s.time_base_s if s.time_base_s > 0 else 0.0,
            "wall_s": s.wall_s,
            "time_base": self.config.time_base,
            "time_base_s": s.time_base_s,
            "device_lead_s": s.device_lead_s,
            "latency_ms": {
                "p50": self.latency.percentile(50),
                "p99": self.latency.percentile(99),
                "max": self.latency.max_ms,
                "bin_ms": self.latency.bin_ms,
            },
            # Imaging to CAN send (the device's time stamp on the host clock): what an
            # exoskeleton's control loop sees; the latency above starts at the driver.
            "image_age_ms": {
                "p50": self.age.percentile(50),
                "p99": self.age.percentile(99),
                "max": self.age.max_ms,
                "bound": self.config.max_age_s * 1e3,
                "bin_ms": self.age.bin_ms,
            },
            "late_skipped": s.late_skipped,
            "late_frames": s.late_frames,
            "frame_work_ms": {
                "p50": self.work.percentile(50),
                "p99": self.work.percentile(99),
                "max": self.work.max_ms,
                "bin_ms": self.work.bin_ms,
            },
            "overruns": s.overruns,
            "watchdog_expiries": s.watchdog_expiries,
            "watchdog_blocked": s.watchdog_blocked,
            "reacquisitions": s.reacquisitions,
            "reverify_failures": s.reverify_failures,
            "geometry_changes": s.geometry_changes,
            "startup_retries": s.startup_retries,
            "jumps": s.jumps,
            "image_clock_restarts": self.image_clock.restarts,
            "quality": {
                "mean": s.quality_sum / s.frames if s.frames else None,
                "min": s.quality_min if s.frames else None,
            },
            "state_iterations": dict(s.state_iterations),
            "state_seconds": dict(s.state_seconds),
            "final_state": self.sm.state.name,
            "stop_reason": s.stop_reason,
            "transitions": [list(t) for t in s.transitions],
            "n_transitions": s.n_transitions,
            "can": {
                "angle_frames_sent": s.angle_frames_sent,
                "valid_frames_sent": s.valid_frames_sent,
                "fault_frames_sent": s.fault_frames_sent,
                "fault_frames_lost": s.fault_frames_lost,
                "send_errors": s.can_send_errors,
                "link": self.link.stats.as_dict(),
            },
            "registration": None if s.registration is None else s.registration.as_dict(),
        }


def _image_condition(health: Health) -> bool:
    """A condition after which the points cannot be trusted until verified again."""
    return (
        health.blank
        or health.frozen
        or health.unexpected
        or health.too_few_points
        or health.low_quality
        or health.implausible
        or health.unverified
        or health.out_of_range
    )
