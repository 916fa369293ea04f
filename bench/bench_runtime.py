"""The runtime loop per frame, against one bare LK pass, its memory over a long stream, and the
effective latency (compute + filter delay).

(a) Latency: `RuntimeLoop.step()` (track with health checks, image health, predict, state
    machine, CAN angle frame on `virtual`, link poll, then the drift control: keyframe
    registration) at 512x512 with up to 1000 points, on simulated frames
    (sonojoint.simulation, the phantom), against ONE bare `cv2.calcOpticalFlowPyrLK` (win 21,
    3 levels) from the previous frame on the tracker's healthy points (what its own pass gets),
    interleaved frame by frame in the same run. Two figures: the latency (frame to its angle
    frame sent, which the targets are about) and the whole iteration (the registration after
    the send included). Median of per-frame ratios, p99.
(b) Memory: the same loop fed N frames faster than real time (stream time base) at small frames
    (160 px, the HIL size), cycling a recorded trial; RSS (/proc/self/statm) after warm-up and
    at the end, and tracemalloc's net allocation between two steady-state snapshots per frame.
(c) Effective latency: compute p50 + the configured filter's delay at 0.25 Hz (filters.delay_s).

Run: ``python -m bench.bench_runtime [--frames N]``. Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
import tracemalloc
from collections.abc import Sequence
from typing import Any

import can
import cv2
import numpy as np
import numpy.typing as npt

from firmware_py.cores import with_one_blas_thread
from firmware_py.estimation.estimator import Calibrator, Estimator, EstimatorConfig
from firmware_py.estimation.filters import delay_s
from firmware_py.estimation.tracking import TrackerConfig
from firmware_py.runtime.loop import LoopConfig, RuntimeLoop
from hal.can_link import CanConfig, CanLink
from hal.types import Frame, GreyImage
from hal.video_source import EndOfStreamError
from sonojoint.simulation import simulated_session

from .bench_pipeline import lk_work_tail

LK: dict[str, Any] = {"winSize": (21, 21), "maxLevel": 3}
FS = 63.0
ONE_HOUR = 226_800


class ListSource:
    """Frames from memory, `n` of them, cycling the images; then end of stream."""

    def __init__(self, images: Sequence[GreyImage], n: int) -> None:
        self.images, self.n, self.i = images, n, 0

    def read(self, timeout_s: float) -> Frame:
        if self.i >= self.n:
            raise EndOfStreamError("done")
        i = self.i
        self.i += 1
        return Frame(i, i / FS, time.monotonic_ns(), self.images[i % len(self.images)])


def _model(size: int, corners: int) -> tuple[Estimator, list[GreyImage]]:
    calib, test = simulated_session(2, seed=0, n_cycles=1, size_px=size)
    config = EstimatorConfig(tracker=dataclasses.replace(TrackerConfig(), max_corners=corners))
    cal = Calibrator(config)
    for frame, t, angle in zip(calib.frames(), calib.t_s, calib.angle_deg, strict=True):
        cal.add(frame, float(t), float(angle))
    return cal.fit(FS), list(test.frames())


def _loop(estimator: Estimator, source: ListSource, channel: str) -> tuple[RuntimeLoop, CanLink]:
    link = CanLink(CanConfig(channel=channel), bus=can.Bus(interface="virtual", channel=channel))
    config = LoopConfig(time_base="stream", exo_heartbeat=False, watchdog_periods=None)
    return RuntimeLoop(source, estimator, link, config), link


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def latency(size: int = 512, corners: int = 1000, frames: int = 1500) -> dict[str, Any]:
    """Per frame, interleaved: one bare LK pass, then one loop iteration on the same frame.

    The simulated test trial (one 4 s cycle) is played forward, backward, forward, ... to
    `frames` frames: the motion stays continuous, and a p99 rests on enough frames.

    Two figures per iteration: its latency (the frame's host time, stamped when the source
    hands it out, to just after its angle frame was sent: `Iteration.latency_ms`, what the
    loop's histogram counts) and its whole duration (everything the frame costs, the drift
    control that runs after the send included).
    """
    estimator, trial = _model(size, corners)
    there_and_back = trial + trial[-2:0:-1]
    images = [there_and_back[i % len(there_and_back)] for i in range(frames)]
    loop, link = _loop(estimator, ListSource(images, len(images)), f"bench-rt-{os.getpid()}")
    loop.start(loop.source.read(1.0))
    step_s: list[float] = []
    latency_ms: list[float] = []
    lk_s: list[float] = []
    lk_inputs: list[tuple[GreyImage, GreyImage, npt.NDArray[np.float32]]] = []
    previous = images[0]
    try:
        for image in images[1:]:
            # The points the tracker's LK pass gets: the healthy ones (lost ones are left out).
            tracker = estimator.tracker
            points = tracker.points[tracker.healthy].reshape(-1, 1, 2).astype(np.float32)
            t0 = time.perf_counter()
            cv2.calcOpticalFlowPyrLK(previous, image, points, None, **LK)
            t1 = time.perf_counter()
            record = loop.step()
            t2 = time.perf_counter()
            assert record.latency_ms is not None
            lk_s.append(t1 - t0)
            lk_inputs.append((previous, image, points))
            step_s.append(t2 - t1)
            latency_ms.append(record.latency_ms)
            previous = image
    except EndOfStreamError:
        pass
    finally:
        link.bus.shutdown()
    step = np.array(step_s[10:]) * 1e3
    lat = np.array(latency_ms[10:])
    lk = np.array(lk_s[10:]) * 1e3
    return {
        "size": size,
        "points": int(estimator.kept.sum()),
        "frames": len(step),
        "latency_p50_ms": float(np.median(lat)),
        "latency_p99_ms": float(np.percentile(lat, 99)),
        "step_p50_ms": float(np.median(step)),
        "step_p99_ms": float(np.percentile(step, 99)),
        "lk_p50_ms": float(np.median(lk)),
        "lk_p99_ms": float(np.percentile(lk, 99)),
        **lk_work_tail(lk_inputs[10:]),
        "median_ratio": float(np.median(lat / lk)),
        "median_ratio_whole_step": float(np.median(step / lk)),
        "target_ratio": 1.3,
        "target_p99_ms": 7.95,
        "load_avg": os.getloadavg(),
    }


def memory(n: int, size: int = 160, corners: int = 150) -> dict[str, Any]:
    estimator, images = _model(size, corners)
    loop, link = _loop(estimator, ListSource(images, n), f"bench-rt-mem-{os.getpid()}")
    warm = min(2000, n // 4)
    marks: dict[str, Any] = {}

    def hook(it: Any) -> None:
        if it.index == warm:
            marks["rss0"] = _rss_bytes()
            tracemalloc.start()
            marks["snap0"] = tracemalloc.take_snapshot()
        elif it.index == n - 2:
            marks["snap1"] = tracemalloc.take_snapshot()
            tracemalloc.stop()
            marks["rss1"] = _rss_bytes()

    loop.on_iteration = hook
    t0 = time.perf_counter()
    try:
        loop.run()
    finally:
        link.bus.shutdown()
    wall = time.perf_counter() - t0
    diff = marks["snap1"].compare_to(marks["snap0"], "lineno")
    net = sum(d.size_diff for d in diff)
    top = [str(d) for d in diff[:3]]
    steady = n - 2 - warm
    growth = marks["rss1"] - marks["rss0"]
    return {
        "frames": n,
        "size": size,
        "warmup_frames": warm,
        "wall_s": wall,
        "frames_per_s": n / wall,
        "rss_growth_bytes": growth,
        "rss_growth_per_hour_extrapolated_bytes": growth / steady * ONE_HOUR,
        "tracemalloc_net_bytes": net,
        "tracemalloc_bytes_per_frame": net / steady,
        "tracemalloc_top": top,
        "target_rss_growth_bytes": 1 << 20,
    }


@with_one_blas_thread  # as RuntimeLoop.run runs (firmware_py/cores.py)
def run(frames: int = 20_000) -> dict[str, Any]:
    lat = latency()
    mem = memory(frames)
    config = EstimatorConfig().filter
    filt = delay_s(config, FS, 0.25)
    return {
        "latency": lat,
        "memory": mem,
        "effective_latency_ms": {
            "compute_p50_ms": lat["latency_p50_ms"],
            "filter": config.kind,
            "filter_delay_ms_at_0_25_hz": filt * 1e3,
            "total_ms": lat["latency_p50_ms"] + filt * 1e3,
        },
    }


def report(r: dict[str, Any]) -> None:
    lat, mem, eff = r["latency"], r["memory"], r["effective_latency_ms"]

    def ok(met: bool) -> str:
        return "MET" if met else "MISSED"

    print(f"\nRuntime loop (bench_runtime), {lat['size']} px, {lat['points']} points")
    print(
        f"  latency (frame to angle frame sent) p50 {lat['latency_p50_ms']:.2f} ms, p99 "
        f"{lat['latency_p99_ms']:.2f} ms (target < 7.95: {ok(lat['latency_p99_ms'] < 7.95)}); "
        f"bare LK p50 {lat['lk_p50_ms']:.2f} ms, p99 {lat['lk_p99_ms']:.2f} ms; median ratio "
        f"{lat['median_ratio']:.2f}x (target <= 1.3: {ok(lat['median_ratio'] <= 1.3)}); "
        f"bare LK's one-thread CPU work (least of two passes) p95 "
        f"{lat['lk_work_p95_over_median']:.2f}x, p99 {lat['lk_work_p99_over_median']:.2f}x its "
        "median (the frames' share of the tail)"
    )
    print(
        f"  whole iteration (drift control after the send included) p50 "
        f"{lat['step_p50_ms']:.2f} ms, p99 {lat['step_p99_ms']:.2f} ms, median ratio "
        f"{lat['median_ratio_whole_step']:.2f}x; load {lat['load_avg']}"
    )
    print(
        f"  memory: {mem['frames']} frames at {mem['size']} px in {mem['wall_s']:.0f} s; RSS "
        f"growth after {mem['warmup_frames']} warm-up frames {mem['rss_growth_bytes'] / 1024:.0f}"
        f" KiB (per hour, extrapolated: {mem['rss_growth_per_hour_extrapolated_bytes'] / 1024:.0f}"
        f" KiB); tracemalloc net {mem['tracemalloc_bytes_per_frame']:.2f} B/frame"
    )
    for line in mem["tracemalloc_top"]:
        print(f"    {line}")
    print(
        f"  effective latency: compute p50 {eff['compute_p50_ms']:.2f} ms + filter "
        f"({eff['filter']}) {eff['filter_delay_ms_at_0_25_hz']:.2f} ms = {eff['total_ms']:.2f} ms"
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_runtime")
    parser.add_argument("--frames", type=int, default=20_000, help="memory run length")
    args = parser.parse_args(argv)
    report(run(args.frames))


if __name__ == "__main__":
    main()
