"""The displacement field (field.py): exact on smooth motion, robust to drifted points and loss."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from firmware_py.estimation.estimator import Calibrator, Estimator, EstimatorConfig, FeatureKind
from firmware_py.estimation.field import DisplacementField, FieldConfig
from firmware_py.estimation.model_file import SavedModel, load_model, save_model
from firmware_py.estimation.tracking import TrackerConfig
from hal.video import open_clip

from .synthetic import moving_clip

CONFIG = EstimatorConfig(tracker=TrackerConfig(max_corners=200, min_points=20))

FloatArray = npt.NDArray[np.float64]


def _reference(n: int = 600, seed: int = 0) -> FloatArray:
    return np.random.default_rng(seed).uniform([10.0, 20.0], [500.0, 480.0], (n, 2))


def _smooth_motion(ref: FloatArray) -> FloatArray:
    """A muscle-like motion: a shift growing with depth, a slight stretch and a bulge."""
    x, y = ref[:, 0], ref[:, 1]
    dx = 3.0 + 4.0 * y / 480.0 + 1.5 * np.sin(x / 160.0)
    dy = 1.0 + 0.8 * np.cos(y / 120.0) - 0.002 * x
    return np.stack([dx, dy], axis=1)


def _fitted(field: DisplacementField, features: FloatArray) -> FloatArray:
    return field.at_points(features.reshape(-1, 2))


def test_a_bilinear_motion_is_recovered_exactly() -> None:
    ref = _reference()
    config = FieldConfig(grid_x=2, grid_y=2, smoothness=0.0, robust_iterations=0)
    field = DisplacementField(ref, config, relative=False)
    lo, hi = ref.min(axis=0), ref.max(axis=0)
    u = (ref - lo) / (hi - lo)
    # Bilinear in the box's coordinates: exactly what a 2x2 grid spans.
    motion = np.stack([1.0 + 2.0 * u[:, 0] - u[:, 1] + 3.0 * u[:, 0] * u[:, 1], -0.5 + u[:, 1]], 1)
    features = field.features(ref + motion, np.ones(len(ref), dtype=bool))
    np.testing.assert_allclose(_fitted(field, features), motion, atol=1e-6)


def test_a_smooth_motion_is_followed_to_a_tenth_of_a_pixel_in_the_median() -> None:
    ref = _reference()
    field = DisplacementField(ref, FieldConfig(), relative=False)
    motion = _smooth_motion(ref)
    features = field.features(ref + motion, np.ones(len(ref), dtype=bool))
    error = np.abs(_fitted(field, features) - motion)
    assert float(np.median(error)) < 0.1
    assert float(error.max()) < 1.0  # the worst, at the box's corners


def test_drifted_points_barely_move_the_robust_field() -> None:
    ref = _reference()
    rng = np.random.default_rng(1)
    motion = _smooth_motion(ref)
    healthy = np.ones(len(ref), dtype=bool)
    drifted = motion.copy()
    bad = rng.choice(len(ref), len(ref) // 10, replace=False)  # 10 % slid 6-10 px off
    angle = rng.uniform(0, 2 * np.pi, len(bad))
    drifted[bad] += rng.uniform(6, 10, (len(bad), 1)) * np.stack([np.cos(angle), np.sin(angle)], 1)
    clean = DisplacementField(ref, FieldConfig(), relative=False).features(ref + motion, healthy)

    def error(robust_iterations: int) -> float:
        field = DisplacementField(ref, FieldConfig(robust_iterations=robust_iterations), False)
        return float(np.abs(field.features(ref + drifted, healthy) - clean).max())

    assert error(2) < 0.5 * error(0)
    assert error(2) < 0.6  # px, against offsets of 6-10 px


def test_lost_points_are_left_out_not_read() -> None:
    ref = _reference()
    motion = _smooth_motion(ref)
    healthy = np.ones(len(ref), dtype=bool)
    healthy[::3] = False
    field = DisplacementField(ref, FieldConfig())
    garbage = ref + motion
    garbage[~healthy] += 500.0  # frozen far away: must not matter
    subset = DisplacementField(ref, FieldConfig())
    np.testing.assert_allclose(
        field.features(garbage, healthy), subset.features(ref + motion, healthy), atol=1e-9
    )


def test_relative_fields_ignore_a_common_translation() -> None:
    ref = _reference()
    motion = _smooth_motion(ref)
    healthy = np.ones(len(ref), dtype=bool)
    healthy[:50] = False
    field = DisplacementField(ref, FieldConfig(), relative=True)
    a = field.features(ref + motion, healthy)
    b = field.features(ref + motion + np.array([7.5, -3.25]), healthy)
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_cleaning_keeps_agreeing_points_and_pulls_drifted_ones_back() -> None:
    ref = _reference()
    rng = np.random.default_rng(2)
    motion = _smooth_motion(ref) + rng.normal(0.0, 0.2, ref.shape)  # tracking noise
    drifted = motion.copy()
    drifted[:30, 0] += 8.0
    healthy = np.ones(len(ref), dtype=bool)
    cleaned = DisplacementField(ref, FieldConfig()).cleaned(ref + drifted, healthy)
    moved = np.linalg.norm(cleaned - (ref + drifted), axis=1)
    assert float(np.median(moved[30:])) < 0.02  # agreeing points keep their position
    off = np.linalg.norm(cleaned[:30] - (ref + motion)[:30], axis=1)
    assert float(off.max()) < 1.5  # drifted points end within the limit of where they belong


def _direct_fit(
    field: DisplacementField, points: FloatArray, healthy: npt.NDArray[np.bool_]
) -> FloatArray:
    """The robust fit written out plainly: every normal matrix assembled from all points."""
    a = field.at_points(np.eye(field.n_nodes))  # (points, nodes) interpolation rows
    penalty = field._penalty
    d = points - field.reference
    d = d - d[healthy].mean(axis=0)
    weight = healthy.astype(float)
    nodes = np.linalg.solve(a.T @ (weight[:, None] * a) + penalty, a.T @ (weight[:, None] * d))
    for _ in range(field.config.robust_iterations):
        distance = np.linalg.norm(d - a @ nodes, axis=1)
        limit = field.config.huber_k * (1.4826 * np.median(distance[healthy]) + 1e-6)
        weight = healthy * np.minimum(1.0, limit / np.maximum(distance, 1e-12))
        lhs = a.T @ (weight[:, None] * a) + penalty
        nodes = np.linalg.solve(lhs, a.T @ (weight[:, None] * d))
    return nodes


@pytest.mark.parametrize("n", [301, 600])  # odd and even counts of healthy points
def test_the_reweighted_fit_equals_the_plain_computation(n: int) -> None:
    # The fit keeps the healthy points' normal matrix and subtracts the down-weighted points'
    # share at each reweighting; the result must be that of assembling it again.
    ref = _reference(n + 40)
    rng = np.random.default_rng(3)
    points = ref + _smooth_motion(ref) + rng.normal(0.0, 0.3, ref.shape)
    points[::9] += rng.normal(0.0, 6.0, (len(ref[::9]), 2))  # some far from the field
    healthy = np.ones(len(ref), dtype=bool)
    healthy[:40] = False
    field = DisplacementField(ref, FieldConfig(robust_iterations=3))
    for _ in range(2):  # the second frame reuses the kept matrix
        np.testing.assert_allclose(
            field.fit(points, healthy).nodes, _direct_fit(field, points, healthy), atol=1e-9
        )


def test_every_point_lost_still_gives_finite_features() -> None:
    ref = _reference(100)
    field = DisplacementField(ref, FieldConfig())
    features = field.features(ref, np.zeros(len(ref), dtype=bool))
    assert features.shape == (field.n_features,)
    assert np.isfinite(features).all()


# --- in the estimator ----------------------------------------------------------------------


def _calibrated(
    tmp_path: Path, config: EstimatorConfig, name: str
) -> tuple[Estimator, list[npt.NDArray[np.uint8]]]:
    clip = open_clip(moving_clip(tmp_path, name, n=90))
    frames = list(clip.frames())
    calibrator = Calibrator(config)
    for frame, t, angle in zip(frames, clip.t_s, clip.angle_deg, strict=True):
        calibrator.add(frame, float(t), float(angle))
    return calibrator.fit(63.0), frames


def _shift_after_drift(estimator: Estimator, frame: npt.NDArray[np.uint8]) -> float:
    """How far the angle moves when a tenth of the kept points slide 8 px off their tissue."""
    before = estimator.step(frame).angle_deg
    kept = np.flatnonzero(estimator.kept)
    estimator.tracker.points[kept[::10], 0] += 8.0
    return abs(estimator.estimate().angle_deg - before)


def test_cleaning_stops_drifted_points_from_pulling_the_angle(tmp_path: Path) -> None:
    plain = dataclasses.replace(CONFIG, relative_features=True, field=None)
    cleaned = dataclasses.replace(plain, field=FieldConfig())
    moved_plain = _shift_after_drift(*_first(_calibrated(tmp_path, plain, "plain")))
    moved_cleaned = _shift_after_drift(*_first(_calibrated(tmp_path, cleaned, "cleaned")))
    assert moved_plain > 1.0  # deg: the plain model reads the slid points
    assert moved_cleaned < 0.25 * moved_plain


def _first(
    pair: tuple[Estimator, list[npt.NDArray[np.uint8]]],
) -> tuple[Estimator, npt.NDArray[np.uint8]]:
    estimator, frames = pair
    return estimator, frames[10]


@pytest.mark.parametrize("features", ["points", "field"])
def test_field_models_survive_the_round_trip(tmp_path: Path, features: FeatureKind) -> None:
    config = dataclasses.replace(
        CONFIG, relative_features=True, features=features, field=FieldConfig(grid_x=5, grid_y=4)
    )
    estimator, frames = _calibrated(tmp_path, config, f"trip{features}")
    path = tmp_path / "m.npz"
    save_model(path, SavedModel.from_estimator(estimator, {}))
    restored = load_model(path).to_estimator()
    assert restored.feature_kind == features
    assert restored.field is not None and restored.field.config == FieldConfig(5, 4)
    estimator.step(frames[20])
    restored.tracker = estimator.tracker  # the same points in, the same angle out
    assert restored.estimate().angle_deg == pytest.approx(estimator.estimate().angle_deg, abs=1e-9)


def test_field_features_need_no_downdate_and_ignore_lost_points(tmp_path: Path) -> None:
    config = dataclasses.replace(CONFIG, relative_features=True, features="field")
    clip = open_clip(moving_clip(tmp_path, "lost", n=90))
    estimator, frames = _calibrated(tmp_path, config, "lost")
    assert estimator.model.downdate_basis is None
    estimator.step(frames[30])
    kept = np.flatnonzero(estimator.kept)
    estimator.tracker.healthy[kept[::7]] = False
    with_loss = estimator.estimate().angle_deg
    estimator.tracker.points[kept[::7]] += 40.0  # frozen somewhere wrong: never read
    assert estimator.estimate().angle_deg == pytest.approx(with_loss, abs=1e-9)
    assert abs(with_loss - clip.angle_deg[30]) < 3.0  # deg, on a +/-30 deg movement
