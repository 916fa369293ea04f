"""The two evaluation protocols.

- within-trial (the paper's): each trial on its own; drop the first 2 and the last movement
  cycle, the first 4/5 of what is left trains, the last 1/5 validates; zero-phase filtering as
  published. Optimistic: training and validation frames come from one continuous clip.
- stream (the device's): the recordings are one continuous stream in the order given, tracking
  carries over from one to the next, the first N calibrate, and every later frame is estimated
  strictly causally by the same `Estimator` the firmware runs, then compared with the measured
  angle itself.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from hal.errors import InputError

from ..cores import one_blas_thread, with_one_blas_thread
from .estimator import Calibrator, Estimator, EstimatorConfig, calibration_features
from .filters import FilterConfig, filter_offline
from .lambda_choice import choose_lambda
from .metrics import r2, rmse
from .recording import Recording
from .tracking import PointTracker

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Progress = Callable[[int], None]  # called with the number of frames just processed


@dataclass(frozen=True)
class ClipResult:
    """Measured and estimated angle over one recording (only the evaluated frames)."""

    name: str
    role: str  # "calibration", "test" or "validation"
    t_s: FloatArray
    measured_deg: FloatArray
    estimated_deg: FloatArray
    n_frames: int
    # Each estimated frame's quality (docs/can.md "Quality"; NaN where the model has no
    # reference); None where there is none to give (calibration, within-trial validation).
    quality: FloatArray | None = None

    @property
    def rmse_deg(self) -> float:
        return rmse(self.measured_deg, self.estimated_deg)

    @property
    def r2(self) -> float:
        return r2(self.measured_deg, self.estimated_deg)


@dataclass
class ProtocolResult:
    protocol: str
    clips: list[ClipResult]
    points_found: int
    points_kept: int
    lam: float
    frames_per_s: float
    filter: str
    extra: dict[str, float | int | str] = field(default_factory=dict)
    features: str = "absolute points"  # EstimatorConfig.describe_features()

    def evaluated(self) -> list[ClipResult]:
        return [c for c in self.clips if c.role != "calibration"]

    @property
    def rmse_deg(self) -> float:
        """Stream: pooled over all test frames. Within-trial: mean over trials."""
        if self.protocol == "within-trial":
            return float(np.mean([c.rmse_deg for c in self.evaluated()]))
        clips = self.evaluated()
        return rmse(
            np.concatenate([c.measured_deg for c in clips]),
            np.concatenate([c.estimated_deg for c in clips]),
        )

    @property
    def r2(self) -> float:
        if self.protocol == "within-trial":
            return float(np.mean([c.r2 for c in self.evaluated()]))
        clips = self.evaluated()
        return r2(
            np.concatenate([c.measured_deg for c in clips]),
            np.concatenate([c.estimated_deg for c in clips]),
        )

    @property
    def rmse_sd_deg(self) -> float:
        values = [c.rmse_deg for c in self.evaluated()]
        return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0

    @property
    def r2_sd(self) -> float:
        values = [c.r2 for c in self.evaluated()]
        return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def frame_rate_hz(t_s: FloatArray) -> float:
    """Mean frame rate over the steps that are not pauses between clips.

    A mean, not a median: some recorders round their timestamps (baxter-mg: to 10 ms at 61 Hz),
    which makes the median step wrong while the mean stays right.
    """
    steps = np.diff(t_s)
    steps = steps[steps > 0]
    if len(steps) == 0:
        raise InputError("need at least two frames with increasing times")
    steps = steps[steps < 3 * np.median(steps)]
    return float(1.0 / np.mean(steps))


# --- within-trial ---------------------------------------------------------------------------


def trim_cycles(
    t_s: FloatArray, period_s: float | None, drop_first: int = 2, drop_last: int = 1
) -> BoolArray:
    """Frames to keep after dropping whole movement cycles at the start and the end.

    Cycles are counted from the first frame's time. Without a known period nothing is dropped.
    """
    if period_s is None:
        return np.ones(len(t_s), dtype=bool)
    since = t_s - t_s[0]
    n_cycles = round((t_s[-1] - t_s[0]) / period_s)
    cycle = np.floor(since / period_s + 1e-9)
    keep = (cycle >= drop_first) & (cycle < n_cycles - drop_last)
    if not keep.any():
        raise InputError(
            f"a {t_s[-1] - t_s[0]:.1f} s trial has no frames left after dropping "
            f"{drop_first}+{drop_last} cycles of {period_s} s"
        )
    return keep  # type: ignore[no-any-return]


def split_train_validation(n: int, train_share: float = 0.8) -> tuple[slice, slice]:
    cut = round(n * train_share)
    if cut < 2 or n - cut < 1:
        raise InputError(f"{n} frames are too few to split {train_share:.0%} / rest")
    return slice(0, cut), slice(cut, n)


def track_recording(
    recording: Recording, config: EstimatorConfig, progress: Progress | None = None
) -> tuple[FloatArray, BoolArray, int]:
    """Every frame's coordinates of the points tracked through the whole recording."""
    tracker: PointTracker | None = None
    rows: list[npt.NDArray[np.float32]] = []
    always: BoolArray | None = None
    for frame, t in zip(recording.frames(), recording.t_s, strict=False):
        if tracker is None:
            tracker = PointTracker(frame, config.tracker, float(t))
            always = tracker.healthy.copy()
        else:
            tracker.update(frame, float(t))
        assert always is not None
        always &= tracker.healthy
        rows.append(tracker.points.copy())
        if progress:
            progress(1)
    if tracker is None or always is None:
        raise InputError(f"{recording.name}: no frames")
    return np.stack(rows).astype(np.float64), always, tracker.n_points


@with_one_blas_thread
def within_trial(
    recordings: Sequence[Recording],
    config: EstimatorConfig,
    period_s: float | None = None,
    filter_config: FilterConfig | None = None,
    progress: Progress | None = None,
) -> ProtocolResult:
    """The paper's protocol, trial by trial."""
    zerophase = filter_config or FilterConfig(kind="zerophase")
    start = time.perf_counter()
    results: list[ClipResult] = []
    found: list[int] = []
    kept_counts: list[int] = []
    lams: list[float] = []
    choices: list[str] = []
    tick = None if progress is None else lambda: progress(0)
    for recording in recordings:
        points, kept, n_found = track_recording(recording, config, progress)
        if int(kept.sum()) < config.min_kept_points:
            raise InputError(f"{recording.name}: only {int(kept.sum())} points tracked throughout")
        features, _ = calibration_features(points[:, kept, :], config)
        keep = trim_cycles(recording.t_s, period_s)
        fs = frame_rate_hz(recording.t_s)
        x = filter_offline(features[keep], zerophase, fs)
        y = filter_offline(recording.angle_deg[keep], zerophase, fs)
        train, validation = split_train_validation(int(keep.sum()))
        # "auto" as the calibration chooses (lambda_choice.py): h-block CV on the training
        # frames, or the scale's default where they are too short for its blocks.
        choice = choose_lambda(
            x[train],
            y[train],
            config.ridge_lambda,
            config.default_lambda,
            fs,
            block_s=config.cv_block_s,
            gap_s=config.cv_gap_s,
            keep_downdate=False,
            common_scale=config.common_scale,
            tick=tick,
        )
        model = choice.model
        if choice.how not in choices:
            choices.append(choice.how)
        measured = recording.angle_deg[keep][validation]
        results.append(
            ClipResult(
                recording.name,
                "validation",
                recording.t_s[keep][validation],
                measured,
                model.predict(x[validation]),
                recording.n_frames,
            )
        )
        found.append(n_found)
        kept_counts.append(int(kept.sum()))
        lams.append(model.lam)
    elapsed = time.perf_counter() - start
    n_frames = sum(r.n_frames for r in recordings)
    return ProtocolResult(
        "within-trial",
        results,
        int(np.mean(found)),
        int(np.mean(kept_counts)),
        float(np.median(lams)),
        n_frames / elapsed,
        zerophase.describe(),
        {"lambda_choice": "; ".join(choices)},
        features=config.describe_features(),
    )


# --- stream -----------------------------------------------------------------------------------


def stream(
    recordings: Sequence[Recording],
    n_calibrate: int,
    config: EstimatorConfig,
    progress: Progress | None = None,
) -> tuple[ProtocolResult, Estimator]:
    """Calibrate on the first `n_calibrate` recordings, then estimate the rest causally.

    The frames are tracked on one BLAS thread (firmware_py/cores.py). The fit between is one
    large job with the library's threads: "auto"'s h-block cross-validation of two trials at
    1000 points takes 10.6 s on two against 15.5 s on one (docs/ridge.md).
    """
    if not 0 < n_calibrate < len(recordings):
        raise InputError(
            f"--calibrate {n_calibrate}: need 1 <= N < the number of clips ({len(recordings)})"
        )
    start = time.perf_counter()
    calibrator = Calibrator(config)
    with one_blas_thread():
        for recording in recordings[:n_calibrate]:
            calibrator.add_recording(recording, progress)
    all_t = np.concatenate([r.t_s for r in recordings[:n_calibrate]])
    estimator = calibrator.fit(frame_rate_hz(all_t), progress=progress)
    assert calibrator.tracker is not None

    with one_blas_thread():
        results = [_calibration_fit(calibrator, recordings[:n_calibrate], estimator)]
        for recording in recordings[n_calibrate:]:
            results.append(_estimated(estimator, recording, progress))
    elapsed = time.perf_counter() - start
    n_frames = sum(r.n_frames for r in recordings)
    result = ProtocolResult(
        "stream",
        results,
        calibrator.tracker.n_points,
        int(estimator.kept.sum()),
        estimator.model.lam,
        n_frames / elapsed,
        config.filter.describe(),
        {
            "n_calibrate": n_calibrate,
            "keyframes": len(calibrator.tracker.keyframes),
            "lambda_choice": estimator.lambda_choice,
        },
        features=config.describe_features(),
    )
    return result, estimator


def _estimated(estimator: Estimator, recording: Recording, progress: Progress | None) -> ClipResult:
    """One test recording estimated causally, frame by frame, as the device would."""
    estimates = np.empty(recording.n_frames)
    quality = np.full(recording.n_frames, np.nan)
    for i, (frame, t) in enumerate(zip(recording.frames(), recording.t_s, strict=False)):
        estimate = estimator.step(frame, float(t))
        estimates[i] = estimate.angle_deg
        if estimate.quality is not None:
            quality[i] = estimate.quality.overall
        if progress:
            progress(1)
    return ClipResult(
        recording.name,
        "test",
        recording.t_s,
        recording.angle_deg,
        estimates,
        recording.n_frames,
        quality,
    )


def _calibration_fit(
    calibrator: Calibrator, recordings: Sequence[Recording], estimator: Estimator
) -> ClipResult:
    """The calibration clips as one result: the model's fit on its own training frames."""
    kept = estimator.kept
    healthy = np.ones(int(kept.sum()), dtype=bool)
    features = np.stack(
        [estimator.features(p[kept].astype(np.float64), healthy) for p in calibrator.points]
    )
    return ClipResult(
        "+".join(r.name for r in recordings),
        "calibration",
        np.concatenate([r.t_s for r in recordings]),
        np.asarray(calibrator.angles),
        estimator.model.predict(features),
        calibrator.n_frames,
    )
