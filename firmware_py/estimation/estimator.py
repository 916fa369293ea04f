"""One estimation core for offline evaluation and the online device.

`Calibrator` tracks calibration frames and fits the model; `Estimator` turns each later frame
into an angle, strictly causally (no look-ahead), exactly as the device does. The stream
protocol is nothing but these two run over recordings.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from hal.errors import InputError
from hal.types import GreyImage

from .field import DisplacementField, FieldConfig
from .filters import CausalFilter, FilterConfig
from .lambda_choice import choose_lambda
from .quality import Quality, QualityReference
from .recording import Recording
from .ridge import DEFAULT_LAMBDA as RIDGE_DEFAULT_LAMBDA
from .ridge import RidgeModel
from .tracking import BoolArray, Keyframes, PointTracker, TrackerConfig

FloatArray = npt.NDArray[np.float64]
FeatureKind = Literal["points", "field"]
# The paper's lambda, on features z-scored each by its own standard deviation (the ridge
# module's default).
PAPER_LAMBDA = RIDGE_DEFAULT_LAMBDA
# The default lambda, on one common scale (`EstimatorConfig.common_scale`). Of 10, 30, 100 and
# 300, 10 and 30 miss the simulator's full-size stream, 100 misses it on two seeds of five;
# 300 holds it on all five (worst trial 2.93), at 0.65 deg more than 100 summed over twelve
# real splits (docs/drift.md, "One common scale by default").
COMMON_SCALE_LAMBDA = 300.0


def point_features(
    points: npt.NDArray[np.float32], kept: BoolArray, relative: bool = False
) -> FloatArray:
    """The feature vector of the paper: x and y of every kept point, as float64.

    `relative` subtracts the points' mean position in each frame, so that the features ignore
    a translation of the whole image (the probe slipping over the skin). This is the form for
    frames in which every kept point is healthy (calibration); `relative_points` is the one
    that stays right when some are lost.
    """
    chosen = points[kept].astype(np.float64)
    if relative:
        chosen -= chosen.mean(axis=0)
    return chosen.ravel()


def relative_points(points: FloatArray, healthy: BoolArray, reference: FloatArray) -> FloatArray:
    """Kept points minus their common translation, estimated from the healthy ones only.

    The common translation is the mean displacement of the healthy points from their
    `reference` positions (their mean over the calibration). With every point healthy the
    result is exactly `points - points.mean(axis=0)`, the calibration's features; with some
    lost it stays that, up to how unevenly the points move, instead of being pulled by the lost
    points' frozen positions (a plain mean over all kept points would be).
    """
    if not healthy.any():
        shift: FloatArray = points.mean(axis=0)
    else:
        shift = (points[healthy] - reference[healthy]).mean(axis=0) + reference.mean(axis=0)
    return np.asarray(points - shift, dtype=np.float64)


class SlipCompensator:
    """Takes the slow common-mode translation of all points out of the features.

    A probe slipping over the skin moves every point the same way, slowly (minutes), and a
    regression on absolute coordinates reads that as angle. The movement itself is fast (a few
    seconds a cycle) and, over many cycles, averages to the calibration's centre. So the mean
    point position is low-passed with a time constant of `time_constant_frames` frames (frames,
    not seconds, so that a pause between recordings does not jerk it), and its departure from the
    calibration centre is subtracted from every point.
    """

    def __init__(self, calibration_centre: FloatArray, time_constant_frames: float) -> None:
        self.centre = np.asarray(calibration_centre, dtype=np.float64).copy()
        self.baseline = self.centre.copy()
        self.alpha = 1.0 / max(time_constant_frames, 1.0)

    def correct(self, kept_points: FloatArray) -> FloatArray:
        self.baseline += self.alpha * (kept_points.mean(axis=0) - self.baseline)
        return kept_points - (self.baseline - self.centre)


@dataclass(frozen=True)
class EstimatorConfig:
    """Everything that shapes an estimate, apart from the data."""

    tracker: TrackerConfig = dataclasses.field(default_factory=TrackerConfig)
    # Online: no filter by default, because any causal low-pass delays the angle (filters.py).
    filter: FilterConfig = dataclasses.field(default_factory=FilterConfig)
    # Ridge lambda, "auto" (cross-validation), or None: the scale's own (`ridge_lambda`), so
    # that `common_scale=False`, given or `dataclasses.replace`d in, brings the paper's 10.
    lam: float | Literal["auto"] | None = None
    # "auto" holds out blocks of this many seconds, and this many more on each side of them
    # (h-block cross-validation, lambda_choice.py): the guided movement's period, so that no
    # held-out frame is predicted from its own cycle.
    cv_block_s: float = 4.0
    cv_gap_s: float = 4.0
    min_kept_points: int = 20
    # Subtract the points' common translation (estimated from the healthy points, see
    # `relative_points`): a whole-view shift (the probe slipping over the skin) and the common
    # part of tracking drift are then not read as angle, but neither is a common motion that
    # carries the angle. On by default, with the field cleaning below (docs/drift.md, "Robust
    # displacement field"): together they beat absolute coordinates on four of the five real
    # splits and on the simulator's streams, except its full-size one.
    relative_features: bool = True
    # Slip compensation (SlipCompensator): time constant in seconds, 0 = off.
    slip_time_constant_s: float = 0.0
    # "points": every kept point's x and y (the paper's); "field": the node displacements of a
    # smooth field fitted robustly to the points each frame (field.py, docs/drift.md).
    features: FeatureKind = "points"
    # The robust displacement field (field.py). With point features it cleans them: a point's
    # departure from the field is clipped at the Huber limit, so points sliding off their
    # tissue stop pulling the angle. None: no cleaning (field features then use the defaults).
    field: FieldConfig | None = dataclasses.field(default_factory=FieldConfig)
    # Scale every feature by one standard deviation pooled over all of them (the root mean
    # square of their standard deviations), instead of each by its own as the paper does, so
    # that lambda penalises the weights in pixels alike. Tracking error is about the same size
    # on every point, and a point that barely moves during calibration otherwise gets a large
    # weight that turns its drift into degrees (docs/drift.md). With it the simulator's long
    # sessions hold; on the real clips it is level with the per-feature scale (twelve splits).
    # False, with `PAPER_LAMBDA`, is the paper's scaling.
    common_scale: bool = True

    @classmethod
    def for_session(
        cls,
        max_corners: int,
        lam: float | Literal["auto"] | None = None,
        default_lam: float | Literal["auto"] | None = None,
        **fields: Any,
    ) -> EstimatorConfig:
        """The defaults with at most `max_corners` points and `fields` replacing any setting
        (what the commands and the wizard run). Lambda: `lam` when given, else `default_lam`
        (training's "auto"), else the scale's own: `COMMON_SCALE_LAMBDA` on the common scale,
        `PAPER_LAMBDA` on the paper's per-feature one."""
        if lam is None:
            lam = default_lam  # None still: the scale's own (`ridge_lambda`)
        return cls(tracker=TrackerConfig(max_corners=max_corners), lam=lam, **fields)

    @property
    def ridge_lambda(self) -> float | Literal["auto"]:
        """The lambda the fit uses: `lam`, or the scale's own when it is None
        (`COMMON_SCALE_LAMBDA` on the common scale, `PAPER_LAMBDA` on the per-feature one)."""
        return self.default_lambda if self.lam is None else self.lam

    @property
    def default_lambda(self) -> float:
        """The scale's own lambda: what `lam=None` fits, and "auto" where it cannot choose."""
        return COMMON_SCALE_LAMBDA if self.common_scale else PAPER_LAMBDA

    def describe_features(self) -> str:
        """One line for reports, e.g. "relative points, cleaned (8x8 field), common scale"
        (then whether the tracker has `TrackerConfig.long_session` settings)."""
        frame = "relative" if self.relative_features else "absolute"
        settings = self.field or FieldConfig()
        grid = f"{settings.grid_x}x{settings.grid_y}"
        if self.features == "field":
            text = f"field features ({frame}, {grid} nodes)"
        else:
            text = f"{frame} points" + (f", cleaned ({grid} field)" if self.field else "")
        text += ", common scale" if self.common_scale else ", per-feature scale"
        long_session = TrackerConfig.long_session(max_corners=self.tracker.max_corners)
        return text + ("; long-session tracker" if self.tracker == long_session else "")

    def field_map(self, reference: FloatArray) -> DisplacementField | None:
        """The field this configuration fits, around calibration mean positions `reference`."""
        if self.features == "points" and self.field is None:
            return None
        return DisplacementField(reference, self.field or FieldConfig(), self.relative_features)


def calibration_features(
    kept_points: FloatArray, config: EstimatorConfig
) -> tuple[FloatArray, DisplacementField | None]:
    """(frames, kept, 2) coordinates, every point healthy, to (frames, features).

    Also returns the configuration's field (its reference is the points' mean position over
    these frames), so that later frames are mapped exactly the same way.
    """
    field = config.field_map(kept_points.mean(axis=0))
    healthy = np.ones(kept_points.shape[1], dtype=bool)
    if field is not None and config.features == "field":
        return np.stack([field.features(p, healthy) for p in kept_points]), field
    if field is not None:
        kept_points = np.stack([field.cleaned(p, healthy) for p in kept_points])
    if config.relative_features:
        kept_points = kept_points - kept_points.mean(axis=1, keepdims=True)
    return kept_points.reshape(len(kept_points), -1), field


@dataclass
class Calibrator:
    """Tracks the calibration frames, remembering each frame's point coordinates and angle."""

    config: EstimatorConfig
    tracker: PointTracker | None = None
    points: list[npt.NDArray[np.float32]] = dataclasses.field(default_factory=list)
    angles: list[float] = dataclasses.field(default_factory=list)
    lk_residuals: list[float] = dataclasses.field(default_factory=list)  # each frame's (quality.py)
    _always_healthy: BoolArray | None = None
    _calibration_keyframes: Keyframes | None = None  # the store as the first fit found it

    def add(self, frame: GreyImage, t_s: float, angle_deg: float) -> int:
        """Track one calibration frame; returns the healthy-point count."""
        self._calibration_keyframes = None
        if self.tracker is None:
            self.tracker = PointTracker(frame, self.config.tracker, t_s)
            self._always_healthy = self.tracker.healthy.copy()
        else:
            self.tracker.update(frame, t_s)
        assert self._always_healthy is not None
        self._always_healthy &= self.tracker.healthy
        self.points.append(self.tracker.points.copy())
        self.angles.append(angle_deg)
        self.lk_residuals.append(self.tracker.lk_residual)
        return self.tracker.n_healthy

    def add_recording(
        self, recording: Recording, progress: Callable[[int], None] | None = None
    ) -> None:
        """Track every frame of `recording` (`progress(1)` after each, if given)."""
        for frame, t, angle in zip(
            recording.frames(), recording.t_s, recording.angle_deg, strict=True
        ):
            self.add(frame, float(t), float(angle))
            if progress:
                progress(1)

    @property
    def n_frames(self) -> int:
        return len(self.angles)

    def fit(
        self,
        fs_hz: float,
        config: EstimatorConfig | None = None,
        progress: Callable[[int], None] | None = None,
    ) -> Estimator:
        """Fit on the points that stayed healthy through every calibration frame.

        `config` (default: the calibrator's) may differ in everything but the tracker, which
        has already run: several models from one calibration, e.g. to compare feature choices
        on one tracked stream (bench/bench_drift.py), all sharing this calibrator's tracker.
        `progress` (the protocols' frame counter) is called with 0 while lambda="auto" works
        through its cross-validation, so that a caller can cancel it by raising.
        """
        if self.tracker is None or self._always_healthy is None:
            raise InputError("no calibration frames")
        config = config or self.config
        kept = self._always_healthy
        if int(kept.sum()) < config.min_kept_points:
            raise InputError(
                f"only {int(kept.sum())} of {self.tracker.n_points} points were tracked through "
                f"the whole calibration (need {config.min_kept_points})"
            )
        relative = config.relative_features
        kept_points = np.stack([p[kept] for p in self.points]).astype(np.float64)
        features, field = calibration_features(kept_points, config)
        angles = np.asarray(self.angles)
        # keep_downdate: lost points are later removed from the model exactly (Estimator).
        # Field features need none: a lost point just stops weighing in the field's fit.
        field_features = config.features == "field"
        choice = choose_lambda(
            features,
            angles,
            config.ridge_lambda,
            config.default_lambda,
            fs_hz,
            block_s=config.cv_block_s,
            gap_s=config.cv_gap_s,
            keep_downdate=not field_features,
            common_scale=config.common_scale,
            tick=None if progress is None else lambda: progress(0),
        )
        model = choice.model
        self.tracker.learning = False
        # The kept points' mean positions over the calibration: the reference of relative and
        # field features, and (averaged over the points) the centre slip compensation holds to.
        mean_kept = kept_points.mean(axis=0)
        reference = mean_kept if relative or field is not None else None
        slip = None
        if config.slip_time_constant_s > 0:
            slip = SlipCompensator(mean_kept.mean(axis=0), config.slip_time_constant_s * fs_hz)
        estimator = Estimator(
            self.tracker,
            model,
            kept,
            config.filter,
            fs_hz,
            relative,
            slip,
            reference,
            field,
            config.features,
            QualityReference.from_calibration(np.asarray(self.lk_residuals), features),
        )
        if self._calibration_keyframes is None:  # one copy for every model of this calibration
            self._calibration_keyframes = self.tracker.keyframes.copy()
        estimator.calibration_keyframes = self._calibration_keyframes
        estimator.lambda_choice = choice.how
        return estimator


@dataclass(frozen=True)
class Estimate:
    angle_deg: float
    n_healthy: int
    reacquired: bool
    quality: Quality | None = None  # None: the model has no quality reference (older files)


class Estimator:
    """Frame in, angle out: track, features, predict, then the (optional) causal filter."""

    def __init__(
        self,
        tracker: PointTracker,
        model: RidgeModel,
        kept: BoolArray,
        filter_config: FilterConfig,
        fs_hz: float,
        relative_features: bool = False,
        slip: SlipCompensator | None = None,
        relative_reference: FloatArray | None = None,
        field: DisplacementField | None = None,
        feature_kind: FeatureKind = "points",
        quality_reference: QualityReference | None = None,
    ) -> None:
        """`relative_reference`: (kept, 2) calibration mean positions of the kept points, so
        that relative features take the common translation from the healthy points only; None
        (model files written before it existed) subtracts the mean of all kept points.
        `field`: the robust displacement field: the features if `feature_kind` is "field",
        else the point cleaning (None: none). `quality_reference`: what calibration looked like,
        to judge each estimate's quality against (quality.py; None: no quality reported)."""
        if filter_config.kind == "zerophase":
            raise ValueError("a zero-phase filter needs the future: it cannot run online")
        self.tracker = tracker
        self.model = model
        self.kept = kept
        self.filter_config = filter_config
        self._filter: CausalFilter | None = None
        self.fs_hz = fs_hz
        self.relative_features = relative_features
        self.relative_reference = relative_reference
        self.slip = slip
        self.field = field
        self.feature_kind: FeatureKind = feature_kind
        self.quality_reference = quality_reference
        # The model in use: `model` refit without the kept points that are currently lost, by
        # the exact ridge downdate (no calibration data needed), redone only when that set
        # changes. A lost point's frozen coordinate would otherwise bias every estimate.
        self._active = model
        self._active_lost = np.zeros(int(kept.sum()), dtype=bool)
        # The features the model in use reads, for the quality's range share: with point
        # features, the healthy points' x and y (lost ones keep frozen coordinates); with
        # field features, all of them (None).
        self._in_use: BoolArray | None = (
            np.ones(2 * int(kept.sum()), dtype=bool) if feature_kind == "points" else None
        )
        # The keyframes as calibration left them (Calibrator.fit sets it): the tracker re-takes
        # keyframes as it runs (expiry, refresh), but a saved model must hold the calibration's.
        self.calibration_keyframes: Keyframes | None = None
        # How the calibration chose lambda (lambda_choice.py); "fixed" for a model file's.
        self.lambda_choice = "fixed"

    def _model_without(self, lost: BoolArray) -> RidgeModel:
        if not lost.any():
            return self.model
        if self.model.downdate_basis is None:
            return self.model  # an old model file without the factor: keep the frozen points
        return self.model.without_features(np.repeat(~lost, 2))  # x and y of each point

    def step(self, frame: GreyImage, t_s: float | None = None) -> Estimate:
        """One frame as the device runs it: `observe`, then `settle`."""
        estimate = self.observe(frame, t_s)
        self.settle()
        return estimate

    def observe(self, frame: GreyImage, t_s: float | None = None) -> Estimate:
        """Track `frame` (frame-to-frame, health checks), then the angle from the points.

        The drift control of this frame (`settle`) comes after: the device sends the angle
        first, so that registration stays off the latency path (runtime/loop.py). The points
        registered on this frame are a quarter of them, corrected by a fraction of a pixel; the
        next frame tracks from the corrected positions.
        """
        track = self.tracker.track(frame, t_s)
        return self.estimate(track.reacquired)

    def settle(self) -> None:
        """The drift control of the frame `observe` last tracked (`PointTracker.register`)."""
        self.tracker.register()

    def estimate(self, reacquired: bool = False) -> Estimate:
        """The angle from the tracker's current points, without tracking a frame.

        `observe` is `tracker.track` then this; estimators that share one tracker (models
        fitted by one `Calibrator`) call it after one of them has observed a frame, and before
        that one settles it.
        """
        points = self.tracker.points
        if self.slip is not None:
            points = points.copy()
            points[self.kept] = self.slip.correct(points[self.kept].astype(np.float64))
        healthy = self.tracker.healthy[self.kept]
        n_healthy = int(np.count_nonzero(healthy))
        features = self.features(points[self.kept].astype(np.float64), healthy)
        lost = ~healthy
        if self.feature_kind == "points" and not np.array_equal(lost, self._active_lost):
            self._active = self._model_without(lost)
            self._active_lost = lost
            self._in_use = np.repeat(healthy, 2)
        quality = None
        if self.quality_reference is not None:
            quality = self.quality_reference.judge(
                n_healthy, len(healthy), self.tracker.lk_residual, features, self._in_use
            )
        # The bare dot product: `predict`'s input checks cost 6x more than the product itself.
        angle = float(features @ self._active.weights_raw + self._active.intercept_deg)
        if self.filter_config.kind == "causal":
            # Linear model: filtering every feature equals filtering the angle (one channel).
            if self._filter is None:
                self._filter = CausalFilter(self.filter_config.sos(self.fs_hz), (), angle)
            angle = self._filter.step(angle)
        return Estimate(angle, n_healthy, reacquired, quality)

    def features(self, kept_points: FloatArray, healthy: BoolArray) -> FloatArray:
        """The model's input from the kept points' positions and health (`estimate` uses it).

        Point features keep the lost points' frozen coordinates (the model in use, refit
        without them, ignores them); field features leave lost points out of the field's fit.
        """
        if self.field is not None and self.feature_kind == "field":
            return self.field.features(kept_points, healthy)
        if self.field is not None:
            kept_points = self.field.cleaned(kept_points, healthy)
        if self.relative_features and self.relative_reference is not None:
            return relative_points(kept_points, healthy, self.relative_reference).ravel()
        if self.relative_features:
            kept_points = kept_points - kept_points.mean(axis=0)
        return np.asarray(kept_points, dtype=np.float64).ravel()
