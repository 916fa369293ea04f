"""What a trial should have received from each device, what it did receive, and why not.

Every loss is counted where the data is: each trial's trial.json carries a `delivery` object
(docs/formats.md) with, per stream (the probe's frames, the goniometer's samples):

- `rate_hz`: the device's rate on its own clock (SEQ numbers per device second, measured over
  the stream; the nominal rate until a second has been seen), and `expected`: the trial's
  duration times that rate;
- `received`: rows written; `seq_gaps`: SEQ numbers missing between them; `queue_dropped`: those
  that reached the host but not the disk (the recorder's queue was full); `rejected`: those the
  driver threw away (CRC errors, truncated); `timeouts`: reads that found the device silent,
  and `late_timeouts` those that timed out while its samples were waiting (this process was
  late: starved of CPU, or the simulated device behind), which lose nothing by themselves;
- `longest_gap_s`: the longest stretch of the trial (its edges included) without a sample, and
  `max_late_s`: how long after being taken a sample arrived at the most (late is not lost).

A trial is **lossy** when a stream lost more than `MAX_LOST_FRACTION` of what it should have
received, or went without a sample for longer than `MAX_GAP_S`: `train` skips it, naming why.
The tolerance is what training absorbs: the tracker bridges a missing frame or two, and the
goniometer's labels are interpolated across short holes, but across a quarter of a second at
the target's speed (up to 94 deg/s) they would be guesses.

Sessions recorded before this existed have no `delivery`: it is counted from their files when
they are read (`from_rows`), without the causes only the recorder saw (queue, timeouts).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

MAX_LOST_FRACTION = 0.05
MAX_GAP_S = 0.25
# Sequence numbers wrap: the probe's are u32, the goniometer adapter's u16 (docs/protocols.md).
SEQ_MODULUS = {"probe": 1 << 32, "goniometer": 1 << 16}
NOUN = {"probe": "frames", "goniometer": "samples"}


def _n(count: int, name: str) -> str:
    """'1 probe frame', '2 probe frames'."""
    noun = NOUN[name]
    return f"{count} {name} {noun[:-1] if count == 1 else noun}"


@dataclass
class StreamDelivery:
    """One stream's account for one trial (see the module docstring for each count)."""

    rate_hz: float | None
    rate_source: str  # "measured" | "nominal" | "unknown"
    expected: int | None
    received: int
    seq_gaps: int = 0
    queue_dropped: int = 0
    rejected: int = 0
    timeouts: int = 0
    late_timeouts: int = 0
    longest_gap_s: float = 0.0
    max_late_s: float = 0.0

    @property
    def lost(self) -> int:
        return 0 if self.expected is None else max(0, self.expected - self.received)

    @property
    def lost_fraction(self) -> float:
        if self.expected is None:
            return 0.0 if self.received else 1.0
        return self.lost / self.expected if self.expected > 0 else 0.0

    def lossy(self) -> bool:
        return (
            self.received == 0
            or self.lost_fraction > MAX_LOST_FRACTION
            or self.longest_gap_s > MAX_GAP_S
        )

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["lost"] = self.lost
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StreamDelivery:
        names = cls.__dataclass_fields__
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass(frozen=True)
class Cause:
    """Why samples of one stream went missing: a code, how many, and a sentence."""

    code: str  # disk_queue_full | device_drops | seq_gaps | device_timeouts | missing | gap
    stream: str
    count: int
    text: str


@dataclass
class TrialDelivery:
    duration_s: float
    probe: StreamDelivery
    goniometer: StreamDelivery
    source: str = "recorder"  # "recorder": counted while recording; "files": on reading
    tolerance: dict[str, float] = field(
        default_factory=lambda: {"max_lost_fraction": MAX_LOST_FRACTION, "max_gap_s": MAX_GAP_S}
    )

    def streams(self) -> dict[str, StreamDelivery]:
        return {"probe": self.probe, "goniometer": self.goniometer}

    @property
    def lossy(self) -> bool:
        return any(s.lossy() for s in self.streams().values())

    def causes(self) -> list[Cause]:
        """Why each lossy stream is lossy, largest share first."""
        out: list[Cause] = []
        for name, s in self.streams().items():
            if s.lossy():
                out += _causes(name, s)
        return out

    def summary(self) -> str:
        """One line: what each stream delivered, and if lossy, why."""
        parts = []
        for name, s in self.streams().items():
            of = f" of {s.expected}" if s.expected is not None else ""
            parts.append(f"{s.received}{of} {NOUN[name]}")
        text = ", ".join(parts)
        gaps = "/".join(f"{s.longest_gap_s:.2f}" for s in self.streams().values())
        if not self.lossy:
            return f"{text} (longest gaps {gaps} s)"
        causes = self.causes()
        more = f" (and {len(causes) - 3} more)" if len(causes) > 3 else ""
        return f"LOSSY: {text}: " + "; ".join(c.text for c in causes[:3]) + more

    def as_dict(self) -> dict[str, Any]:
        return {
            "duration_s": self.duration_s,
            "source": self.source,
            "tolerance": dict(self.tolerance),
            "lossy": self.lossy,
            "causes": [{"code": c.code, "stream": c.stream, "count": c.count, "text": c.text}
                       for c in self.causes()],
            "probe": self.probe.as_dict(),
            "goniometer": self.goniometer.as_dict(),
        }  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrialDelivery:
        """A stored account; `lossy` and the causes are judged again (against this tolerance)."""
        return cls(
            float(d["duration_s"]),
            StreamDelivery.from_dict(d["probe"]),
            StreamDelivery.from_dict(d["goniometer"]),
            str(d.get("source", "recorder")),
        )


def _causes(name: str, s: StreamDelivery) -> list[Cause]:
    out: list[Cause] = []
    if s.received == 0:
        out.append(Cause("missing", name, s.expected or 0, f"no {name} {NOUN[name]} at all"))
        return out
    # The queue's drops show as SEQ gaps between what was written, or (at a trial's edges) as
    # samples simply missing; the rest of the gaps were rejected by the driver or never came.
    queue = min(s.queue_dropped, s.lost)
    gaps = max(0, s.seq_gaps - queue)
    rejected = min(s.rejected, gaps)
    never = gaps - rejected
    edges = max(0, s.lost - queue - gaps)
    edges = 0 if edges <= 1 else edges  # `expected` is a rounded duration x rate
    if queue:
        out.append(Cause("disk_queue_full", name, queue,
                         f"disk queue full: {_n(queue, name)} reached the host but not the "
                         "disk (the disk fell behind)"))  # fmt: skip
    if rejected:
        out.append(Cause("device_drops", name, rejected,
                         f"device drops: {_n(rejected, name)} rejected by the driver (CRC "
                         "errors, truncated)"))  # fmt: skip
    if never:
        out.append(Cause("seq_gaps", name, never,
                         f"SEQ gaps: {_n(never, name)} the device numbered never arrived "
                         "(lost in its buffer: read too late, or the device could not keep "
                         "up)"))  # fmt: skip
    if s.timeouts:
        out.append(
            Cause(
                "device_timeouts",
                name,
                s.timeouts,
                f"device timeouts: the {name} was silent in {s.timeouts} reads",
            )
        )
    if edges and s.expected is not None:
        out.append(Cause("missing", name, edges,
                         f"missing: {_n(edges, name)} neither arrived nor were numbered "
                         "(the stream started late or ended early)"))  # fmt: skip
    if s.longest_gap_s > MAX_GAP_S:
        out.append(Cause("gap", name, 0, f"no {name} {NOUN[name]} for {s.longest_gap_s:.2f} s"))
    out.sort(key=lambda c: -c.count)
    return out


def seq_steps(seq: npt.NDArray[np.int64], modulus: int) -> npt.NDArray[np.int64]:
    """Steps between consecutive SEQ numbers (1: none missing), wraps resolved; a jump back by
    more than half the range (a restarted device) counts as a step of 1, not a gap."""
    steps: npt.NDArray[np.int64] = np.mod(np.diff(np.asarray(seq, dtype=np.int64)), modulus)
    return np.where(steps >= modulus // 2, 1, steps)


def measured_rate_hz(
    seq: npt.NDArray[np.int64], device_s: npt.NDArray[np.float64], modulus: int
) -> float | None:
    """SEQ numbers per device second over the samples (lost ones included): the device's rate
    on its own clock, whatever reached the host; None over less than a second."""
    if len(seq) < 2:
        return None
    span = float(device_s[-1] - device_s[0])
    if not span >= 1.0:
        return None
    return float(np.sum(seq_steps(seq, modulus))) / span


Rows = tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], npt.NDArray[np.float64]]


def from_rows(duration_s: float, streams: dict[str, Rows]) -> TrialDelivery:
    """The account of a trial counted from its files: per stream the SEQ numbers, device times
    and the times on the trial's clock (seconds since it began) of the rows written.

    What the files cannot tell (queue drops, timeouts, rejected frames) counts as 0; their
    losses still show, as SEQ gaps or as missing."""
    out: dict[str, StreamDelivery] = {}
    for name in ("probe", "goniometer"):
        seq, device_s, t_s = streams[name]
        modulus = SEQ_MODULUS[name]
        rate = measured_rate_hz(seq, device_s, modulus)
        steps = seq_steps(seq, modulus)
        edges = np.concatenate([[0.0], np.sort(t_s), [duration_s]])
        out[name] = StreamDelivery(
            rate_hz=rate,
            rate_source="measured" if rate is not None else "unknown",
            expected=None if rate is None else round(duration_s * rate),
            received=len(seq),
            seq_gaps=int(np.sum(steps - 1)) if len(steps) else 0,
            longest_gap_s=float(np.max(np.diff(edges))) if duration_s > 0 else 0.0,
        )
    return TrialDelivery(duration_s, out["probe"], out["goniometer"], source="files")


def suggested_speed(speed: float, delivered_fraction: float) -> float:
    """A --speed the simulated devices should sustain, from what they delivered at `speed`:
    the share they kept up with, with a fifth to spare, in halves, at least 1."""
    if not math.isfinite(delivered_fraction) or delivered_fraction <= 0:
        return 1.0
    return max(1.0, math.floor(2 * speed * delivered_fraction * 0.8) / 2)
