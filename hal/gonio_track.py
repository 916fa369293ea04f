"""Which goniometer DATA frames to trust beyond their CRC: SEQ, clock, angle, STATUS continuity.

Why: CRC-16 lets about one frame in 18,000 through that slipped, inserted or duplicated bytes
damaged (an outside fuzzing audit: 6 in 600,000). Such a frame is a shifted window over real
bytes, so its fields are mostly nonsense: reserved STATUS bits set (the decoder refuses those,
`gonio_wire.StreamDecoder`), a SEQ that goes backwards or far ahead, a device time that does not
fit the SEQ step, an angle that no wrist can reach in the time between two samples, a STATUS
flag (saturated, sensor open) that comes and goes within one frame. Trusted, one such frame
moved every later timestamp by 71.6 min (a false u32 clock wrap) and put a 128 deg sample into
the calibration labels. `FrameTrack` checks each frame against the last one it accepted (the
track) and refuses what does not fit, counting each reason on its own.

A refused frame never moves the track. A real discontinuity (the adapter restarted, the sensor
was re-seated, a channel saturated, the line came back after an outage) shows as frames that do
not fit the track but fit each other: `confirm_frames` of them in a row, mutually consistent,
become the new track, and are delivered then (held, not lost). The same rule starts the track
after START and after a re-plug, so no single frame is ever taken as truth. The limits are in
`FrameLimits` and docs/protocols.md ("Checks beyond the CRC").
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

from . import gonio_wire as wire
from .device import HealthCounters

SEQ_MOD = 0x10000
CLOCK_MOD = 0x1_0000_0000  # the adapter's u32 microsecond clock wraps every 71.6 minutes


@dataclass(frozen=True, slots=True)
class FrameLimits:
    """What a genuine stream of DATA frames never does (defaults chosen for the SG110/A wrist).

    - `max_rate_deg_s`: our choice, several times what we expect of the fastest wrist movement
      (the paper's movements peak near 100 deg/s); 5000 deg/s is 5 deg between two samples at
      1 kHz. A frame built from shifted bytes is usually off by a multiple of 256 counts
      (2.56 deg) or far more.
    - `angle_noise_deg`: allowance on top of the rate bound (sensor noise, whole counts).
    - `time_jitter_periods`, `clock_tolerance`: the device time must advance by SEQ step x
      (1 / rate) within this many sample periods plus this fraction of the step (1000 ppm,
      twenty times a poor crystal's error).
    - `max_latency_s`: longest a frame may wait in the adapter and the host's buffers; a SEQ
      step larger than (host time since the last accepted frame + this) x rate is implausible.
    - `confirm_frames`: a new run of this many mutually consistent frames becomes the track.
    """

    max_rate_deg_s: float = 5000.0
    angle_noise_deg: float = 1.0
    time_jitter_periods: float = 0.1
    clock_tolerance: float = 1e-3
    max_latency_s: float = 1.0
    confirm_frames: int = 4

    def __post_init__(self) -> None:
        if self.confirm_frames < 2:
            raise ValueError(f"confirm_frames must be >= 2 (got {self.confirm_frames})")


@dataclass(slots=True)
class GoniometerHealth(HealthCounters):
    """The goniometer's counters: the common ones plus what the checks beyond the CRC refused.

    `data_frames` counts DATA frames that passed the CRC; each ends as a sample, a duplicate or
    one rejection (or is still held, see `FrameTrack.held`), so that
    `data_frames == samples + duplicates + rejected`. The rejections: `rejected_status`
    reserved STATUS bits set; `rejected_seq` SEQ backwards, too far ahead, or repeated with other
    content; `rejected_time` device time not fitting the SEQ step; `rejected_angle` an angle step
    faster than a wrist; `rejected_flags` a change of the defined STATUS flags (saturated, sensor
    open) that the next frames did not confirm; `rejected_unconfirmed` frames that began a run
    which ended before it was confirmed. A rejected genuine frame leaves a SEQ gap, so it is in
    `drops` as well. `restarts` counts new tracks whose SEQ and clock started over (an adapter
    that restarted): what was lost across one cannot be counted.
    """

    data_frames: int = 0
    rejected_status: int = 0
    rejected_seq: int = 0
    rejected_time: int = 0
    rejected_angle: int = 0
    rejected_flags: int = 0
    rejected_unconfirmed: int = 0
    restarts: int = 0

    @property
    def rejected(self) -> int:
        return (
            self.rejected_status
            + self.rejected_seq
            + self.rejected_time
            + self.rejected_angle
            + self.rejected_flags
            + self.rejected_unconfirmed
        )


AngleOf = Callable[[int, int], tuple[float, float]]
"""Raw counts (ch0, ch1) to degrees: the calibration in force."""

Deliver = Callable[[wire.DataFrame, int, int], None]
"""Called with each accepted frame, its host arrival (ns) and its unwrapped device time (us)."""

_SEQ, _TIME, _ANGLE, _FLAGS, _UNCONFIRMED = "seq", "time", "angle", "flags", "unconfirmed"
_OK, _DUPLICATE = "ok", "duplicate"


@dataclass(frozen=True, slots=True)
class _Seen:
    frame: wire.DataFrame
    host_ns: int
    reason: str | None = None  # why the track refused it (None: there was no track to ask)


@dataclass(frozen=True, slots=True)
class _Anchor:
    """The last accepted frame, with its SEQ and device time unwrapped."""

    frame: wire.DataFrame
    host_ns: int
    useq: int
    t_us: int


class FrameTrack:
    """Decides, frame by frame, what the driver delivers; counts drops and rejections.

    The driver calls `started`/`stopped` with START's and STOP's ACK values, `resumed` after a
    re-plug, and `frame` with every DATA frame in stream order. `frame` returns whether the
    decoder may consume the frame's bytes: False for a frame the track refused, whose bytes may
    hide the real frame (the decoder drops one byte and rescans, as after a bad CRC).
    """

    def __init__(
        self,
        health: GoniometerHealth,
        angle_of: AngleOf,
        deliver: Deliver,
        rate_hz: float,
        limits: FrameLimits | None = None,
    ) -> None:
        self.health = health
        self.limits = limits or FrameLimits()
        self.rate_hz = rate_hz
        self._angle_of = angle_of
        self._deliver = deliver
        self._last: _Anchor | None = None
        self._live = False  # new frames are checked against `_last` (else they must form a run)
        self._run: list[_Seen] = []
        # SEQ accounting, unwrapped: every SEQ up to `_acc` was delivered or counted as a drop.
        self._acc: int | None = None
        self._acc_host_ns = 0
        self._acc_by_ack = False  # `_acc` comes from START's ACK, after `_last`
        self._resuming = False  # the line came back: START's ACK may end an outage

    @property
    def held(self) -> int:
        """Frames held as the start of a new run, not yet confirmed (delivered or refused later)."""
        return len(self._run)

    # -- commands ---------------------------------------------------------------------------

    def resumed(self) -> None:
        """The port was opened again after an outage: the next SEQ seen ends it."""
        self._resuming = True
        self._live = False

    def started(self, first_seq: int, now_ns: int) -> None:
        """START's ACK: `first_seq` is the SEQ of the first DATA frame to come."""
        if self._resuming and self._run:
            return  # DATA came first, and its run (adopted later) ends the outage
        acc = self._acc
        if acc is None:
            self._acc = first_seq - 1
        elif self._resuming:
            # No DATA came between the re-plug and START: the ACK ends the outage.
            useq = self._unwrap(first_seq, acc, (now_ns - self._acc_host_ns) * 1e-9)
            self.health.drops += max(0, useq - acc - 1)
            self._acc = useq - 1
        else:
            # A START after STOP (or while streaming): SEQ goes on from here, nothing to count.
            self._acc = acc + ((first_seq - acc - 1) % SEQ_MOD)
        self._acc_host_ns = now_ns
        self._acc_by_ack = True
        self._resuming = False
        self._live = False  # the clock ran on while the adapter was stopped: confirm anew

    def stopped(self, next_seq: int) -> None:
        """STOP's ACK: `next_seq` is the SEQ the next frame would have had."""
        self._discard_run(_UNCONFIRMED)
        if self._acc is not None:
            # Frames lost at the very end, with no later frame to reveal the gap.
            gap = (next_seq - self._acc - 1) % SEQ_MOD
            if gap < SEQ_MOD // 2:
                self.health.drops += gap
                self._acc += gap
        self._live = False

    # -- data -------------------------------------------------------------------------------

    def frame(self, f: wire.DataFrame, now_ns: int) -> bool:
        """One DATA frame (CRC and STATUS already checked); returns whether to consume its bytes."""
        h = self.health
        last = self._last
        reason: str | None = None
        if self._live and last is not None:
            verdict = self._check(last.frame, last.host_ns, f, now_ns)
            if verdict == _OK:
                self._discard_run(None)
                step = (f.seq - last.frame.seq) % SEQ_MOD
                dt_us = (f.t_us - last.frame.t_us) % CLOCK_MOD
                self._accept(f, now_ns, last.useq + step, last.t_us + dt_us)
                return True
            if verdict == _DUPLICATE:
                h.duplicates += 1
                return True
            reason = verdict
        # Off the track, or no track yet: the first frame of a new run, or the next one.
        if self._run:
            prev = self._run[-1]
            verdict = self._check(prev.frame, prev.host_ns, f, now_ns)
            if verdict == _DUPLICATE:
                h.duplicates += 1
                return True
            if verdict != _OK:
                self._discard_run(verdict)
        self._run.append(_Seen(f, now_ns, reason))
        if len(self._run) >= self.limits.confirm_frames:
            self._adopt()
            return True
        return reason is None

    def _check(self, ref: wire.DataFrame, ref_host_ns: int, f: wire.DataFrame, now_ns: int) -> str:
        """Does `f` follow `ref` as a genuine frame would? `_OK`, `_DUPLICATE` or a reason."""
        lim = self.limits
        rate = self.rate_hz
        step = (f.seq - ref.seq) % SEQ_MOD
        if step == 0:
            return _DUPLICATE if f == ref else _SEQ
        if step >= SEQ_MOD // 2:
            return _SEQ  # backwards
        host_s = max(0, now_ns - ref_host_ns) * 1e-9
        if step > (host_s + lim.max_latency_s) * rate * (1 + lim.clock_tolerance) + 1:
            return _SEQ  # further ahead than the host clock says can have been sampled
        period_us = 1e6 / rate
        expected_us = step * period_us
        dt_us = (f.t_us - ref.t_us) % CLOCK_MOD  # a u32 wrap is taken only when it fits the step
        if abs(dt_us - expected_us) > self._time_tolerance_us(expected_us):
            return _TIME
        a0, a1 = self._angle_of(f.ch0, f.ch1)
        b0, b1 = self._angle_of(ref.ch0, ref.ch1)
        allowed = lim.max_rate_deg_s * step / rate + lim.angle_noise_deg
        if abs(a0 - b0) > allowed or abs(a1 - b1) > allowed:
            return _ANGLE
        if f.status != ref.status:
            # A real saturation or unplugged sensor lasts longer than a sample: a change is
            # held until the frames after it agree (a run), a one-frame flag is refused.
            return _FLAGS
        return _OK

    def _time_tolerance_us(self, span_us: float) -> float:
        lim = self.limits
        return lim.time_jitter_periods * 1e6 / self.rate_hz + lim.clock_tolerance * span_us

    def _accept(self, f: wire.DataFrame, host_ns: int, useq: int, t_us: int) -> None:
        acc = self._acc
        if acc is not None and useq > acc + 1:
            self.health.drops += useq - acc - 1
        self._acc = useq
        self._acc_host_ns = host_ns
        self._acc_by_ack = False
        self._last = _Anchor(f, host_ns, useq, t_us)
        self._live = True
        self.health.samples += 1
        self._deliver(f, host_ns, t_us)

    def _discard_run(self, breaking: str | None) -> None:
        """The held run ends unconfirmed: count each frame by why it was refused."""
        h = self.health
        for seen in self._run:
            reason = seen.reason or breaking or _UNCONFIRMED
            if reason == _SEQ:
                h.rejected_seq += 1
            elif reason == _TIME:
                h.rejected_time += 1
            elif reason == _ANGLE:
                h.rejected_angle += 1
            elif reason == _FLAGS:
                h.rejected_flags += 1
            else:
                h.rejected_unconfirmed += 1
        self._run = []

    # -- a new track ------------------------------------------------------------------------

    def _adopt(self) -> None:
        """The held run is confirmed: place it in SEQ and time, deliver it, make it the track."""
        run, self._run = self._run, []
        first = run[0]
        useq, t_us = self._place(first.frame, first.host_ns)
        self._resuming = False
        self._accept(first.frame, first.host_ns, useq, t_us)
        for prev, seen in itertools.pairwise(run):
            step = (seen.frame.seq - prev.frame.seq) % SEQ_MOD
            useq += step
            t_us += (seen.frame.t_us - prev.frame.t_us) % CLOCK_MOD
            self._accept(seen.frame, seen.host_ns, useq, t_us)

    def _place(self, f: wire.DataFrame, host_ns: int) -> tuple[int, int]:
        """The unwrapped SEQ and device time (us) of a new track's first frame."""
        last = self._last
        if last is None:  # the first track since the driver opened: the device clock as it is
            return self._after_ack(f.seq), f.t_us
        host_us = (host_ns - last.host_ns) / 1000
        dt_us = (f.t_us - last.frame.t_us) % CLOCK_MOD
        # Whole u32 wraps only the host clock can tell (an outage longer than 71.6 minutes).
        dt_us += max(0, round((host_us - dt_us) / CLOCK_MOD)) * CLOCK_MOD
        if self._acc_by_ack:
            # Streaming was started again since `last`: SEQ goes on from START's ACK, and the
            # device clock went on running from `last`'s time.
            return self._after_ack(f.seq), last.t_us + dt_us
        # Streaming went on since `last` (a rejected stretch, a re-plug, a stalled host): a
        # genuine run continues `last`'s SEQ and clock together, and the clock says how many
        # SEQ wraps lie between them.
        period_us = 1e6 / self.rate_hz
        step = round(dt_us / period_us)
        seq_step = (f.seq - last.frame.seq) % SEQ_MOD
        if (
            step > 0
            and (step - seq_step) % SEQ_MOD == 0
            and abs(dt_us - step * period_us) <= self._time_tolerance_us(step * period_us)
        ):
            return last.useq + step, last.t_us + dt_us
        # SEQ and clock both started over: the adapter restarted. What it lost cannot be
        # counted; its time is put where the host clock says, so that device time stays
        # monotonic and the clock alignment (hal/clock.py) stays valid.
        self.health.restarts += 1
        acc = last.useq if self._acc is None else self._acc
        useq = acc + 1 + (f.seq - acc - 1) % SEQ_MOD
        self._acc = useq - 1  # nothing to count across a restart
        return useq, last.t_us + max(1, round(host_us))

    def _after_ack(self, seq: int) -> int:
        """The unwrapped SEQ of `seq`, counting a forward gap from START's ACK as drops."""
        acc = self._acc
        if acc is None:
            self._acc = seq - 1
            return seq
        gap = (seq - acc - 1) % SEQ_MOD
        useq = acc + 1 + gap
        if gap >= SEQ_MOD // 2:  # behind the ACK: not a gap, count nothing
            self._acc = useq - 1
        return useq

    def _unwrap(self, seq: int, acc: int, elapsed_s: float) -> int:
        """The unwrapped SEQ of `seq` after `elapsed_s` (host clock) since `acc` was set.

        SEQ alone is ambiguous past 65536 samples (65.5 s at 1 kHz); the host clock's length of
        the outage picks the number of wraps.
        """
        gap = (seq - acc - 1) % SEQ_MOD
        wraps = max(0, round((elapsed_s * self.rate_hz - gap) / SEQ_MOD))
        return acc + 1 + gap + wraps * SEQ_MOD
