"""Which choice of lambda holds on recordings the model did not see, with the default features.

`fit_ridge(..., "auto")` scores a lambda grid inside the calibration (ridge_cv.py). Whether
that score predicts the error on *later* recordings is the question here: the stream protocol
calibrates on the first recordings and estimates the next ones causally, where the tracking has
drifted, the tissue has moved and the amplitudes differ.

For each case the calibration is tracked once (the default `EstimatorConfig`), a model is fitted
at every lambda of the grid (and at the default, `COMMON_SCALE_LAMBDA`), and all of them
estimate the test recordings on the one tracked stream (`bench_drift.estimate_shared`). So every
lambda's test RMSE is known, "best on test" is the lambda an oracle would pick, and each
selection rule is scored by the test RMSE of the lambda it picks from the calibration alone:

- `loo`: leave one frame out (`fit_ridge`'s default criterion; `sonojoint train` used it until
  2026-12-17, h-block CV since);
- `gcv`: generalized cross-validation;
- `block 1 s`: leave 1 s blocks out; `h-block 4 s`: 4 s blocks (the paper's movement period)
  with 4 s withheld on each side, so no held-out frame is predicted from its own cycle;
- `one trial out` (with 2 or more calibration recordings): refit without each recording, score
  it (brute force, one refit per recording and lambda);
- `default`: no selection, lambda = `COMMON_SCALE_LAMBDA`.

Cases: the simulator (5 trials of 6 cycles, 256 px, 400 points; calibrate on trial 1, or on
trials 1-2 with `--calibrate-trials 2`; estimate the rest), and the 12 real splits of
`baseline_paper --more-splits` (native ROI). A rule that cannot run on a case (a calibration
too short for its blocks) shows "-".

Run: ``python -m bench.bench_lambda [--seeds 0 1 2 3] [--calibrate-trials 1 2] [--no-real]``.
About 2 minutes per simulated case and 3 minutes for the real splits on an idle machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from firmware_py.cores import with_one_blas_thread
from firmware_py.estimation.estimator import (
    COMMON_SCALE_LAMBDA,
    Calibrator,
    EstimatorConfig,
    calibration_features,
)
from firmware_py.estimation.protocols import frame_rate_hz
from firmware_py.estimation.recording import Recording
from firmware_py.estimation.ridge import fit_ridge
from firmware_py.estimation.ridge_cv import RidgeInputError, default_lambda_grid
from firmware_py.estimation.tracking import TrackerConfig

from .bench_drift import estimate_shared
from .bench_pipeline import MORE_SPLITS, SPLITS, DataMissingError, load_split, note

FloatArray = npt.NDArray[np.float64]
# name -> fit_ridge arguments for "auto" (block sizes in seconds, converted at the frame rate)
CV_RULES: dict[str, dict[str, Any]] = {
    "loo": {"criterion": "loo"},
    "gcv": {"criterion": "gcv"},
    "block 1 s": {"criterion": "block", "block_s": 1.0, "gap_s": 0.0},
    "h-block 4 s": {"criterion": "block", "block_s": 4.0, "gap_s": 4.0},
}
RULES = (*CV_RULES, "one trial out", "default")


def _key(lam: float) -> str:
    return f"{lam:.6g}"


def one_trial_out(
    features: FloatArray, angles: FloatArray, bounds: Sequence[int], lams: FloatArray
) -> FloatArray:
    """Mean squared error of each lambda when each recording is predicted from the others."""
    curve = np.zeros(lams.size)
    for lo, hi in itertools.pairwise(bounds):
        train = np.r_[0:lo, hi : len(angles)]
        for k, lam in enumerate(lams):
            model = fit_ridge(features[train], angles[train], float(lam), common_scale=True)
            curve[k] += float(np.sum((model.predict(features[lo:hi]) - angles[lo:hi]) ** 2))
    return curve / len(angles)


def _largest_best(lams: FloatArray, curve: FloatArray) -> float:
    """The lambda of the lowest score; among equal scores the largest (as CVCurve does)."""
    return float(lams[curve.size - 1 - int(np.argmin(curve[::-1]))])


def study(
    name: str, calibration: Sequence[Recording], tests: Sequence[Recording], config: EstimatorConfig
) -> dict[str, Any]:
    calibrator = Calibrator(config)
    for recording in calibration:
        calibrator.add_recording(recording)
    fs = frame_rate_hz(np.concatenate([r.t_s for r in calibration]))
    default = calibrator.fit(fs)  # sets the kept points (and ends the tracker's learning)
    kept_points = np.stack([p[default.kept] for p in calibrator.points]).astype(np.float64)
    features, _ = calibration_features(kept_points, config)
    angles = np.asarray(calibrator.angles)
    grid = default_lambda_grid()
    chosen: dict[str, float | None] = {}
    for rule, args in CV_RULES.items():
        blocks = {
            "block_frames": max(1, round(args.get("block_s", 1.0) * fs)),
            "gap_frames": round(args.get("gap_s", 0.0) * fs),
        }
        try:
            model = fit_ridge(
                features, angles, "auto", criterion=args["criterion"], common_scale=True, **blocks
            )
            chosen[rule] = model.lam
        except RidgeInputError:  # blocks too long for this calibration
            chosen[rule] = None
    bounds = [int(b) for b in np.cumsum([0, *(r.n_frames for r in calibration)])]
    chosen["one trial out"] = (
        _largest_best(grid, one_trial_out(features, angles, bounds, grid))
        if len(calibration) >= 2
        else None
    )
    chosen["default"] = COMMON_SCALE_LAMBDA
    lams = sorted({*map(float, grid), COMMON_SCALE_LAMBDA})
    estimators = {
        _key(lam): calibrator.fit(fs, dataclasses.replace(config, lam=lam)) for lam in lams
    }
    errors: dict[str, list[FloatArray]] = {k: [] for k in estimators}
    for recording in tests:
        for k, estimate in estimate_shared(estimators, recording.frames(), recording.t_s).items():
            errors[k].append(estimate - recording.angle_deg)
    test = {k: float(np.sqrt(np.mean(np.concatenate(e) ** 2))) for k, e in errors.items()}
    best = min(test, key=lambda k: test[k])
    note(f"  bench_lambda {name}: done")
    return {
        "case": name,
        "frames": features.shape[0],
        "features": features.shape[1],
        "lam": chosen,
        "test_rmse_deg": {
            rule: (math.nan if lam is None else test[_key(lam)]) for rule, lam in chosen.items()
        },
        "best_lam": float(best),
        "best_rmse_deg": test[best],
        "rmse_by_lam": test,
    }


@with_one_blas_thread
def run(
    seeds: Sequence[int] = (0, 1, 2, 3), calibrate_trials: Sequence[int] = (1,), real: bool = True
) -> dict[str, Any]:
    from sonojoint.simulation import simulated_session

    load_before = os.getloadavg()[0]
    studies = []
    sim_config = EstimatorConfig(tracker=TrackerConfig(max_corners=400))
    for n_cal in calibrate_trials:
        for seed in seeds:
            session = simulated_session(5, seed, 6, 256)
            name = f"simulated seed {seed}, calibrate {n_cal}"
            studies.append(study(name, session[:n_cal], session[n_cal:], sim_config))
    if real:
        try:
            for split in (*SPLITS, *MORE_SPLITS):
                recordings = load_split(split, None)
                n_cal = len(split.calibrate)
                studies.append(
                    study(split.name, recordings[:n_cal], recordings[n_cal:], EstimatorConfig())
                )
        except DataMissingError as err:
            studies.append({"case": "real clips", "error": str(err)})
    return {"studies": studies, "load_avg": (load_before, os.getloadavg()[0])}


def report(result: dict[str, Any]) -> None:
    print("Test RMSE (deg) of the lambda each rule picks from the calibration alone")
    header = f"{'case':<38} {'frames':>6} {'best on test':>15}" + "".join(
        f" {rule:>19}" for rule in RULES
    )
    print(header)
    sums: dict[str, dict[str, float]] = {}
    for s in result["studies"]:
        if "error" in s:
            print(f"{s['case']}: {s['error']}")
            continue
        cells = ""
        for rule in RULES:
            rmse, lam = s["test_rmse_deg"][rule], s["lam"][rule]
            cells += " " + (f"{rmse:>10.2f} ({lam:>6.3g})" if lam is not None else f"{'-':>19}")
        best = f"{s['best_rmse_deg']:.2f} ({s['best_lam']:.3g})"
        print(f"{s['case']:<38} {s['frames']:>6} {best:>15}{cells}")
        group = s["case"].split(",")[-1].strip() if s["case"].startswith("sim") else "real"
        totals = sums.setdefault(group, {})
        for rule in ("best on test", *RULES):
            value = s["best_rmse_deg"] if rule == "best on test" else s["test_rmse_deg"][rule]
            totals[rule] = totals.get(rule, 0.0) + value
    for group, totals in sums.items():
        print(f"sum, {group}: " + ", ".join(f"{r} {v:.2f}" for r, v in totals.items()))
    lo, hi = result["load_avg"]
    print(f"(a sum with '-' in it is nan; load average {lo:.2f} -> {hi:.2f})")


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m bench.bench_lambda",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3], help="(0 1 2 3)")
    parser.add_argument(
        "--calibrate-trials",
        type=int,
        nargs="+",
        choices=(1, 2, 3, 4),
        default=[1],
        help="simulated trials that calibrate, one case per value (1)",
    )
    parser.add_argument("--no-real", action="store_true", help="the simulator only")
    args = parser.parse_args(argv)
    report(run(args.seeds, args.calibrate_trials, not args.no_real))


if __name__ == "__main__":
    main()
