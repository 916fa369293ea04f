"""Faults cut into real clips, through the real runtime loop, against the same clip clean.

One clip's frames replayed as a probe (fast, stream time base, like `hal.video_source`'s replay),
through `RuntimeLoop` with the calibrated model, angle frames over virtual CAN read back by a
tap (bench/faults_wire.py): first clean, then once per fault case with the fault cut into the
frames while the measured angle goes on. Each faulted run is the clean run's loop copied at the
fault's onset (the frames before it are the same), run on the faulted frames to a little after
the fault's end.

Every frame of a faulted stream (`Shown`) says which moment of the clean clip it stands for
(`ref`: its angle is compared with the clean run's and the measured angle of that frame) and
which moment its image shows (`shows`: its age is the time between the two):

| fault | frames in the window | ref | shows |
| --- | --- | --- | --- |
| frozen | the frame before the onset, byte for byte | itself | the frame before the onset |
| blank | near black, a little noise (0..3) | itself | itself |
| shadow | the left 80 % of the width at 3 % of its grey, plus noise (0..2) | itself | itself |
| mirrored | flipped left-right | itself | itself |
| replayed | the frame 1.5 s earlier, with this one's time stamp and SEQ | itself | 1.5 s before |
| jump_gap | after D frames left out (times and SEQ keep theirs) | itself | itself |
| jump_renumbered | the same, times and SEQ renumbered to hide the gap | its image's | its image's |

The renumbered jump's frames are compared with the moment their image shows, because that is
when a live bridge imaged and sent them: only their labels lie, and what the loop must catch is
the jump in the image. Its window is the first frame after the gap, as for `jump_gap`.
"""

from __future__ import annotations

import copy
import itertools
import math
import os
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from firmware_py.estimation.estimator import Estimator
from firmware_py.estimation.recording import ArrayRecording
from firmware_py.runtime.loop import Iteration, LoopConfig, RuntimeLoop
from firmware_py.runtime.registration import RegistrationError
from hal.can_link import CanConfig, CanLink
from hal.types import Frame, GreyImage
from hal.video_source import EndOfStreamError

from .faults_count import Sent, count
from .faults_wire import AngleTap, clone_loop

FAULTS = ("frozen", "blank", "shadow", "mirrored", "replayed", "jump_gap", "jump_renumbered")
REPLAY_LAG_S = 1.5  # "replayed": the frames shown again are this much older
SHADOW_SHARE = 0.8  # of the width, from the left
SHADOW_GAIN = 0.03  # what is left of the grey there
MIN_ONSET_FRAMES = 15  # running (and the frozen check primed) well before a fault begins
MIN_AFTER_FRAMES = 15  # room after it for the 10 good frames of a recovery, and some
PEAK_SHARE = 0.9  # "peak": the first onset at this share of the fastest
MM_PER_PX = 0.0883  # baxter-mg (../shared/data/README.md)

_channels = itertools.count()


@dataclass(frozen=True, slots=True)
class Case:
    """One fault at one onset for one duration, on one clip."""

    fault: str
    onset_label: str  # "rest" or "peak" (speed of the measured angle at the onset)
    onset: int  # position of the fault's first frame in the faulted stream
    duration_label: str
    frames: int  # D: frames in the window (jumps: frames left out)
    speed_deg_s: float  # of the measured angle at the onset

    @property
    def key(self) -> str:
        return f"{self.fault}/{self.onset_label}/{self.duration_label}"


@dataclass(frozen=True, slots=True)
class Shown:
    """One frame of a stream as the loop gets it, and what it stands for."""

    seq: int
    t_s: float
    pixels: GreyImage
    ref: int  # the clean clip's frame whose time this frame stands for
    shows: int  # the clean clip's frame whose moment the image shows
    in_window: bool = False


def clean_stream(rec: ArrayRecording) -> list[Shown]:
    return [Shown(i, float(t), rec.images[i], i, i) for i, t in enumerate(rec.t_s)]


def _noise(rng: np.random.Generator, shape: tuple[int, ...], top: int) -> GreyImage:
    return rng.integers(0, top + 1, shape, dtype=np.uint8)


def faulted_stream(rec: ArrayRecording, case: Case) -> list[Shown]:
    """The clip with `case` cut in (see the module's table). Deterministic per case."""
    rng = np.random.default_rng(zlib.crc32(f"{rec.name}/{case.key}".encode()))
    clean = clean_stream(rec)
    o, d = case.onset, case.frames
    t = rec.t_s
    if case.fault in ("jump_gap", "jump_renumbered"):
        out = clean[:o]
        for p in range(o, len(clean) - d):
            i = p + d  # the frame shown
            seq, t_s = (i, float(t[i])) if case.fault == "jump_gap" else (p, float(t[p]))
            out.append(Shown(seq, t_s, rec.images[i], i, i, in_window=p == o))
        return out
    out = list(clean)
    lag = round(REPLAY_LAG_S * frame_rate(rec))
    for p in range(o, min(o + d, len(clean))):
        image = rec.images[p]
        shows = p
        if case.fault == "frozen":
            shows = o - 1
            image = rec.images[shows]
        elif case.fault == "blank":
            image = _noise(rng, image.shape, 3)
        elif case.fault == "shadow":
            image = image.copy()
            cols = round(SHADOW_SHARE * image.shape[1])
            dark = (image[:, :cols] * SHADOW_GAIN).astype(np.uint8)
            image[:, :cols] = dark + _noise(rng, dark.shape, 2)
        elif case.fault == "mirrored":
            image = np.ascontiguousarray(image[:, ::-1])
        elif case.fault == "replayed":
            shows = p - lag
            image = rec.images[shows]
        else:
            raise ValueError(f"unknown fault {case.fault!r} (known: {', '.join(FAULTS)})")
        out[p] = Shown(p, float(t[p]), image, p, shows, in_window=True)
    return out


def frame_rate(rec: ArrayRecording) -> float:
    return float((len(rec.t_s) - 1) / (rec.t_s[-1] - rec.t_s[0]))


def speed_deg_s(rec: ArrayRecording, k: int = 3) -> npt.NDArray[np.float64]:
    """|d angle / dt| of the measured angle over +-k frames (its times come in 10 ms steps, so
    one frame's difference is noise); the ends repeat the nearest value."""
    a, t = rec.angle_deg.astype(np.float64), rec.t_s.astype(np.float64)
    inner = np.abs((a[2 * k :] - a[: -2 * k]) / (t[2 * k :] - t[: -2 * k]))
    return np.pad(inner, k, mode="edge")


def plan(
    rec: ArrayRecording,
    durations: Sequence[tuple[str, float | None]],
    onsets: Sequence[str] = ("rest", "peak"),
    faults: Sequence[str] = FAULTS,
) -> tuple[list[Case], list[dict[str, str]]]:
    """The cases that fit in `rec`, and the ones that do not (with why).

    `durations`: (label, seconds), None seconds meaning one frame. An onset leaves
    MIN_ONSET_FRAMES before it (plus the replay's lag) and the window and MIN_AFTER_FRAMES after
    it. "rest" is the slowest frame of the measured angle where an onset fits, "peak" the
    fastest (the first frame within 10 % of the fastest, so that the most of the clip follows
    it); a second onset at the same frame is not run twice."""
    fs = frame_rate(rec)
    speed = speed_deg_s(rec)
    n = len(rec.t_s)
    cases: list[Case] = []
    skipped: list[dict[str, str]] = []
    for fault in faults:
        for label, seconds in durations:
            d = 1 if seconds is None else max(1, round(seconds * fs))
            lo = MIN_ONSET_FRAMES + (round(REPLAY_LAG_S * fs) if fault == "replayed" else 0)
            hi = n - d - MIN_AFTER_FRAMES - (1 if fault.startswith("jump") else 0)
            if hi < lo:
                why = f"{n} frames: no room for {d} + {lo} before + {MIN_AFTER_FRAMES} after"
                skipped.append({"fault": fault, "duration": label, "why": why})
                continue
            seen: set[int] = set()
            for onset_label in onsets:
                span = speed[lo : hi + 1]
                if onset_label == "rest":
                    o = lo + int(np.argmin(span))
                else:
                    o = lo + int(np.argmax(span >= PEAK_SHARE * span.max()))
                if o in seen:
                    skipped.append(
                        {"fault": fault, "duration": label, "why": f"{onset_label}: same onset"}
                    )
                    continue
                seen.add(o)
                cases.append(Case(fault, onset_label, o, label, d, float(speed[o])))
    return cases, skipped


class StreamSource:
    """A list of `Shown` frames handed out like a fast replay, from `start` to `stop`."""

    def __init__(self, stream: Sequence[Shown], start: int = 0, stop: int | None = None) -> None:
        self.stream = stream
        self.next = start
        self.stop = len(stream) if stop is None else min(stop, len(stream))
        self.position: int | None = None  # of the frame last handed out

    def read(self, timeout_s: float) -> Frame:
        if self.next >= self.stop:
            raise EndOfStreamError(f"end of the stream after {self.next} frames")
        s = self.stream[self.next]
        self.position = self.next
        self.next += 1
        return Frame(s.seq, s.t_s, time.monotonic_ns(), s.pixels, MM_PER_PX, MM_PER_PX)


@dataclass(frozen=True, slots=True)
class Step:
    """What one iteration put on the wire, and which frame of its stream it had."""

    position: int | None
    valid: bool
    angle_deg: float  # nan: no angle frame


class Recorder:
    """The loop's `on_iteration` hook: what the tap read back, per iteration."""

    def __init__(
        self,
        source: StreamSource,
        tap: AngleTap,
        after: Callable[[int | None], None] | None = None,
    ) -> None:
        self.source, self.tap, self.after = source, tap, after
        self.steps: list[Step] = []

    def __call__(self, it: Iteration) -> None:
        reports = self.tap.angles(self.tap.drain())
        last = reports[-1] if reports else None
        position = self.source.position if it.frame is not None else None
        valid = last is not None and last.flags.valid
        self.steps.append(Step(position, valid, last.angle_deg if last else math.nan))
        if self.after is not None:
            self.after(position)


def _link() -> tuple[CanLink, AngleTap]:
    config = CanConfig(channel=f"bench-faults-{os.getpid()}-{next(_channels)}")
    link = CanLink(config)
    link.open()
    return link, AngleTap(config)


def _resolve(
    steps: Sequence[Step],
    stream: Sequence[Shown],
    rec: ArrayRecording,
    clean_deg: npt.NDArray[np.float64],
) -> list[Sent]:
    out = []
    for s in steps:
        if s.position is None:
            out.append(Sent(False, False, s.valid, s.angle_deg))
            continue
        f = stream[s.position]
        age = float(rec.t_s[f.ref] - rec.t_s[f.shows])
        truth = float(rec.angle_deg[f.ref])
        clean = float(clean_deg[f.ref])
        out.append(Sent(True, f.in_window, s.valid, s.angle_deg, clean, truth, age))
    return out


@dataclass
class _Forked:
    case: Case
    stream: list[Shown]
    prefix: int  # clean iterations before the copy took over
    steps: list[Step]
    cloned: bool
    seconds: float


def run_clip(
    estimator: Estimator,
    rec: ArrayRecording,
    cases: Sequence[Case],
    config: LoopConfig,
    bound_s: float,
    post_s: float = 1.5,
    clone: bool = True,
    progress: Callable[[str], None] | None = None,
    stream_for: Callable[[ArrayRecording, Case], list[Shown]] | None = None,
) -> dict[str, Any]:
    """The clean run of `rec` and each case, counted (see bench/faults_count.py); if the
    loop's start-up registration refuses the clip's first frame, only why (`refused`).

    `stream_for(rec, case)` makes a case's frames (default `faulted_stream`; the tests hand
    in streams whose references lie, to check that the counts see it)."""
    make = stream_for or faulted_stream
    post = max(MIN_AFTER_FRAMES, round(post_s * frame_rate(rec)))
    clean = clean_stream(rec)
    by_onset: dict[int, list[Case]] = {}
    for case in cases:
        by_onset.setdefault(case.onset, []).append(case)
    forked: list[_Forked] = []
    link, tap = _link()
    source = StreamSource(clean)

    def fork(position: int | None) -> None:
        if position is None:
            return
        for case in by_onset.get(position + 1, ()):
            stream = make(rec, case)
            forked.append(_run_case(loop, recorder, estimator, stream, case, config, post, clone))
            if progress is not None:
                f = forked[-1]
                progress(f"{rec.name} {case.key} ({f.seconds:.1f} s)")

    recorder = Recorder(source, tap, fork)
    loop = RuntimeLoop(source, copy.deepcopy(estimator), link, config, recorder)
    t0 = time.perf_counter()
    try:
        loop.run()
    except RegistrationError as err:  # the loop refuses to start: nothing is sent Valid
        return {"clip": rec.name, "frames": len(clean), "refused": str(err), "rows": []}
    finally:
        link.close()
        tap.close()
    clean_s = time.perf_counter() - t0
    # The clean run's angle per frame (nan where it sent none: nothing is compared with it).
    clean_deg = np.full(len(clean), np.nan)
    for s in recorder.steps:
        if s.position is not None:
            clean_deg[s.position] = s.angle_deg
    clean_sent = _resolve(recorder.steps, clean, rec, clean_deg)
    clean_count = count(clean_sent, bound_s)
    error = clean_deg - rec.angle_deg
    rows = []
    for f in forked:
        steps = recorder.steps[: f.prefix] + f.steps
        sent = _resolve(steps, f.stream, rec, clean_deg)
        row = count(sent, bound_s)
        last_ref = max(f.stream[s.position].ref for s in steps if s.position is not None)
        # The clean run's own such frames over the same span of the clip.
        span = [
            c
            for c, st in zip(clean_sent, recorder.steps, strict=True)
            if st.position is not None and st.position <= last_ref
        ]
        own = count(span, bound_s)["wrong_vs_truth"]
        row.update(
            source="real",
            wrong=row["wrong_vs_clean"],
            clip=rec.name,
            **asdict(f.case),
            wrong_vs_truth_clean=own,
            wrong_vs_truth_added=row["wrong_vs_truth"] - own,
            cloned=f.cloned,
            seconds=round(f.seconds, 2),
        )
        rows.append(row)
    return {
        "clip": rec.name,
        "frames": len(clean),
        "clean": {
            **clean_count,
            "valid_share": clean_count["valid"] / len(clean),
            "rmse_deg": float(np.sqrt(np.mean(error**2))),
            "seconds": round(clean_s - sum(f.seconds for f in forked), 2),
        },
        "rows": rows,
    }


def _run_case(
    loop: RuntimeLoop,
    clean_recorder: Recorder,
    estimator: Estimator,
    stream: list[Shown],
    case: Case,
    config: LoopConfig,
    post: int,
    clone: bool,
) -> _Forked:
    """`case` from the clean loop's copy (made after the frame before its onset), or, if the
    loop cannot be copied or `clone` is False, from the start."""
    t0 = time.perf_counter()
    last = max(i for i, s in enumerate(stream) if s.in_window)
    stop = last + 1 + post
    link, tap = _link()
    try:
        source = StreamSource(stream, case.onset, stop)
        recorder = Recorder(source, tap)
        copied = clone_loop(loop, source, link, recorder) if clone else None
        if copied is not None:
            try:
                while True:
                    copied.step()
            except EndOfStreamError:
                pass
            prefix = len(clean_recorder.steps)
        else:
            source = StreamSource(stream, 0, stop)
            recorder = Recorder(source, tap)
            RuntimeLoop(source, copy.deepcopy(estimator), link, config, recorder).run()
            prefix = 0
    finally:
        link.close()
        tap.close()
    return _Forked(
        case, stream, prefix, recorder.steps, copied is not None, time.perf_counter() - t0
    )
