"""The plain paper pipeline as a baseline for our estimator, on the same real clips.

Baseline ("paper"): Shi–Tomasi on the first frame (1000 corners, quality 0.01, min distance 7,
block 7, no border mask), frame-to-frame pyramidal LK through the whole stream (window 21, 3
levels, no keyframes, no re-acquisition, also across the pause between clips), keep only the
points with LK status 1 in every frame of the whole stream (calibration and test: the offline
selection looks ahead), raw x/y coordinates as features, ridge with lambda 10 on z-scored
features (`fit_ridge(X, y, 10.0)`, the paper's closed form), no filter.

Ours: the `stream` protocol with the default `EstimatorConfig` (keyframe-registered tracker,
points healthy through the calibration, strictly causal, no filter).

Splits: passive ROM 01 push_01 -> push_02 (the key one: muscle deforms while the joint turns)
and isokinetic 030/120/210/500 run 01, push_01+02 -> push_03+04. Also `within_trial` on each of
the 2 passive clips for both (first 4/5 trains, last 1/5 validates). A passive clip is a single
one-way sweep, so within-trial validation is extrapolation to angles never trained on: reported
anyway, read it as such. Ours within-trial is shown without a filter (like the baseline) and with
the zero-phase filter `sonojoint evaluate --within-trial` applies by default.

Frames are the ROI crop at its own 720x574, as ``sonojoint evaluate --roi 214,44,720,574`` sees
them (``--size512`` for the 512x512 frames of the timing benches).
Run: ``python -m bench.baseline_paper [--quick] [--size512] [--tracker JSON]`` (``--tracker``
changes our tracker's settings, e.g. ``'{"max_level": 2}'``).
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from firmware_py.estimation.estimator import PAPER_LAMBDA, EstimatorConfig
from firmware_py.estimation.filters import FilterConfig
from firmware_py.estimation.metrics import r2, rmse
from firmware_py.estimation.protocols import split_train_validation, within_trial
from firmware_py.estimation.recording import ArrayRecording
from firmware_py.estimation.ridge import fit_ridge
from firmware_py.estimation.tracking import TrackerConfig

from .bench_pipeline import (
    BENCH_SIZE,
    MORE_SPLITS,
    PASSIVE,
    SPLITS,
    Size,
    Split,
    add_tracker_argument,
    load_clip,
    load_split,
    machine,
    note,
    size_label,
    stream_result,
    table,
)

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

CORNERS: dict[str, Any] = {
    "maxCorners": 1000,
    "qualityLevel": 0.01,
    "minDistance": 7,
    "blockSize": 7,
}
LK: dict[str, Any] = {
    "winSize": (21, 21),
    "maxLevel": 3,
    "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
}


def paper_track(recordings: Sequence[ArrayRecording]) -> tuple[FloatArray, BoolArray]:
    """Every frame's point coordinates (frames, points, 2) and which points never lost status 1."""
    frames = np.concatenate([r.images for r in recordings])
    corners = cv2.goodFeaturesToTrack(frames[0], **CORNERS)
    points = np.asarray(corners, dtype=np.float32).reshape(-1, 1, 2)
    always = np.ones(len(points), dtype=bool)
    out = np.empty((len(frames), len(points), 2), dtype=np.float64)
    out[0] = points[:, 0]
    for i in range(1, len(frames)):
        moved, status, _ = cv2.calcOpticalFlowPyrLK(frames[i - 1], frames[i], points, None, **LK)
        points = np.asarray(moved, dtype=np.float32)
        always &= status.ravel().astype(bool)
        out[i] = points[:, 0]
    return out, always


def paper_stream(recordings: Sequence[ArrayRecording], n_calibrate: int) -> dict[str, Any]:
    """Calibrate the paper pipeline on the first clips, estimate the rest."""
    points, always = paper_track(recordings)
    if not always.any():
        return {"error": "every point lost", "rmse_deg": math.nan, "r2": math.nan}
    features = points[:, always, :].reshape(len(points), -1)
    angles = np.concatenate([r.angle_deg for r in recordings])
    n_cal = sum(r.n_frames for r in recordings[:n_calibrate])
    model = fit_ridge(features[:n_cal], angles[:n_cal], PAPER_LAMBDA)
    estimate = model.predict(features[n_cal:])
    return {
        "rmse_deg": rmse(angles[n_cal:], estimate),
        "r2": r2(angles[n_cal:], estimate),
        "points_found": len(always),
        "points_kept": int(always.sum()),
    }


def paper_within_trial(recording: ArrayRecording) -> dict[str, Any]:
    """The paper pipeline within one clip: first 4/5 trains, last 1/5 validates, no filter."""
    points, always = paper_track([recording])
    features = points[:, always, :].reshape(len(points), -1)
    train, validation = split_train_validation(recording.n_frames)
    model = fit_ridge(features[train], recording.angle_deg[train], PAPER_LAMBDA)
    estimate = model.predict(features[validation])
    measured = recording.angle_deg[validation]
    return {
        "rmse_deg": rmse(measured, estimate),
        "r2": r2(measured, estimate),
        "points_kept": int(always.sum()),
    }


def ours_within_trial(recording: ArrayRecording, kind: str) -> dict[str, Any]:
    filt = FilterConfig(kind="none") if kind == "none" else FilterConfig(kind="zerophase")
    result = within_trial([recording], EstimatorConfig(), None, filt)
    return {"rmse_deg": result.rmse_deg, "r2": result.r2, "points_kept": result.points_kept}


def run(
    splits: Sequence[Split] = SPLITS, size: Size = None, tracker: TrackerConfig | None = None
) -> dict[str, Any]:
    """Both pipelines on `splits`; ours with `tracker` (default: the default TrackerConfig)."""
    tracker = tracker or TrackerConfig()
    before = machine()
    t_start = time.perf_counter()
    stream_rows: dict[str, dict[str, Any]] = {}
    for split in splits:
        t0 = time.perf_counter()
        recordings = load_split(split, size)
        stream_rows[split.name] = {
            "paper": paper_stream(recordings, len(split.calibrate)),
            "ours": stream_result(split, size, tracker),
            "calibrate": list(split.calibrate),
            "test": list(split.test),
        }
        note(f"  baseline_paper stream {split.name}: {time.perf_counter() - t0:.1f} s")
    trial_rows: dict[str, dict[str, Any]] = {}
    for name in (*PASSIVE.calibrate, *PASSIVE.test):
        t0 = time.perf_counter()
        recording = load_clip(name, size)
        trial_rows[name] = {
            "paper": paper_within_trial(recording),
            "ours_no_filter": ours_within_trial(recording, "none"),
            "ours_zerophase": ours_within_trial(recording, "zerophase"),
        }
        note(f"  baseline_paper within-trial {name}: {time.perf_counter() - t0:.1f} s")
    return {
        "frame_size": size_label(size),
        "stream": stream_rows,
        "within_trial": trial_rows,
        "machine_before": before,
        "machine_after": machine(),
        "elapsed_s": time.perf_counter() - t_start,
    }


def report(result: dict[str, Any]) -> None:
    print(
        f"\nPaper pipeline vs ours, stream protocol ({result['frame_size']}): test RMSE (deg), "
        "R^2, points used"
    )
    rows: list[list[object]] = []
    for name, row in result["stream"].items():
        p, o = row["paper"], row["ours"]
        rows.append(
            [
                name,
                p["rmse_deg"],
                p["r2"],
                p.get("points_kept", 0),
                o["rmse_deg"],
                o["r2"],
                o.get("points_kept", "-"),
                f"{p['rmse_deg'] / o['rmse_deg']:.2f}x",
            ]
        )
    print(
        table(
            [
                "split",
                "paper RMSE",
                "paper R2",
                "paper pts",
                "ours RMSE",
                "ours R2",
                "ours pts",
                "paper/ours",
            ],
            rows,
        )
    )
    paper_sum = sum(row["paper"]["rmse_deg"] for row in result["stream"].values())
    ours_sum = sum(row["ours"]["rmse_deg"] for row in result["stream"].values())
    print(f"summed over {len(rows)} splits: paper {paper_sum:.2f} deg, ours {ours_sum:.2f} deg")
    print(
        "\nWithin-trial (first 4/5 train, last 1/5 validate; a one-way sweep: extrapolation): "
        "RMSE deg / R^2"
    )
    rows = []
    for name, row in result["within_trial"].items():
        rows.append(
            [name]
            + [
                f"{row[k]['rmse_deg']:.2f} / {row[k]['r2']:.3f} ({row[k]['points_kept']} pts)"
                for k in ("paper", "ours_no_filter", "ours_zerophase")
            ]
        )
    print(table(["clip", "paper (no filter)", "ours (no filter)", "ours (zero-phase 3 Hz)"], rows))
    mb, ma = result["machine_before"], result["machine_after"]
    print(
        f"baseline_paper took {result['elapsed_s']:.0f} s; load average "
        f"{mb['load_avg_1min']} -> {ma['load_avg_1min']}"
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="paper pipeline vs ours on the baxter-mg clips")
    parser.add_argument("--size512", action="store_true", help="the 512x512 timing frames")
    parser.add_argument("--quick", action="store_true", help="the passive split only")
    parser.add_argument(
        "--more-splits",
        action="store_true",
        help="then seven more splits of the same clips (the five reversed, isokinetic 500 run 02 "
        "both ways; bench_pipeline.MORE_SPLITS)",
    )
    add_tracker_argument(parser)
    args = parser.parse_args(argv)
    splits = (PASSIVE,) if args.quick else SPLITS
    splits += MORE_SPLITS if args.more_splits else ()
    report(run(splits, BENCH_SIZE if args.size512 else None, TrackerConfig(**args.tracker)))


if __name__ == "__main__":
    main()
