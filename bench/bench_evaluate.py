"""`evaluate` end to end, decoding included, in frames per second at 512x512 with 1000 points.

The baxter-mg passive clips (push_01, 394 frames; push_02, 397 frames), cropped to the B-mode
ROI and resized to 512x512, are written as two videos (cv2.VideoWriter, mp4v; MJPG if mp4v is
unavailable) into a temporary folder, each with a CSV `frame,time_s,angle_deg`. Then
`stream([clip_1, clip_2], 1, EstimatorConfig())` runs on them through `open_clip`: decode,
track, fit on clip 1, estimate clip 2. That is what `sonojoint evaluate a b --calibrate 1` does
apart from printing; the CLI itself is timed once too.

In the same run and interleaved with it, per repeat: decoding alone, and decoding plus one bare
LK pass per frame (the cost floor of any LK pipeline), so the figure can be read against the
machine's state. Then, still in each repeat, the floor and the stream again with OpenCV on one
thread, for their CPU work: cores over the work a frame is the rate that no schedule on this
machine could beat (the work bound). The ridge fit inside `stream` is timed in place (a
wrapper around the `fit_ridge` the calibrator calls) and given as a share of the run; the same
matrix is then fitted with ``lam="auto"`` for its share too (bench_ridge compares the fits
themselves).

Run: ``python -m bench.bench_evaluate [--repeats N]``. Target: >= 150 frames/s on 2 cores.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

import firmware_py.estimation.lambda_choice as lambda_choice_module
from firmware_py.estimation.estimator import EstimatorConfig
from firmware_py.estimation.protocols import stream
from firmware_py.estimation.recording import ArrayRecording
from firmware_py.estimation.ridge import RidgeModel, fit_ridge
from firmware_py.estimation.tracking import TrackerConfig, detect_corners
from hal.video import Clip, open_clip

from .bench_pipeline import (
    BENCH_SIZE,
    LK_PARAMS,
    PASSIVE,
    load_clip,
    machine,
    note,
    opencv_threads,
    table,
)

TARGET_FPS = 150.0


def write_clip(recording: ArrayRecording, folder: Path) -> Path:
    """`recording` as a colour video (grey in 3 channels, like the captures) plus its CSV."""
    height, width = recording.images.shape[1:]
    for fourcc, suffix in (("mp4v", ".mp4"), ("MJPG", ".avi")):
        path = folder / f"{recording.name}{suffix}"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*fourcc), 61.0, (width, height))
        if writer.isOpened():
            break
    else:
        raise RuntimeError("OpenCV can write neither mp4v nor MJPG video here")
    try:
        for image in recording.images:
            writer.write(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
    finally:
        writer.release()
    with path.with_suffix(".csv").open("w") as handle:
        handle.write("frame,time_s,angle_deg\n")
        for i, (t, a) in enumerate(zip(recording.t_s, recording.angle_deg, strict=True)):
            handle.write(f"{i},{t:.6f},{a:.6f}\n")
    return path


@contextlib.contextmanager
def timed_fits(record: list[tuple[float, Any, Any, Any]]) -> Iterator[None]:
    """Time every `fit_ridge` the calibrator makes, keeping its inputs."""
    namespace = vars(lambda_choice_module)  # where `Calibrator.fit`'s choice calls it
    inner = namespace["fit_ridge"]

    def wrapper(X: Any, y: Any, lam: Any = 10.0, **kwargs: Any) -> RidgeModel:
        t0 = time.perf_counter()
        model: RidgeModel = inner(X, y, lam, **kwargs)
        record.append((time.perf_counter() - t0, X, y, model.lam))
        return model

    namespace["fit_ridge"] = wrapper
    try:
        yield
    finally:
        namespace["fit_ridge"] = inner


def decode_only(clips: Sequence[Clip]) -> int:
    return sum(1 for clip in clips for _ in clip.frames())


def decode_bare_lk(clips: Sequence[Clip]) -> int:
    """Decode and one bare LK pass frame to frame (points from the first frame, carried on;
    a point LK loses is dropped, as the tracker leaves its lost points out of LK)."""
    n, previous = 0, None
    points: Any = None
    moved: Any
    status: Any
    for clip in clips:
        for frame in clip.frames():
            if previous is None:
                points = detect_corners(frame, TrackerConfig())
            else:
                moved, status, _ = cv2.calcOpticalFlowPyrLK(
                    previous, frame, points, None, **LK_PARAMS
                )
                points = np.asarray(moved, dtype=np.float32)[status.ravel() == 1]
            previous = frame
            n += 1
    return n


def cpu_seconds_one_thread(clips: Sequence[Clip]) -> dict[str, float]:
    """CPU seconds of decode + bare LK and of the stream, with OpenCV on one thread: no pool
    spinning, so CPU time is their work (the read-ahead decoder's thread counts too)."""
    jobs: dict[str, Callable[[], object]] = {
        "decode_bare_lk": lambda: decode_bare_lk(clips),
        "stream": lambda: stream(clips, 1, EstimatorConfig()),
    }
    out: dict[str, float] = {}
    with opencv_threads(1):
        for name, job in jobs.items():
            c0 = time.process_time()
            job()
            out[name] = time.process_time() - c0
    return out


def work_bound(work_s: dict[str, list[float]], n_frames: int) -> dict[str, float]:
    """Frames/s that no schedule on this machine's cores could beat: cores / (median CPU
    seconds a frame of the one-thread runs)."""
    cores = os.cpu_count() or 1
    out: dict[str, float] = {}
    for name, seconds in work_s.items():
        per_run = float(np.median(seconds))
        out[f"{name}_work_ms_per_frame"] = per_run / n_frames * 1e3
        out[f"{name}_bound_frames_per_s"] = cores * n_frames / per_run
    return out


def time_cli(paths: Sequence[Path], n_frames: int) -> float | str:
    """Frames/s of `sonojoint evaluate a b --calibrate 1` in this process, or why it failed."""
    from sonojoint.cli import main as cli_main  # late: the CLI imports every command

    t0 = time.perf_counter()
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            code = cli_main(["evaluate", *map(str, paths), "--calibrate", "1"])
    except Exception as err:  # another command's module may be mid-edit: not this bench's fault
        return f"CLI failed: {type(err).__name__}: {err}"
    if code != 0:
        return f"CLI exited with {code}"
    return n_frames / (time.perf_counter() - t0)


def run(repeats: int = 3) -> dict[str, Any]:
    before = machine()
    t_start = time.perf_counter()
    recordings = [load_clip(name, BENCH_SIZE) for name in PASSIVE.clips]
    with tempfile.TemporaryDirectory(prefix="sonojoint-bench-") as tmp:
        paths = [write_clip(r, Path(tmp)) for r in recordings]
        clips = [open_clip(p) for p in paths]
        n_frames = sum(c.n_frames for c in clips)
        results: dict[str, list[float]] = {"decode": [], "decode_bare_lk": [], "stream": []}
        fits: list[tuple[float, Any, Any, Any]] = []
        rmse: list[float] = []
        work_s: dict[str, list[float]] = {"decode_bare_lk": [], "stream": []}
        jobs: dict[str, Callable[[], object]] = {
            "decode": lambda: decode_only(clips),
            "decode_bare_lk": lambda: decode_bare_lk(clips),
        }
        for repeat in range(repeats):
            for name, job in jobs.items():
                t0 = time.perf_counter()
                job()
                results[name].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            with timed_fits(fits):
                result, _ = stream(clips, 1, EstimatorConfig())
            results["stream"].append(time.perf_counter() - t0)
            rmse.append(result.rmse_deg)
            for name, seconds in cpu_seconds_one_thread(clips).items():
                work_s[name].append(seconds)
            note(
                f"  repeat {repeat + 1}/{repeats}: stream {n_frames / results['stream'][-1]:.0f} "
                f"frames/s, decode {n_frames / results['decode'][-1]:.0f}, decode + bare LK "
                f"{n_frames / results['decode_bare_lk'][-1]:.0f}"
            )
        work = work_bound(work_s, n_frames)
        cli_fps = time_cli(paths, n_frames)
        codec = paths[0].suffix
    fit_s = float(np.median([f[0] for f in fits]))
    X, y = fits[-1][1], fits[-1][2]
    auto_s = []
    for _ in range(3):
        t0 = time.perf_counter()
        fit_ridge(X, y, "auto")
        auto_s.append(time.perf_counter() - t0)
    auto = float(np.median(auto_s))
    stream_s = float(np.median(results["stream"]))
    fps = {k: n_frames / float(np.median(v)) for k, v in results.items()}
    return {
        "frame_size": list(BENCH_SIZE),
        "clips": [c.name for c in clips],
        "container": codec,
        "frames": n_frames,
        "repeats": repeats,
        "frames_per_s": fps,
        "stream_s": stream_s,
        "stream_over_decode_bare_lk": fps["decode_bare_lk"] / fps["stream"],
        "cli_evaluate_frames_per_s": cli_fps,
        "test_rmse_deg": float(np.median(rmse)),
        "work": work,
        "ridge": {
            "shape": list(np.shape(X)),
            "lambda": fits[-1][3],
            "fit_fixed_s": fit_s,
            "fit_fixed_share": fit_s / stream_s,
            "fit_auto_s": auto,
            "fit_auto_share": auto / (stream_s - fit_s + auto),
        },
        "target_fps": TARGET_FPS,
        "target_met": fps["stream"] >= TARGET_FPS,
        "machine_before": before,
        "machine_after": machine(),
        "elapsed_s": time.perf_counter() - t_start,
    }


def report(result: dict[str, Any]) -> None:
    fps = result["frames_per_s"]
    print(
        f"\nevaluate end to end: stream over 2 clips via open_clip ({', '.join(result['clips'])}; "
        f"{result['frames']} frames, {result['frame_size'][0]}x{result['frame_size'][1]}, "
        f"{result['container']}), median of {result['repeats']} interleaved repeats"
    )
    rows: list[list[object]] = [
        ["decode only", fps["decode"], 1e3 / fps["decode"]],
        ["decode + one bare LK pass", fps["decode_bare_lk"], 1e3 / fps["decode_bare_lk"]],
        ["stream (decode+track+fit+predict)", fps["stream"], 1e3 / fps["stream"]],
    ]
    cli = result["cli_evaluate_frames_per_s"]
    if isinstance(cli, float):
        rows.append(["sonojoint evaluate (CLI, once)", cli, 1e3 / cli])
    print(table(["what", "frames/s", "ms/frame"], rows))
    if not isinstance(cli, float):
        print(cli)
    r = result["ridge"]
    print(
        f"ridge fit inside stream ({r['shape'][0]}x{r['shape'][1]}): lambda {r['lambda']:g} "
        f"{r['fit_fixed_s'] * 1e3:.0f} ms = {r['fit_fixed_share']:.1%} of the run; lam='auto' "
        f"{r['fit_auto_s'] * 1e3:.0f} ms would be {r['fit_auto_share']:.1%} of it"
    )
    print(
        f"target >= {result['target_fps']:.0f} frames/s: {fps['stream']:.0f} "
        f"{'MET' if result['target_met'] else 'MISSED'}; stream runs at "
        f"{1 / result['stream_over_decode_bare_lk']:.0%} of the decode + bare-LK rate; "
        f"test RMSE {result['test_rmse_deg']:.2f} deg"
    )
    w = result["work"]
    print(
        f"work bound (OpenCV on one thread, CPU time of the process): the stream is "
        f"{w['stream_work_ms_per_frame']:.2f} ms of CPU a frame, decode + bare LK "
        f"{w['decode_bare_lk_work_ms_per_frame']:.2f}; on {machine()['cpus']} cores no schedule "
        f"could beat {w['stream_bound_frames_per_s']:.0f} frames/s for the stream "
        f"({w['decode_bare_lk_bound_frames_per_s']:.0f} for decode + bare LK); measured, the "
        f"stream reached {fps['stream'] / w['stream_bound_frames_per_s']:.0%} of its bound, "
        f"decode + bare LK {fps['decode_bare_lk'] / w['decode_bare_lk_bound_frames_per_s']:.0%}"
    )
    mb, ma = result["machine_before"], result["machine_after"]
    print(
        f"machine: {mb['cpus']} CPUs, {mb['cv2_threads']} OpenCV threads, load average "
        f"{mb['load_avg_1min']} -> {ma['load_avg_1min']}; took {result['elapsed_s']:.0f} s"
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="sonojoint evaluate end to end, frames/s")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    report(run(args.repeats))


if __name__ == "__main__":
    main()
