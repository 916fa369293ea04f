"""Training a user's model from recorded trials, with both protocols of the estimation core.

Two results, because they answer two questions:

- the paper's within-trial protocol (`protocols.within_trial`): per trial, drop the first 2 and
  the last cycle, train on 4/5, validate on 1/5 (the paper's table: RMSE and R^2 per trial,
  mean and sd). Comparable with the paper, but optimistic (interleaved frames of one clip);
- the stream protocol (`protocols.stream`): calibrate on the first `n_calibrate` trials, then
  estimate the later trials strictly causally, as the device will. Its calibration fit is the
  model that is saved, and its validation is what the thresholds judge.

With one trial there is nothing "later": the model is calibrated on the first 4/5 of the trial's
kept window (the within-trial split) and streamed over the last 1/5.

A model that fails a threshold is not thrown away silently: the report keeps it with the
reason in `refusal`, and `TrainingReport.accept()` raises `ModelRefused` with that reason.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from firmware_py.estimation.estimator import EstimatorConfig
from firmware_py.estimation.metrics import MetricInputError
from firmware_py.estimation.model_file import SavedModel
from firmware_py.estimation.protocols import (
    ClipResult,
    Progress,
    ProtocolResult,
    split_train_validation,
    stream,
    trim_cycles,
    within_trial,
)
from firmware_py.estimation.recording import Recording
from hal.errors import InputError, SonojointError
from hal.types import GreyImage

FloatArray = npt.NDArray[np.float64]


class ModelRefused(SonojointError):  # noqa: N818 (the name the calibration contract fixed)
    """The trained model failed a threshold: too few points, or a poor validation fit."""


@dataclass(frozen=True)
class TrainingThresholds:
    """What a model must reach on its validation (the stream protocol's later frames).

    Defaults, from what this project measured with lambda "auto" when it was still
    leave-one-frame-out (docs/models.md): on the simulator (3 trials x 6 cycles, 256 px, 400
    points, seeds 0 and 1, calibrate on 2) the validation gave 1.6 and 1.1 deg, R^2
    0.998-0.999, 352-357 points kept; on the real clips (../shared/data/baxter-mg) 1.7 deg
    (passive), 4.1 and 5.0 deg (isokinetic 30 and 500 deg/s), R^2 0.95-0.99, 513-882 points
    kept. The isometric clips, where the muscle works while the angle stays put, gave 0.28 deg
    but R^2 -21: a model that learnt nothing about the angle, which only R^2 catches.

    - `max_rmse_deg` 5: above every real split but the 500 deg/s stress case (5.02 deg: far
      faster than the guided 4 s sine); worse is sEMG territory (5-10 deg), not what an
      ultrasound calibration should give.
    - `min_r2` 0.8: every good fit above reached 0.95; below 0.8 a fifth of the angle's
      variance is unexplained, typically a calibration that never saw the range it is used on.
    - `min_points` 50: the ridge needs many coordinates to average LK noise out, and a lost
      point is then a small part of the model (the downdate copes); the runs above kept 350
      or more, while a probe lifted off mid-trial or a blank image leaves a few dozen.
    """

    min_points: int = 50
    max_rmse_deg: float = 5.0
    min_r2: float = 0.8

    def __post_init__(self) -> None:
        if self.min_points < 1 or not self.max_rmse_deg > 0 or not self.min_r2 <= 1:
            raise InputError(
                "thresholds need min_points >= 1, max_rmse_deg > 0 and min_r2 <= 1, got "
                f"{self.min_points}, {self.max_rmse_deg}, {self.min_r2}"
            )


@dataclass(frozen=True)
class TrialRow:
    """One row of the paper's table: a trial's within-trial validation."""

    name: str
    frames: int
    rmse_deg: float  # NaN when the protocol could not run on this trial (`error` says why)
    r2: float
    error: str | None = None


@dataclass
class TrainingReport:
    """Everything training found out, and the model it would save."""

    rows: list[TrialRow]  # within-trial protocol, one per trial (the paper's table)
    within_trial: ProtocolResult | None  # over the trials it could run on; None if none
    stream: ProtocolResult  # calibration row first, then the validation clips
    model: SavedModel
    n_calibrate: int  # trials that calibrated the model; 0: the single-trial split
    thresholds: TrainingThresholds
    refusal: str | None = None
    trained_on: list[str] = field(default_factory=list)

    @property
    def accepted(self) -> bool:
        return self.refusal is None

    @property
    def points_kept(self) -> int:
        return int(self.model.kept.sum())

    @property
    def validation_rmse_deg(self) -> float:
        """Pooled over every validation frame of the stream protocol."""
        return self.stream.rmse_deg

    @property
    def validation_r2(self) -> float:
        """Pooled like the RMSE; NaN when the measured angle does not vary (undefined)."""
        return _or_nan(lambda: self.stream.r2)

    def accept(self) -> SavedModel:
        """The model, or `ModelRefused` with the reason it failed its thresholds."""
        if self.refusal is not None:
            raise ModelRefused(f"model refused: {self.refusal}")
        return self.model

    def summary(self) -> dict[str, Any]:
        """Plain JSON: what `--json` writes and what the model's metadata keeps."""
        within = self.within_trial
        nan = math.nan
        return {
            "trained_on": list(self.trained_on),
            "n_calibrate": self.n_calibrate,
            "within_trial": {
                "trials": [dataclasses.asdict(row) for row in self.rows],
                "rmse_deg_mean": within.rmse_deg if within else nan,
                "rmse_deg_sd": within.rmse_sd_deg if within else nan,
                "r2_mean": _or_nan(lambda: within.r2) if within else nan,
                "r2_sd": _or_nan(lambda: within.r2_sd) if within else nan,
            },
            "stream": {
                "clips": [_clip_dict(c) for c in self.stream.clips],
                "rmse_deg": self.validation_rmse_deg,
                "r2": self.validation_r2,
            },
            "points_found": self.stream.points_found,
            "points_kept": self.points_kept,
            "lambda": self.model.ridge.lam,
            "lambda_choice": self.stream.extra.get("lambda_choice", "fixed"),
            "thresholds": dataclasses.asdict(self.thresholds),
            "refusal": self.refusal,
        }


def _clip_dict(clip: ClipResult) -> dict[str, Any]:
    return {
        "name": clip.name,
        "role": clip.role,
        "frames": clip.n_frames,
        "rmse_deg": clip.rmse_deg,
        "r2": _clip_r2(clip),
    }


def _clip_r2(clip: ClipResult) -> float:
    return _or_nan(lambda: clip.r2)


def _or_nan(metric: Callable[[], float]) -> float:
    """A metric, or NaN where it is undefined (the R^2 of an angle that does not vary)."""
    try:
        return metric()
    except MetricInputError:
        return math.nan


# --- recordings as the protocols need them ----------------------------------------------------


@dataclass(frozen=True)
class _Part:
    """Frames `start:stop` of a recording, on its clock shifted by `offset_s`."""

    base: Recording
    start: int
    stop: int
    offset_s: float
    suffix: str = ""

    @property
    def name(self) -> str:
        return self.base.name + self.suffix

    @property
    def t_s(self) -> FloatArray:
        return self.base.t_s[self.start : self.stop] + self.offset_s

    @property
    def angle_deg(self) -> FloatArray:
        return self.base.angle_deg[self.start : self.stop]

    @property
    def n_frames(self) -> int:
        return self.stop - self.start

    def frames(self) -> Iterator[GreyImage]:
        return itertools.islice(self.base.frames(), self.start, self.stop)


# Between two trials recorded each on its own clock (times from 0), the stream protocol needs
# a pause it can see: longer than the tracker's gap (0.1 s), so that it re-acquires its points
# from the keyframes after the rest, as the device does after any pause.
_REST_GAP_S = 1.0


def on_one_clock(recordings: Sequence[Recording]) -> list[Recording]:
    """The recordings as one stream: each later one shifted to start after the previous ends.

    Session trials have times from their own start; simulated and imported clips may already
    share a clock, and are then left alone.
    """
    out: list[Recording] = []
    end: float | None = None
    for recording in recordings:
        if recording.n_frames == 0:
            raise InputError(f"{recording.name}: no frames")
        t = recording.t_s
        offset = 0.0
        if end is not None and float(t[0]) <= end:
            offset = end + _REST_GAP_S - float(t[0])
        out.append(_Part(recording, 0, recording.n_frames, offset) if offset else recording)
        end = float(t[-1]) + offset
    return out


def _period_of(recordings: Sequence[Recording], period_s: float | None) -> float | None:
    """The movement period for cycle trimming: given, or the trials' own `period_s`."""
    if period_s is not None:
        return period_s
    periods = {getattr(r, "period_s", None) for r in recordings}
    if len(periods) > 1:
        raise InputError(f"the trials have different movement periods: {sorted(map(str, periods))}")
    found = periods.pop() if periods else None
    return float(found) if found is not None else None


# --- training ---------------------------------------------------------------------------------


def train(
    recordings: Sequence[Recording],
    *,
    n_calibrate: int | None = None,
    lam: float | Literal["auto"] = "auto",
    thresholds: TrainingThresholds = TrainingThresholds(),  # frozen: a safe default
    config: EstimatorConfig | None = None,
    period_s: float | None = None,
    progress: Progress | None = None,
) -> TrainingReport:
    """Train on `recordings` (in recording order) with both protocols; judge the model.

    `n_calibrate`: trials that calibrate the saved model (default all but the last when there
    are two or more); the rest validate it causally. `config` shapes tracking and filtering
    (its `lam` is replaced by `lam`); `period_s` (default: the trials' own) trims cycles in the
    within-trial protocol and is the block and the gap of "auto"'s cross-validation.
    `progress` is called with frame counts, as the protocols do; the frames are tracked twice
    (once per protocol).
    """
    if not recordings:
        raise InputError("no trials to train on")
    if len(recordings) == 1 and n_calibrate is not None:
        raise InputError("with one trial the model uses the within-trial split: no --calibrate")
    if len(recordings) == 1:
        n_used = 0
    else:
        n_used = len(recordings) - 1 if n_calibrate is None else n_calibrate
    if len(recordings) > 1 and not 0 < n_used < len(recordings):
        raise InputError(
            f"calibrate on {n_used} trials: need 1 <= N < the number of trials ({len(recordings)})"
        )
    config = dataclasses.replace(config or EstimatorConfig(), lam=lam)
    period = _period_of(recordings, period_s)
    if period is not None:  # "auto" holds out whole movement periods (lambda_choice.py)
        config = dataclasses.replace(config, cv_block_s=period, cv_gap_s=period)
    if n_used == 0:
        parts = _single_trial_split(recordings[0], period)
        online, estimator = stream(parts, 1, config, progress)
        trained_on = [parts[0].name]
    else:
        online, estimator = stream(on_one_clock(recordings), n_used, config, progress)
        trained_on = [r.name for r in recordings[:n_used]]
    # The paper's table at the model's lambda: one cross-validation (the model's) instead of
    # one per trial, and the rows say how the lambda the device will run does on each trial.
    at_model_lambda = dataclasses.replace(config, lam=estimator.model.lam)
    paper, rows = _within_trial_rows(recordings, at_model_lambda, period, progress)

    report = TrainingReport(
        rows,
        paper,
        online,
        SavedModel.from_estimator(estimator, {}),
        n_used,
        thresholds,
        trained_on=trained_on,
    )
    report.refusal = judge(report)
    # Strict JSON in the model file: an undefined R^2 (NaN) is stored as null.
    summary = json.loads(json.dumps(report.summary()), parse_constant=lambda _: None)
    report.model.metadata["training"] = summary
    return report


def _within_trial_rows(
    recordings: Sequence[Recording],
    config: EstimatorConfig,
    period_s: float | None,
    progress: Progress | None,
) -> tuple[ProtocolResult | None, list[TrialRow]]:
    """The paper's protocol trial by trial, so that one unusable trial (no movement, points
    lost) becomes a row that says why, not an error that hides the other trials' results."""
    results: list[ProtocolResult] = []
    rows: list[TrialRow] = []
    seconds = 0.0
    for recording in recordings:
        try:
            result = within_trial([recording], config, period_s, progress=progress)
        except InputError as err:
            rows.append(TrialRow(recording.name, recording.n_frames, math.nan, math.nan, str(err)))
            continue
        results.append(result)
        seconds += recording.n_frames / result.frames_per_s
        clip = result.clips[0]
        rows.append(TrialRow(clip.name, clip.n_frames, clip.rmse_deg, _clip_r2(clip)))
    if not results:
        return None, rows
    merged = ProtocolResult(
        "within-trial",
        [r.clips[0] for r in results],
        round(float(np.mean([r.points_found for r in results]))),
        round(float(np.mean([r.points_kept for r in results]))),
        float(np.median([r.lam for r in results])),
        sum(r.clips[0].n_frames for r in results) / seconds,
        results[0].filter,
        features=results[0].features,
    )
    return merged, rows


def _single_trial_split(recording: Recording, period_s: float | None) -> list[Recording]:
    """The within-trial split of one trial as two consecutive recordings (4/5, then 1/5)."""
    kept = np.flatnonzero(trim_cycles(recording.t_s, period_s))
    first, last = int(kept[0]), int(kept[-1]) + 1
    head, _ = split_train_validation(last - first)
    cut = first + head.stop
    return [
        _Part(recording, first, cut, 0.0, " (first 4/5)"),
        _Part(recording, cut, last, 0.0, " (last 1/5)"),
    ]


def judge(report: TrainingReport) -> str | None:
    """Every threshold the model fails, as one sentence a user can act on; None if it passes."""
    t = report.thresholds
    reasons = [f"{row.name}: {row.error}" for row in report.rows if row.error]
    if report.points_kept < t.min_points:
        reasons.append(
            f"only {report.points_kept} points were tracked through the calibration (need "
            f"{t.min_points}): check the probe's contact and the image"
        )
    rmse = report.validation_rmse_deg
    if not rmse <= t.max_rmse_deg:
        reasons.append(
            f"validation RMSE {rmse:.2f} deg is above the {t.max_rmse_deg:g} deg threshold"
        )
    r2 = report.validation_r2
    if np.isnan(r2):
        reasons.append("validation R^2 is undefined: the measured angle does not vary")
    elif r2 < t.min_r2:
        reasons.append(f"validation R^2 {r2:.3f} is below the {t.min_r2:g} threshold")
    if not reasons:
        return None
    return "; ".join(reasons) + " (record the trials again, or recalibrate)"
