"""Ridge fit with lambda selection against a plain primal solve, on the same data, same run.

The issue's target is ``fit_ridge(X, y, "auto")`` (grid and cross-validation included) in at most
1.5x the time of the plainest primal solve: form X^T X + 10 I and solve it. Timed against the
same baseline in the same run: the default "auto" (every frame scores: one eigendecomposition),
GCV (one tridiagonal reduction), the opt-in subsample route (``select_frames=400``: the grid
scored on every k-th frame, then one Cholesky on all frames; unfaithful, see ``--selection``),
the fixed-lambda fit, and each with ``keep_downdate=True`` (what the calibration fits, so that
lost points can be dropped exactly), with the fixed-lambda downdate fit as it was before (an
eigendecomposition) beside its replacement (one Cholesky and one triangular inverse).

Times are medians of interleaved repeats, so load from other processes hits all sides alike; the
result is the ratio, never an absolute time. The baseline gets the same raw X and skips the
standardization and checks the real fit does, and it is the faster of ``np.linalg.solve`` and
``cho_factor/cho_solve``: the ratio is not flattered.

``--selection`` measures instead whether the subsample selection is faithful: on the stream
protocol of simulated trials (calibrate on trial 1, estimate the others causally) and of real
clips, the lambda each route chooses and the test RMSE of the model it gives, for each
criterion (``run_selection``, docs/ridge.md).

Run: ``python -m bench.bench_ridge [--selection [--quick]]``; another driver can call ``run()``
and collect its dict.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.linalg as sla

from firmware_py.estimation.ridge import Criterion, RidgeModel, fit_ridge
from firmware_py.estimation.ridge_cv import Spectrum, selection_stride

Arr = npt.NDArray[np.float64]
SHAPES = ((3000, 2000), (400, 2000))
KINDS = ("random", "realistic")
TARGET_RATIO = 1.5
SELECT_FRAMES = 400  # the opt-in subsample route: 400-799 frames select lambda


def random_data(n: int, p: int, rng: np.random.Generator) -> tuple[Arr, Arr]:
    """Independent Gaussian features (full rank, flat spectrum): the hard case for deflation."""
    X = rng.standard_normal((n, p))
    return X, X[:, :20] @ rng.standard_normal(20) + rng.standard_normal(n)


def realistic_data(n: int, p: int, rng: np.random.Generator) -> tuple[Arr, Arr]:
    """Tracked-point coordinates: a few smooth latent signals mixed into p columns, small noise.

    The paper's target (a 4 s sine with cycle amplitudes from 20/40/60 deg) at 63 Hz drives two
    muscle-motion latents; slow probe drift and a breathing-like sway add two more. Each point
    coordinate is a pixel offset plus a mix of those (a few px) plus 0.05 px tracking noise, so
    the effective rank is about 4 while the numerical rank is full.
    """
    t_s = np.arange(n) / 63.0
    cycle = (t_s // 4.0).astype(int)
    amp = rng.choice([20.0, 40.0, 60.0], size=int(cycle[-1]) + 1)[cycle]
    angle = amp * np.sin(2 * np.pi * t_s / 4.0)
    latents = np.stack(
        [
            angle / 60.0,
            np.gradient(angle) * 63.0 / 100.0,
            np.cumsum(rng.standard_normal(n)) / np.sqrt(n),
            np.sin(2 * np.pi * 0.25 * t_s / 3.1 + 1.0),
        ],
        axis=1,
    )
    X = rng.uniform(30.0, 480.0, p) + latents @ (rng.standard_normal((4, p)) * 3.0)
    X += 0.05 * rng.standard_normal((n, p))
    return X, angle + 0.5 * rng.standard_normal(n)


def plain_cholesky(X: Arr, y: Arr) -> Arr:
    """The baseline: X^T X + 10 I by Cholesky, nothing else."""
    gram = X.T @ X
    gram.flat[:: gram.shape[0] + 1] += 10.0
    factor = sla.cho_factor(gram, lower=True, overwrite_a=True, check_finite=False)
    w: Arr = sla.cho_solve(factor, X.T @ y, check_finite=False)
    return w


def plain_solve(X: Arr, y: Arr) -> Arr:
    """The baseline with numpy's general solver (LU), as one would write it first."""
    gram = X.T @ X
    gram.flat[:: gram.shape[0] + 1] += 10.0
    return np.asarray(np.linalg.solve(gram, X.T @ y), dtype=np.float64)


def eigen_downdate(X: Arr, y: Arr, lam: float = 10.0) -> tuple[Arr, Arr]:
    """The fixed-lambda downdate fit as it was before: an eigendecomposition for the factor.

    Standardize as fit_ridge does, eigendecompose the smaller Gram matrix, weights and the
    complement basis from the spectrum. Timed against its replacement (one Cholesky and one
    triangular inverse, ``fit_ridge(X, y, 10.0, keep_downdate=True)``).
    """
    Z = X - X.mean(axis=0)
    Z /= np.sqrt(np.einsum("ij,ij->j", Z, Z) / len(Z))
    t = (y - y.mean()) / y.std()
    spec = Spectrum.of(Z, t, kernel=Z.shape[1] > Z.shape[0])
    return spec.weights(lam), spec.downdate_basis(lam)


def _contenders(X: Arr, y: Arr) -> dict[str, Callable[[], object]]:
    """What is timed, all on the same X and y."""
    sub = SELECT_FRAMES
    return {
        "plain_cholesky_s": lambda: plain_cholesky(X, y),
        "plain_solve_s": lambda: plain_solve(X, y),
        "fit_lam10_s": lambda: fit_ridge(X, y, 10.0),
        "fit_auto_s": lambda: fit_ridge(X, y, "auto"),
        "fit_auto_gcv_s": lambda: fit_ridge(X, y, "auto", criterion="gcv"),
        "fit_auto_subsample_s": lambda: fit_ridge(X, y, "auto", select_frames=sub),
        "fit_auto_subsample_block_s": lambda: fit_ridge(
            X, y, "auto", criterion="block", select_frames=sub
        ),
        "fit_lam10_downdate_s": lambda: fit_ridge(X, y, 10.0, keep_downdate=True),
        "eigen_lam10_downdate_s": lambda: eigen_downdate(X, y),
        "fit_auto_downdate_s": lambda: fit_ridge(X, y, "auto", keep_downdate=True),
        "fit_auto_subsample_downdate_s": lambda: fit_ridge(
            X, y, "auto", select_frames=sub, keep_downdate=True
        ),
    }


def _median_times(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Median wall time of each callable, run interleaved (a, b, c, a, b, c, ...)."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


# (column, key in the case dict, header): the ratios the table prints, the default auto first.
RATIOS = (
    ("ratio_auto", "fit_auto_s", "auto"),
    ("ratio_auto_gcv", "fit_auto_gcv_s", "gcv"),
    ("ratio_auto_subsample", "fit_auto_subsample_s", "sub"),
    ("ratio_auto_subsample_block", "fit_auto_subsample_block_s", "subblock"),
    ("ratio_lam10", "fit_lam10_s", "lam 10"),
    ("ratio_lam10_downdate", "fit_lam10_downdate_s", "10+dd"),
    ("ratio_eigen_lam10_downdate", "eigen_lam10_downdate_s", "10+dd old"),
    ("ratio_auto_downdate", "fit_auto_downdate_s", "auto+dd"),
    ("ratio_auto_subsample_downdate", "fit_auto_subsample_downdate_s", "sub+dd"),
)


def run(
    shapes: tuple[tuple[int, int], ...] = SHAPES,
    kinds: tuple[str, ...] = KINDS,
    repeats: int = 5,
    seed: int = 0,
) -> dict[str, Any]:
    """Time each (shape, kind); returns {"cases": {...}, "load_avg": ..., "target_ratio": 1.5}."""
    makers = {"random": random_data, "realistic": realistic_data}
    cases: dict[str, dict[str, Any]] = {}
    load_before = os.getloadavg()[0]
    for n, p in shapes:
        for kind in kinds:
            X, y = makers[kind](n, p, np.random.default_rng(seed))
            model = fit_ridge(X, y, "auto")  # warm-up, and the facts for the table
            sub = fit_ridge(X, y, "auto", select_frames=SELECT_FRAMES)
            t = _median_times(_contenders(X, y), repeats)
            baseline = min(t["plain_cholesky_s"], t["plain_solve_s"])
            ratios = {column: t[key] / baseline for column, key, _ in RATIOS}
            cases[f"{n}x{p}/{kind}"] = {
                **t,
                **ratios,
                "baseline_s": baseline,
                "solver": model.solver,
                "lam_auto": model.lam,
                "lam_auto_subsample": sub.lam,
                "stride": 1 if sub.cv is None else sub.cv.stride,
                "meets_target": ratios["ratio_auto"] <= TARGET_RATIO,
                "subsample_meets_target": ratios["ratio_auto_subsample"] <= TARGET_RATIO,
            }
    return {
        "cases": cases,
        "repeats": repeats,
        "target_ratio": TARGET_RATIO,
        "load_avg": (load_before, os.getloadavg()[0]),
        "cpus": os.cpu_count(),
        # BLAS threads change the ratios (LAPACK's sytrd suffers most from a busy machine).
        "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "default"),
    }


def report(result: dict[str, Any]) -> None:
    """The timing table: every route as a ratio to the baseline of the same case."""
    head = f"{'case':<20} {'solver':<7} {'base s':>6} " + " ".join(
        f"{label:>8}" for _, _, label in RATIOS
    )
    head += f" {'lam*':>6} {'k':>2} {'sub:lam*':>8}"
    print(
        "each route / plain primal solve; auto, gcv: all frames (the default); sub: "
        f"select_frames={SELECT_FRAMES} (every k-th frame); dd: keep_downdate=True"
    )
    print(head)
    print("-" * len(head))
    for name, c in result["cases"].items():
        print(
            f"{name:<20} {c['solver']:<7} {c['baseline_s']:>6.3f} "
            + " ".join(f"{c[column]:>7.2f}x" for column, _, _ in RATIOS)
            + f" {c['lam_auto']:>6.3g} {c['stride']:>2} {c['lam_auto_subsample']:>8.3g}"
        )
    lo, hi = result["load_avg"]
    print(
        f"median of {result['repeats']} interleaved repeats; target auto/base <= "
        f"{result['target_ratio']}; load average {lo:.2f} -> {hi:.2f} on {result['cpus']} CPUs; "
        f"OPENBLAS_NUM_THREADS={result['openblas_threads']}"
    )


# --- is the subsample selection faithful? ---------------------------------------------------

CRITERIA: tuple[Criterion, ...] = ("loo", "block", "gcv")


@dataclasses.dataclass
class _Calibration:
    """One calibration, tracked once: its features, and a way to estimate the test frames."""

    calibrator: Any  # Calibrator (imported lazily: the timing bench needs no tracker)
    kept: npt.NDArray[np.bool_]
    features: Arr
    angles: Arr
    fs_hz: float


def _calibrate(recordings: Sequence[Any], config: Any) -> _Calibration:
    """Track the calibration clips as the stream protocol does, keep their features."""
    from firmware_py.estimation.estimator import Calibrator, point_features
    from firmware_py.estimation.protocols import frame_rate_hz

    calibrator = Calibrator(config)
    for recording in recordings:
        calibrator.add_recording(recording)
    fs = frame_rate_hz(np.concatenate([r.t_s for r in recordings]))
    kept = calibrator.fit(fs).kept  # the points the stream protocol keeps (and the tracker set)
    features = np.stack([point_features(p, kept) for p in calibrator.points])
    return _Calibration(calibrator, kept, features, np.asarray(calibrator.angles), fs)


def _models(cal: _Calibration, stride: int) -> dict[str, RidgeModel]:
    """Per criterion: all frames, every stride-th frame, and the subsample's lambda unscaled.

    "unscaled" uses the subsample's best penalty as is on all frames (lam_s, not
    lam_s * n / n_s): the choice if frames were independent draws, where the optimal penalty of
    the summed data term does not grow with the number of frames. Shown to tell which of the
    two equivalences the data follow.
    """
    n = len(cal.angles)
    select = n // stride  # selection_stride(n, select) == stride for stride >= 2
    n_s = math.ceil(n / stride)
    out: dict[str, RidgeModel] = {}
    for criterion in CRITERIA:
        common: dict[str, Any] = {"criterion": criterion, "keep_downdate": True}
        out[f"{criterion}/all"] = fit_ridge(
            cal.features, cal.angles, "auto", select_frames=None, **common
        )
        sub = fit_ridge(cal.features, cal.angles, "auto", select_frames=select, **common)
        assert sub.cv is not None and sub.cv.stride == stride
        out[f"{criterion}/every {stride}"] = sub
        out[f"{criterion}/unscaled"] = fit_ridge(
            cal.features, cal.angles, sub.lam * n_s / n, keep_downdate=True
        )
    return out


def _test_rmse(
    cal: _Calibration, models: dict[str, RidgeModel], tests: Sequence[Any]
) -> dict[str, float]:
    """Each model's causal estimate of the test clips (pooled RMSE), all on one tracked stream."""
    from firmware_py.estimation.estimator import Estimator
    from firmware_py.estimation.metrics import rmse

    from .bench_drift import estimate_shared

    tracker = cal.calibrator.tracker
    config = cal.calibrator.config
    estimators = {
        name: Estimator(tracker, model, cal.kept, config.filter, cal.fs_hz)
        for name, model in models.items()
    }
    per_clip = [estimate_shared(estimators, r.frames(), r.t_s) for r in tests]
    truth = np.concatenate([r.angle_deg for r in tests])
    return {
        name: rmse(truth, np.concatenate([clip[name] for clip in per_clip])) for name in estimators
    }


def _study(name: str, cal: _Calibration, tests: Sequence[Any], stride: int) -> dict[str, Any]:
    models = _models(cal, stride)
    return {
        "case": name,
        "frames": len(cal.angles),
        "features": cal.features.shape[1],
        "stride": stride,
        "lam": {k: m.lam for k, m in models.items()},
        "test_rmse_deg": _test_rmse(cal, models, tests),
    }


def run_selection(
    quick: bool = False, seed: int = 0, real: bool = True, select_frames: int = SELECT_FRAMES
) -> dict[str, Any]:
    """The faithfulness study: simulated stream protocol, then real clips (if present).

    Simulated: 5 trials of 6 cycles at 256 px, 400 points, calibrate on trial 1 (1512
    frames: stride 3 at select_frames 400) and estimate trials 2-5 causally. Real: the
    calibrations are short (at most 394 frames), so select_frames 400 never subsamples them;
    they are run at stride 3 to see whether the equivalence holds on real tissue motion.
    """
    from firmware_py.estimation.estimator import EstimatorConfig
    from firmware_py.estimation.tracking import TrackerConfig
    from sonojoint.simulation import simulated_session

    from .bench_pipeline import PASSIVE, SPLITS, DataMissingError, load_split

    load_before = os.getloadavg()[0]
    studies = []
    session = simulated_session(3 if quick else 5, seed, 6, 256)
    config = EstimatorConfig(tracker=dataclasses.replace(TrackerConfig(), max_corners=400))
    cal = _calibrate(session[:1], config)
    studies.append(
        _study(
            f"simulated seed {seed}",
            cal,
            session[1:],
            selection_stride(len(cal.angles), select_frames),
        )
    )
    try:
        for split in ((PASSIVE,) if quick else SPLITS) if real else ():
            recordings = load_split(split, None)
            n_cal = len(split.calibrate)
            cal = _calibrate(recordings[:n_cal], EstimatorConfig())
            studies.append(_study(split.name, cal, recordings[n_cal:], 3))
    except DataMissingError as err:
        studies.append({"case": "real clips", "error": str(err)})
    return {"studies": studies, "load_avg": (load_before, os.getloadavg()[0])}


def report_selection(result: dict[str, Any]) -> None:
    for study in result["studies"]:
        if "error" in study:
            print(f"{study['case']}: {study['error']}")
            continue
        print(
            f"{study['case']}: {study['frames']} calibration frames x {study['features']} "
            f"features, subsample every {study['stride']}"
        )
        print(f"  {'criterion/route':<18} {'lambda':>9} {'test RMSE deg':>13}")
        for key, lam in study["lam"].items():
            print(f"  {key:<18} {lam:>9.4g} {study['test_rmse_deg'][key]:>13.3f}")
    lo, hi = result["load_avg"]
    print(f"load average {lo:.2f} -> {hi:.2f}")


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m bench.bench_ridge",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--selection",
        action="store_true",
        help="the faithfulness study (lambda and test RMSE per route) instead of the timing",
    )
    parser.add_argument(
        "--quick", action="store_true", help="with --selection: 3 simulated trials, passive only"
    )
    parser.add_argument("--seed", type=int, default=0, help="simulator seed for --selection")
    parser.add_argument(
        "--no-real", action="store_true", help="with --selection: the simulated case only"
    )
    parser.add_argument(
        "--select-frames",
        type=int,
        default=SELECT_FRAMES,
        help=f"with --selection: select_frames of the simulated case ({SELECT_FRAMES})",
    )
    parser.add_argument("--repeats", type=int, default=5, help="timing repeats (5)")
    args = parser.parse_args(argv)
    if args.selection:
        report_selection(run_selection(args.quick, args.seed, not args.no_real, args.select_frames))
    else:
        report(run(repeats=args.repeats))


if __name__ == "__main__":
    main()
