"""Drift over long simulated sessions: the stream protocol per trial, and 10 minutes per minute.

Two measurements on the realistic phantom (speckle decorrelation, out-of-plane motion, probe
slip 0.3 mm/min, noise, activation), 256x256 px, up to 400 points, strictly causal with the
same `Estimator` the firmware runs:

- stream: calibrate on trial 1, then trials 2-5 as one stream (6 cycles = 24 s each), as the
  shortened `sonojoint demo` did until it went to 8 cycles; issue 2's target is <= 3 deg.
- session: calibrate on one 24 s trial, then a 10-minute trial (150 cycles); issue 4's target
  is RMSE of the last minute <= 1.3x that of the first.

Every feature configuration below is fitted from one calibration and runs on one tracked
stream (they share the tracker: `Calibrator.fit(fs, config)`, `Estimator.estimate()`), so the
tracking, which costs nearly all of the time, runs once and the configurations differ only in
what they make of the same points.

    python -m bench.bench_drift [--minutes 10] [--skip-stream] [--skip-session] [--full]
        [--seed S] [--tracker JSON]

`--tracker '{"max_level": 2}'` changes those TrackerConfig fields in every tracker (the default
one and the long-session one), to measure a tracker setting on both long-session figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from firmware_py.estimation.estimator import PAPER_LAMBDA, Calibrator, Estimator, EstimatorConfig
from firmware_py.estimation.metrics import rmse
from firmware_py.estimation.tracking import TrackerConfig
from hal.types import GreyImage
from sim_devices.participant import Participant, ParticipantConfig
from sim_devices.phantom import Phantom, PhantomConfig
from sonojoint.simulation import SimRecording, simulated_session

from .bench_pipeline import add_tracker_argument

SIZE_PX = 256
POINTS = 400
TARGET_STREAM_DEG = 3.0
TARGET_RATIO = 1.3

FloatArray = npt.NDArray[np.float64]
Tracker = dict[str, Any] | None  # TrackerConfig fields to change in every tracker (--tracker)

# name -> what differs from the default EstimatorConfig; "tracker": "long-session" gives the
# configuration the long-session tracker (TrackerConfig.long_session, one shared by all that ask
# for it), the others share the default one.
CONFIGS: dict[str, dict[str, Any]] = {
    "default (relative, cleaned, common scale, lambda 300)": {},
    "per-feature scale, lambda 10 (default until 2026-12-17)": {
        "common_scale": False,
        "lam": PAPER_LAMBDA,
    },
    "absolute, per-feature scale, lambda 10 (the paper's)": {
        "relative_features": False,
        "field": None,
        "common_scale": False,
        "lam": PAPER_LAMBDA,
    },
    "common scale, lambda 100": {"lam": 100.0},
    "field features": {"features": "field"},
    "default, long-session tracker": {"tracker": "long-session"},
}


def _configs(points: int = POINTS, tracker: Tracker = None) -> dict[str, EstimatorConfig]:
    """CONFIGS, every tracker with the `tracker` field changes (the --tracker option)."""
    changes_all: dict[str, Any] = {"max_corners": points} | (tracker or {})
    default, long_session = TrackerConfig(**changes_all), TrackerConfig.long_session(**changes_all)
    configs = {}
    for name, changes in CONFIGS.items():
        changes = dict(changes)
        chosen = long_session if changes.pop("tracker", "default") == "long-session" else default
        configs[name] = dataclasses.replace(EstimatorConfig(tracker=chosen), **changes)
    return configs


def _calibrate(
    recordings: Sequence[SimRecording], points: int = POINTS, tracker: Tracker = None
) -> dict[str, Estimator]:
    """One calibration per tracker setting; the models of one calibration share its tracker."""
    configs = _configs(points, tracker)
    calibrators: dict[TrackerConfig, Calibrator] = {}
    for config in configs.values():
        if config.tracker not in calibrators:
            calibrators[config.tracker] = calibrator = Calibrator(config)
            for recording in recordings:
                calibrator.add_recording(recording)
    return {name: calibrators[config.tracker].fit(63.0, config) for name, config in configs.items()}


def estimate_shared(
    estimators: dict[str, Estimator], frames: Iterable[GreyImage], t_s: FloatArray
) -> dict[str, FloatArray]:
    """Every configuration's estimate of every frame; each shared tracker steps once a frame.

    As `Estimator.step` does: every model estimates from the tracked frame, then the tracker
    settles it (registration), so each model sees what it would have seen alone.
    """
    out: dict[str, list[float]] = {name: [] for name in estimators}
    stepping: dict[int, str] = {}  # one estimator per tracker steps it; the others only estimate
    for name, estimator in estimators.items():
        stepping.setdefault(id(estimator.tracker), name)
    for frame, t in zip(frames, t_s, strict=True):
        for name in stepping.values():
            out[name].append(estimators[name].observe(frame, float(t)).angle_deg)
        for name, estimator in estimators.items():
            if stepping[id(estimator.tracker)] != name:
                out[name].append(estimator.estimate().angle_deg)
        for name in stepping.values():  # the drift control once every model has its angle
            estimators[name].settle()
    return {name: np.asarray(values) for name, values in out.items()}


def run_stream(
    seed: int = 0,
    trials: int = 5,
    cycles: int = 6,
    size_px: int = SIZE_PX,
    points: int = POINTS,
    tracker: Tracker = None,
) -> dict[str, Any]:
    """Calibrate on trial 1, estimate trials 2..n as one stream: RMSE per trial and pooled."""
    session = simulated_session(trials, seed, cycles, size_px)
    start = time.perf_counter()
    estimators = _calibrate(session[:1], points, tracker)
    per_trial: dict[str, list[float]] = {name: [] for name in estimators}
    pooled: dict[str, list[FloatArray]] = {name: [] for name in estimators}
    for recording in session[1:]:
        estimates = estimate_shared(estimators, recording.frames(), recording.t_s)
        for name, values in estimates.items():
            per_trial[name].append(rmse(recording.angle_deg, values))
            pooled[name].append(values - recording.angle_deg)
    return {
        "per_trial_deg": per_trial,
        "pooled_deg": {
            n: float(np.sqrt(np.mean(np.concatenate(e) ** 2))) for n, e in pooled.items()
        },
        "target_deg": TARGET_STREAM_DEG,
        "size_px": size_px,
        "points": points,
        "cycles": cycles,
        "elapsed_s": time.perf_counter() - start,
    }


def run_session(minutes: float = 10.0, seed: int = 0, tracker: Tracker = None) -> dict[str, Any]:
    """Calibrate on 24 s, then a `minutes`-long trial: RMSE per minute, last over first."""
    phantom = Phantom(
        PhantomConfig.realistic(
            seed, height_px=SIZE_PX, width_px=SIZE_PX, mm_per_px=0.08 * 512 / SIZE_PX
        )
    )
    calibration = SimRecording(
        "calibration", Participant(ParticipantConfig(seed=seed, n_cycles=6), trial=0), phantom, 0.0
    )
    session = SimRecording(
        "session",
        Participant(ParticipantConfig(seed=seed, n_cycles=round(minutes * 60 / 4.0)), trial=1),
        phantom,
        calibration.participant.duration_s,
    )
    start = time.perf_counter()
    estimators = _calibrate([calibration], tracker=tracker)
    estimates = estimate_shared(estimators, session.frames(), session.t_s)
    elapsed = time.perf_counter() - start
    truth = session.angle_deg  # the goniometer, as everywhere else
    since = session.t_s - session.t_s[0]
    per_minute: dict[str, list[float]] = {}
    for name, values in estimates.items():
        per_minute[name] = []
        for minute in range(int(np.ceil(minutes))):
            part = (since >= 60 * minute) & (since < 60 * (minute + 1))
            per_minute[name].append(rmse(truth[part], values[part]))
    ratio = {name: values[-1] / values[0] for name, values in per_minute.items()}
    return {
        "minutes": minutes,
        "frames": len(truth),
        "frames_per_s": len(truth) / elapsed,
        "rmse_per_minute_deg": per_minute,
        "last_over_first": ratio,
        "target_ratio": TARGET_RATIO,
    }


def run(
    minutes: float = 10.0,
    seed: int = 0,
    stream: bool = True,
    session: bool = True,
    full: bool = False,
    tracker: Tracker = None,
) -> dict[str, Any]:
    """Both measurements (what `python -m bench drift` records); `full`: the stream protocol
    at the paper's size (18 cycles, 512 px, 1000 points) instead of the shortened demo's;
    `tracker`: TrackerConfig fields changed in every tracker."""
    result: dict[str, Any] = {"configs": CONFIGS, "tracker_changes": tracker or {}}
    if stream:
        size = (18, 512, 1000) if full else (6, SIZE_PX, POINTS)
        result["stream"] = run_stream(seed, 5, *size, tracker=tracker)
    if session:
        result["session"] = run_session(minutes, seed, tracker)
    return result


def report(result: dict[str, Any]) -> None:
    width = max(len(name) for name in CONFIGS)
    if result.get("tracker_changes"):
        print(f"every tracker with {result['tracker_changes']} (--tracker)")
    if "stream" in result:
        stream = result["stream"]
        print(
            f"stream protocol (calibrate on trial 1, trials 2-5 causally; {stream['cycles']} "
            f"cycles, {stream['size_px']} px, {stream['points']} points, "
            f"{stream['elapsed_s']:.0f} s): RMSE per trial, pooled (deg)"
        )
        for name, values in stream["per_trial_deg"].items():
            verdict = "met" if max(values) <= TARGET_STREAM_DEG else "MISSED"
            print(
                f"  {name:<{width}}  "
                + "  ".join(f"{v:5.2f}" for v in values)
                + f"   pooled {stream['pooled_deg'][name]:5.2f}  (<= 3 each: {verdict})"
            )
    if "session" in result:
        session = result["session"]
        print(
            f"{session['minutes']:g}-minute session, {session['frames']} frames at "
            f"{session['frames_per_s']:.0f}/s: RMSE per minute (deg), last / first"
        )
        for name, values in session["rmse_per_minute_deg"].items():
            ratio = session["last_over_first"][name]
            verdict = "met" if ratio <= TARGET_RATIO else "MISSED"
            print(
                f"  {name:<{width}}  "
                + " ".join(f"{v:5.1f}" for v in values)
                + f"   {ratio:5.2f} (<= 1.3: {verdict})"
            )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m bench.bench_drift",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--minutes", type=float, default=10.0, help="session length (10)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-stream", action="store_true", help="only the long session")
    parser.add_argument("--skip-session", action="store_true", help="only the stream protocol")
    parser.add_argument(
        "--full",
        action="store_true",
        help="stream protocol at the paper's size: 18 cycles, 512 px, 1000 points (slow)",
    )
    add_tracker_argument(parser)
    args = parser.parse_args(argv)
    stream, session = not args.skip_stream, not args.skip_session
    report(run(args.minutes, args.seed, stream, session, args.full, args.tracker))


if __name__ == "__main__":
    main()
