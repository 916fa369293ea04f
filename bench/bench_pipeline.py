"""Per-frame cost of the whole tracking step against one bare LK pass, and what it buys.

Timing. The step is `Estimator.step` after calibration: `PointTracker.update` (frame-to-frame
LK, health checks, keyframe registration) + features + ridge predict, i.e. exactly what the
device runs per frame. The baseline is ONE bare `cv2.calcOpticalFlowPyrLK` pass (winSize 21,
maxLevel 3, the tracker's criteria) from the previous frame to the same frame, on the points the
default tracker's own pass gets just before its update (the healthy ones: lost points are left
out of LK). Frames are real ultrasound: baxter-mg passive
ROM 01, cropped to the B-mode ROI and resized to 512x512; the tracker is calibrated on push_01
and timed on push_02 (397 frames). Within a frame, the baseline and the variants run one
after the other in a rotating order, so load from other processes hits all of them alike; the
ratio is taken frame by frame and its median reported, per repeat, then the median of repeats.
Each repeat starts from a copy of the calibrated tracker, so all repeats do the same work.

Variants (the health checks): (a) LK status only (register_share=0), (b) the default (a
rotating 1/4 of the points re-registered against the nearest keyframe; disagreement flags),
(c) a full forward-backward check every frame (fb_check=True), (d) register_share=2, and the
two cuts bench/profile_runtime weighs: (e) registration at pyramid level 0 (register_level=0),
(f) an eighth of the points per frame (register_share=8). Each
variant's LK calls are also timed from inside (a thin wrapper, ~1 us a call) to split the step
into frame-to-frame LK, forward-backward LK, registration LK and the rest (Python, predict).

Work bound. The default step once more, in alternating blocks of frames with OpenCV on one
thread (its CPU work, and the bare pass's) and on all threads (the bare pass's time): the ratio
to the bare pass that no schedule of this step on this machine's cores could beat
(`work_bound`), and the tail of the bare pass's own one-thread work (`lk_work_tail`: p95,
p99 over its median, the least of two passes): CPU time leaves out waiting for a core, so that
tail is the frames', not the machine's.

Accuracy. The stream protocol (`stream`, calibrate then causal estimation) for each variant on
the real splits: passive (calibrate push_01, test push_02) and isokinetic 030/120/210/500 run 01
(calibrate push_01+02, test push_03+04), on the ROI's own 720x574 frames, which is what
``sonojoint evaluate --roi 214,44,720,574`` sees (``--accuracy-512`` for the timing's frames).

This module also holds what the other real-data benches share (where the clips are, the splits,
an in-memory frame cache, timing statistics, tables).

Run: ``python -m bench.bench_pipeline [--repeats N] [--quick] [--accuracy-512]``.
Targets: median step/LK <= 1.3x, p99 of the step < 7.95 ms (half the 15.9 ms frame period).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from firmware_py.cores import with_one_blas_thread
from firmware_py.estimation.estimator import (
    Calibrator,
    Estimator,
    EstimatorConfig,
)
from firmware_py.estimation.protocols import frame_rate_hz, stream
from firmware_py.estimation.recording import ArrayRecording
from firmware_py.estimation.tracking import Points, PointTracker, TrackerConfig
from hal.errors import InputError
from hal.video import Roi, open_clip

FloatArray = npt.NDArray[np.float64]

# --- shared by the real-data benches ---------------------------------------------------------

REPO = Path(__file__).resolve().parents[1]
DATA_DIR = Path(os.environ.get("SONOJOINT_DATA", REPO.parent / "shared" / "data"))
BAXTER = DATA_DIR / "baxter-mg"
BAXTER_ROI = Roi(214, 44, 720, 574)  # the B-mode region of the screen captures (data README)
BENCH_SIZE = (512, 512)  # (width, height) the timing benches run at
Size = tuple[int, int] | None  # None: the ROI's native size


@dataclass(frozen=True)
class Split:
    """One stream evaluation: the first clips calibrate, the rest are estimated causally."""

    name: str
    calibrate: tuple[str, ...]
    test: tuple[str, ...]

    @property
    def clips(self) -> tuple[str, ...]:
        return self.calibrate + self.test


def _isokinetic(speed: str, run: str = "01") -> Split:
    stem = f"p6_isokinetic{speed}_{run}_push_"
    return Split(f"isokinetic{speed}_{run}", (stem + "01", stem + "02"), (stem + "03", stem + "04"))


def _reversed(split: Split) -> Split:
    """The same clips the other way round: the later ones calibrate, the earlier ones are
    estimated (the stream then jumps back in time between the two)."""
    return Split(f"{split.name}_reversed", split.test, split.calibrate)


PASSIVE = Split("passive_ROM_01", ("p6_passive_ROM_01_push_01",), ("p6_passive_ROM_01_push_02",))
SPLITS: tuple[Split, ...] = (PASSIVE, *(_isokinetic(s) for s in ("030", "120", "210", "500")))
# Seven more splits of the same recordings, first run on 2026-12-17 to check a default on clips
# no setting had been chosen on: SPLITS reversed, and isokinetic 500 run 02 both ways.
MORE_SPLITS: tuple[Split, ...] = (
    *(_reversed(split) for split in SPLITS),
    _isokinetic("500", "02"),
    _reversed(_isokinetic("500", "02")),
)


class DataMissingError(RuntimeError):
    """The real recordings are not where the benches look for them."""


@lru_cache(maxsize=64)
def _decoded(name: str) -> ArrayRecording:
    """A baxter-mg clip decoded once per process: grey, cropped to the B-mode ROI."""
    if not BAXTER.is_dir():
        raise DataMissingError(f"no recordings at {BAXTER} (set SONOJOINT_DATA to their folder)")
    clip = open_clip(BAXTER / f"{name}.mp4", BAXTER_ROI)
    images = np.stack(list(clip.frames()))
    images.setflags(write=False)
    return ArrayRecording(clip.name, clip.t_s, clip.angle_deg, images)


@lru_cache(maxsize=64)
def load_clip(name: str, size: Size = BENCH_SIZE) -> ArrayRecording:
    """A clip in memory, resized to `size` (width, height) by area averaging (None: native)."""
    native = _decoded(name)
    if size is None:
        return native
    images = np.stack([cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in native.images])
    images.setflags(write=False)
    return ArrayRecording(native.name, native.t_s, native.angle_deg, images)


def load_split(split: Split, size: Size = BENCH_SIZE) -> list[ArrayRecording]:
    return [load_clip(name, size) for name in split.clips]


def size_label(size: Size) -> str:
    return "native ROI 720x574" if size is None else f"{size[0]}x{size[1]}"


def stats_ms(seconds: Sequence[float] | FloatArray) -> dict[str, float]:
    """Median, p90, p99 and max of durations given in seconds, in milliseconds."""
    a = np.asarray(seconds, dtype=np.float64) * 1e3
    return {
        "median_ms": float(np.median(a)),
        "p90_ms": float(np.percentile(a, 90)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


def commit() -> str | None:
    """The code the numbers were measured on: `git describe --always --dirty` (None outside
    a git checkout)."""
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.strip()


def machine() -> dict[str, Any]:
    """What the numbers were measured on."""
    return {
        "cpus": os.cpu_count(),
        "cv2_threads": cv2.getNumThreads(),
        "cv2_version": cv2.__version__,
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }


def table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A plain text table; the first column left-aligned, floats to 3 decimals (1 past 100)."""

    def cell(value: object) -> str:
        if isinstance(value, float):
            if math.isnan(value):
                return "-"
            return f"{value:.3f}" if abs(value) < 100 else f"{value:.1f}"
        return str(value)

    text = [[cell(v) for v in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in text)) for i, h in enumerate(headers)]

    def line(cells: Sequence[str]) -> str:
        return "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        )

    head = line(headers)
    return "\n".join([head, "-" * len(head), *(line(r) for r in text)])


def note(text: str) -> None:
    """Progress on stderr, so that the tables on stdout stay clean."""
    print(text, file=sys.stderr, flush=True)


@lru_cache(maxsize=64)
def stream_result(split: Split, size: Size, tracker: TrackerConfig) -> dict[str, Any]:
    """The stream protocol on one split (cached per process: several benches report it)."""
    recordings = load_split(split, size)
    try:
        result, estimator = stream(
            recordings, len(split.calibrate), EstimatorConfig(tracker=tracker)
        )
    except InputError as err:  # e.g. too few points survive the calibration: a result too
        return {"error": str(err), "rmse_deg": math.nan, "r2": math.nan}
    lost = int((estimator.kept & ~estimator.tracker.healthy).sum())
    return {
        "rmse_deg": result.rmse_deg,
        "r2": result.r2,
        "points_found": result.points_found,
        "points_kept": result.points_kept,
        "kept_lost_by_end": lost,
        "keyframes": int(result.extra["keyframes"]),
        "disagreements": estimator.tracker.disagreements,
        "frames": sum(r.n_frames for r in recordings),
        "frames_per_s": result.frames_per_s,
    }


def tracker_changes(text: str) -> dict[str, Any]:
    """`--tracker JSON`: TrackerConfig fields to change, checked by name (argparse type)."""
    try:
        changes = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"not JSON ({err})") from None
    if not isinstance(changes, dict):
        raise argparse.ArgumentTypeError('a JSON object of fields, e.g. {"max_level": 2}')
    unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(TrackerConfig)})
    if unknown:
        raise argparse.ArgumentTypeError(f"not TrackerConfig fields: {', '.join(unknown)}")
    return changes


def add_tracker_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--tracker",
        type=tracker_changes,
        default={},
        metavar="JSON",
        help="TrackerConfig fields changed in our tracker, e.g. '{\"max_level\": 2}' "
        "(to measure a tracker setting against the default)",
    )


# --- this bench ------------------------------------------------------------------------------

VARIANTS: dict[str, TrackerConfig] = {
    "a_lk_status": TrackerConfig(register_share=0),
    "b_default": TrackerConfig(),
    "c_fb_every_frame": TrackerConfig(fb_check=True),
    "d_register_share_2": TrackerConfig(register_share=2),
    # The two cuts of the registration that bench/profile_runtime projects to reach 1.3x.
    "e_register_level_0": TrackerConfig(register_level=0),
    "f_register_share_8": TrackerConfig(register_share=8),
    # Shift-free keyframe search, registration only from near keyframes, refresh (docs/drift.md).
    "g_long_session": TrackerConfig.long_session(),
}
BASELINE = "bare_lk"
TARGET_RATIO = 1.3
TARGET_P99_MS = 7.95
LK_PARAMS: dict[str, Any] = {
    "winSize": (21, 21),
    "maxLevel": 3,
    "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),  # the tracker's
}


def calibrate(recordings: Sequence[ArrayRecording], config: EstimatorConfig) -> Estimator:
    """The calibration part of `stream`: track the frames, fit the ridge model."""
    calibrator = Calibrator(config)
    for recording in recordings:
        calibrator.add_recording(recording)
    all_t = np.concatenate([r.t_s for r in recordings])
    return calibrator.fit(frame_rate_hz(all_t))


class LKClock:
    """Times a tracker's LK calls from inside: frame-to-frame, forward-backward, registration."""

    def __init__(self, tracker: PointTracker) -> None:
        self._inner = tracker._lk_pass  # the bound method
        self.calls_this_step = 0
        self.seconds: dict[str, float] = {"f2f": 0.0, "fb": 0.0, "register": 0.0}
        tracker._lk_pass = self  # type: ignore[method-assign]

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        kind = "register" if "level" in kwargs else ("f2f" if self.calls_this_step == 0 else "fb")
        self.calls_this_step += 1
        t0 = time.perf_counter()
        out = self._inner(*args, **kwargs)
        self.seconds[kind] += time.perf_counter() - t0
        return out

    def take(self) -> dict[str, float]:
        """The LK seconds of the step just finished, and reset."""
        out = dict(self.seconds)
        self.seconds = dict.fromkeys(self.seconds, 0.0)
        self.calls_this_step = 0
        return out


def time_steps(
    calibrated: dict[str, Estimator],
    test: ArrayRecording,
    start_frame: npt.NDArray[np.uint8],
    repeats: int,
) -> dict[str, Any]:
    """Interleaved per-frame times of the bare LK pass and each variant's `Estimator.step`."""
    names = [BASELINE, *calibrated]
    per_repeat: list[dict[str, Any]] = []
    for repeat in range(repeats):
        estimators: dict[str, Estimator] = {}
        clocks: dict[str, LKClock] = {}
        for name, est in calibrated.items():
            estimators[name] = copy.deepcopy(est)  # every repeat starts from the same state
            clocks[name] = LKClock(estimators[name].tracker)
        times: dict[str, list[float]] = {n: [] for n in names}
        parts: dict[str, dict[str, list[float]]] = {
            n: {"f2f": [], "fb": [], "register": []} for n in calibrated
        }
        previous = start_frame
        for i, (frame, t) in enumerate(zip(test.images, test.t_s, strict=True)):
            tracker = estimators["b_default"].tracker
            points = tracker.points[tracker.healthy]  # what its LK pass gets: no lost points
            shift = (i + repeat) % len(names)
            for name in names[shift:] + names[:shift]:
                if name == BASELINE:
                    t0 = time.perf_counter()
                    cv2.calcOpticalFlowPyrLK(previous, frame, points, None, **LK_PARAMS)
                    times[name].append(time.perf_counter() - t0)
                else:
                    t0 = time.perf_counter()
                    estimators[name].step(frame, float(t))
                    times[name].append(time.perf_counter() - t0)
                    for kind, s in clocks[name].take().items():
                        parts[name][kind].append(s)
            previous = frame
        base = np.asarray(times[BASELINE])
        summary: dict[str, Any] = {BASELINE: stats_ms(base)}
        for name in calibrated:
            step = np.asarray(times[name])
            lk = {k: float(np.median(v)) * 1e3 for k, v in parts[name].items()}
            rest = step - sum(np.asarray(v) for v in parts[name].values())
            summary[name] = {
                **stats_ms(step),
                "ratio_median": float(np.median(step / base)),
                "ratio_of_medians": float(np.median(step) / np.median(base)),
                "f2f_lk_ms": lk["f2f"],
                "fb_lk_ms": lk["fb"],
                "register_lk_ms": lk["register"],
                "rest_ms": float(np.median(rest)) * 1e3,
                "disagreements_per_frame": estimators[name].tracker.disagreements / len(step),
                "keyframes": len(estimators[name].tracker.keyframes),
            }
        per_repeat.append(summary)
        note(
            f"  repeat {repeat + 1}/{repeats}: bare LK {summary[BASELINE]['median_ms']:.2f} ms, "
            + ", ".join(f"{n} {summary[n]['ratio_median']:.2f}x" for n in calibrated)
        )
    return {"per_repeat": per_repeat, "median": _median_of_repeats(per_repeat)}


@contextlib.contextmanager
def opencv_threads(n: int) -> Iterator[None]:
    """OpenCV on `n` threads for the block. On one thread its CPU time is its work, without
    the spinning and imbalance of a thread pool."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        cv2.setNumThreads(threads)


WORK_BLOCK = 20  # frames per block of one thread or all threads in `work_bound`


def work_bound(
    calibrated: Estimator, test: ArrayRecording, start_frame: npt.NDArray[np.uint8]
) -> dict[str, float]:
    """How close to the bare pass any schedule of the step could come on this machine's cores.

    In alternating blocks of WORK_BLOCK frames (so that the machine's state hits both alike;
    the first frame of a block, which pays for resizing OpenCV's thread pool, is left out):
    with OpenCV on one thread, the CPU work of the bare pass and of the step; with OpenCV on
    all threads, the bare pass's time, so its speedup `s` = work / time on this machine. No
    schedule finishes a step in less than its work over the cores, so the step's ratio to the
    bare pass can be no lower than `work_ratio * s / cores`: with the bare pass perfectly
    parallel (`s` = cores) that is the work ratio itself."""
    cores = os.cpu_count() or 1
    estimator = copy.deepcopy(calibrated)
    bare_work: list[float] = []
    step_work: list[float] = []
    bare_time: list[float] = []
    lk_inputs: list[tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8], Points]] = []
    previous = start_frame
    with opencv_threads(cores):  # and the caller's thread count back at the end
        for i, (frame, t) in enumerate(zip(test.images, test.t_s, strict=True)):
            one_thread = (i // WORK_BLOCK) % 2 == 0
            first_of_block = i % WORK_BLOCK == 0
            if first_of_block:
                cv2.setNumThreads(1 if one_thread else cores)
            points = estimator.tracker.points[estimator.tracker.healthy]
            c0, t0 = time.process_time(), time.perf_counter()
            cv2.calcOpticalFlowPyrLK(previous, frame, points, None, **LK_PARAMS)
            c1, t1 = time.process_time(), time.perf_counter()
            lk_inputs.append((previous, frame, points))
            estimator.step(frame, float(t))
            c2 = time.process_time()
            if first_of_block:  # it paid for resizing OpenCV's pool: not counted
                pass
            elif one_thread:
                bare_work.append(c1 - c0)
                step_work.append(c2 - c1)
            else:
                bare_time.append(t1 - t0)
            previous = frame
    work_ratio = float(np.median(step_work) / np.median(bare_work))
    speedup = float(np.median(bare_work) / np.median(bare_time))
    return {
        "bare_work_ms": float(np.median(bare_work)) * 1e3,
        "step_work_ms": float(np.median(step_work)) * 1e3,
        "bare_all_threads_ms": float(np.median(bare_time)) * 1e3,
        "cores": float(cores),
        "work_ratio": work_ratio,
        "bare_speedup": speedup,
        "bound_ratio": work_ratio * speedup / cores,
        **lk_work_tail(lk_inputs),
    }


def lk_work_tail(
    inputs: Sequence[tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8], Points]], passes: int = 2
) -> dict[str, float]:
    """The tail the frames themselves bring to one bare LK pass: its CPU time per frame pair
    with OpenCV on one thread (no wait for a core counted), the least of `passes` passes
    (a VM can still bill a stolen moment as CPU time, never the other way), p95 and p99 over
    the median. Frames whose points make LK iterate longer show up here; the machine's stalls
    do not."""
    work = np.full(len(inputs), np.inf)
    with opencv_threads(1):
        for _ in range(passes):
            for i, (before, after, points) in enumerate(inputs):
                c0 = time.process_time()
                cv2.calcOpticalFlowPyrLK(before, after, points, None, **LK_PARAMS)
                work[i] = min(work[i], time.process_time() - c0)
    p95, p99 = np.percentile(work, [95, 99]) / np.median(work)
    return {"lk_work_p95_over_median": float(p95), "lk_work_p99_over_median": float(p99)}


def _median_of_repeats(per_repeat: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, first in per_repeat[0].items():
        out[name] = {k: float(np.median([r[name][k] for r in per_repeat])) for k in first}
    return out


def predict_cost(estimator: Estimator, n: int = 3000) -> dict[str, float]:
    """Per-frame features (the field cleaning included) + predict as `Estimator.step` does it,
    and the bare dot product."""
    points, kept, model = estimator.tracker.points, estimator.kept, estimator.model
    healthy = estimator.tracker.healthy[kept]
    x = estimator.features(points[kept].astype(np.float64), healthy)
    w, b = np.asarray(model.weights_raw), model.intercept_deg

    def features_predict() -> float:
        return float(model.predict(estimator.features(points[kept].astype(np.float64), healthy)))

    def dot() -> float:
        return float(x @ w + b)

    def median_us(fn: Callable[[], float]) -> float:
        samples = []
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(n // 5):
                fn()
            samples.append((time.perf_counter() - t0) / (n // 5))
        return float(np.median(samples)) * 1e6

    return {
        "features_predict_us": median_us(features_predict),
        "dot_only_us": median_us(dot),
        "n_features": int(x.size),
    }


def accuracy(splits: Sequence[Split], size: Size) -> dict[str, dict[str, dict[str, Any]]]:
    """Stream-protocol accuracy of every variant on every split."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for name, config in VARIANTS.items():
        out[name] = {}
        for split in splits:
            t0 = time.perf_counter()
            out[name][split.name] = stream_result(split, size, config)
            note(f"  accuracy {name} {split.name}: {time.perf_counter() - t0:.1f} s")
    return out


@with_one_blas_thread  # as the protocols and the runtime loop run it (firmware_py/cores.py)
def run(
    repeats: int = 3, splits: Sequence[Split] = SPLITS, accuracy_size: Size = None
) -> dict[str, Any]:
    """Time the step of every variant against bare LK, then their stream accuracy."""
    before = machine()
    t_start = time.perf_counter()
    note("bench_pipeline: decoding the clips")
    calib, test = load_clip(PASSIVE.calibrate[0]), load_clip(PASSIVE.test[0])
    for split in splits:
        load_split(split, accuracy_size)
    note("bench_pipeline: calibrating the variants")
    calibrated = {n: calibrate([calib], EstimatorConfig(tracker=c)) for n, c in VARIANTS.items()}
    predict = predict_cost(calibrated["b_default"])
    note(f"bench_pipeline: timing {repeats} x {test.n_frames} frames, interleaved")
    timing = time_steps(calibrated, test, calib.images[-1], repeats)
    note("bench_pipeline: the default step's work, OpenCV on one thread")
    work = work_bound(calibrated["b_default"], test, calib.images[-1])
    note("bench_pipeline: stream accuracy")
    acc = accuracy(splits, accuracy_size)
    med = timing["median"]
    default = med["b_default"]
    return {
        "frame_size": list(BENCH_SIZE),
        "points": calibrated["b_default"].tracker.n_points,
        "timing_clip": f"{PASSIVE.test[0]} ({test.n_frames} frames, calibrated on push_01)",
        "repeats": repeats,
        "timing": timing,
        "predict": predict,
        "work": work,
        "accuracy": acc,
        "accuracy_frame_size": size_label(accuracy_size),
        "targets": {
            "ratio_median_max": TARGET_RATIO,
            "p99_ms_max": TARGET_P99_MS,
            "default_ratio_met": default["ratio_median"] <= TARGET_RATIO,
            "default_p99_met": default["p99_ms"] < TARGET_P99_MS,
        },
        "machine_before": before,
        "machine_after": machine(),
        "elapsed_s": time.perf_counter() - t_start,
    }


def accuracy_cell(r: dict[str, Any]) -> str:
    """`RMSE / R^2` of a stream result, or `failed` when the protocol refused the split."""
    return "failed" if "error" in r else f"{r['rmse_deg']:.2f} / {r['r2']:.3f}"


def report(result: dict[str, Any]) -> None:
    med = result["timing"]["median"]
    base = med[BASELINE]
    print(
        f"\nPipeline step (Estimator.step = track + features + predict) vs one bare LK pass, "
        f"{result['frame_size'][0]}x{result['frame_size'][1]}, {result['points']} points, "
        f"{result['timing_clip']}; median of {result['repeats']} interleaved repeats"
    )
    rows: list[list[object]] = [
        [BASELINE, base["median_ms"], base["p99_ms"], 1.0, 1.0, "", "", "", "", "", ""]
    ]
    for name in VARIANTS:
        m = med[name]
        rows.append(
            [
                name,
                m["median_ms"],
                m["p99_ms"],
                m["ratio_median"],
                m["ratio_of_medians"],
                m["f2f_lk_ms"],
                m["fb_lk_ms"],
                m["register_lk_ms"],
                m["rest_ms"],
                f"{m['disagreements_per_frame']:.0f}",
                f"{m['keyframes']:.0f}",
            ]
        )
    print(
        table(
            [
                "variant",
                "median ms",
                "p99 ms",
                "ratio(med)",
                "med/med",
                "f2f LK",
                "FB LK",
                "reg LK",
                "rest",
                "disagree/fr",
                "keyframes",
            ],
            rows,
        )
    )
    p = result["predict"]
    print(
        "f2f/FB/reg LK: median ms of the tracker's own LK calls; rest: the step minus them "
        "(keyframe search, health masks, features, predict)"
    )
    print(
        f"features + predict per frame: {p['features_predict_us']:.1f} us "
        f"(bare dot product {p['dot_only_us']:.1f} us, {p['n_features']} features); "
        f"included in every step above"
    )
    tg = result["targets"]
    d = med["b_default"]
    print(
        f"targets (default): median ratio {d['ratio_median']:.2f}x <= {tg['ratio_median_max']}x "
        f"{'MET' if tg['default_ratio_met'] else 'MISSED'}; p99 {d['p99_ms']:.2f} ms < "
        f"{tg['p99_ms_max']} ms {'MET' if tg['default_p99_met'] else 'MISSED'} "
        f"(bare LK p99 {base['p99_ms']:.2f} ms in the same run)"
    )
    w = result["work"]
    print(
        f"work bound (default): with OpenCV on one thread the step is {w['step_work_ms']:.2f} ms"
        f" of CPU a frame, the bare pass {w['bare_work_ms']:.2f} ({w['work_ratio']:.2f}x); the "
        f"bare pass on {w['cores']:.0f} threads {w['bare_all_threads_ms']:.2f} ms "
        f"({w['bare_speedup']:.2f}x faster): no schedule of this step on {w['cores']:.0f} cores "
        f"could come under {w['bound_ratio']:.2f}x it. The bare pass's one-thread work per "
        f"frame (least of two passes): p95 {w['lk_work_p95_over_median']:.2f}x, p99 "
        f"{w['lk_work_p99_over_median']:.2f}x its median (CPU time: the tail the frames bring, "
        "without the machine's)"
    )
    mb, ma = result["machine_before"], result["machine_after"]
    print(
        f"machine: {mb['cpus']} CPUs, OpenCV {mb['cv2_version']} with {mb['cv2_threads']} "
        f"threads, load average {mb['load_avg_1min']} -> {ma['load_avg_1min']}"
    )

    acc = result["accuracy"]
    splits = list(next(iter(acc.values())))
    print(f"\nStream accuracy per variant ({result['accuracy_frame_size']}): RMSE deg / R^2")
    rows = []
    for name, per_split in acc.items():
        rows.append([name] + [accuracy_cell(per_split[s]) for s in splits])
    print(table(["variant", *splits], rows))
    for name, per_split in acc.items():
        for s, r in per_split.items():
            if "error" in r:
                print(f"  {name} on {s} failed: {r['error']}")
    print(
        "points kept (tracked through calibration) / kept but lost by the end of the test / "
        "keyframes:"
    )
    rows = [
        [name]
        + [
            "-"
            if "error" in ps[s]
            else f"{ps[s]['points_kept']} / {ps[s]['kept_lost_by_end']} / {ps[s]['keyframes']}"
            for s in splits
        ]
        for name, ps in acc.items()
    ]
    print(table(["variant", *splits], rows))
    print(f"bench_pipeline took {result['elapsed_s']:.0f} s")


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="accuracy on the passive split only")
    parser.add_argument(
        "--accuracy-512", action="store_true", help="accuracy on the 512x512 timing frames"
    )
    args = parser.parse_args(argv)
    report(
        run(
            args.repeats,
            (PASSIVE,) if args.quick else SPLITS,
            BENCH_SIZE if args.accuracy_512 else None,
        )
    )


if __name__ == "__main__":
    main()
