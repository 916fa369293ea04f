"""Model file: a round trip gives the same estimates; corrupt or newer files are refused."""

from __future__ import annotations

import json
import os
import stat
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_py.estimation.estimator import Estimator, EstimatorConfig
from firmware_py.estimation.model_file import (
    VERSION,
    ModelFileError,
    SavedModel,
    _digest,
    load_model,
    save_model,
)
from firmware_py.estimation.protocols import stream
from firmware_py.estimation.tracking import TrackerConfig
from hal.video import open_clip

from .synthetic import moving_clip


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Estimator, list[np.ndarray]]:
    folder = tmp_path_factory.mktemp("clips")
    clips = [open_clip(moving_clip(folder, f"m{i}", n=70, t0_s=i * 70 / 63)) for i in range(2)]
    config = EstimatorConfig(tracker=TrackerConfig(max_corners=150, min_points=20))
    _, estimator = stream(clips, 1, config)
    return estimator, list(clips[1].frames())


def test_round_trip_gives_identical_estimates(
    calibrated: tuple[Estimator, list[np.ndarray]], tmp_path: Path
) -> None:
    estimator, frames = calibrated
    path = tmp_path / "model.npz"
    save_model(path, SavedModel.from_estimator(estimator, {"participant": "p1"}))
    loaded = load_model(path)
    assert loaded.metadata == {"participant": "p1"}
    np.testing.assert_array_equal(loaded.kept, estimator.kept)
    features = np.random.default_rng(0).standard_normal((5, estimator.model.n_features))
    np.testing.assert_allclose(loaded.ridge.predict(features), estimator.model.predict(features))
    assert len(loaded.keyframes) == len(estimator.tracker.keyframes)
    # The restored estimator runs on live frames after re-acquiring its points.
    live = loaded.to_estimator()
    live.tracker.reacquire(frames[0])
    assert np.isfinite(live.step(frames[1]).angle_deg)
    assert not list(tmp_path.glob("*.tmp"))  # the temporary file was renamed away


def _saved(calibrated: tuple[Estimator, list[np.ndarray]], tmp_path: Path) -> Path:
    path = tmp_path / "model.npz"
    save_model(path, SavedModel.from_estimator(calibrated[0], {}))
    return path


def test_the_saved_keyframes_are_the_calibrations_not_those_retaken_later(
    calibrated: tuple[Estimator, list[np.ndarray]],
) -> None:
    """The tracker re-takes keyframes in place as it runs (expiry, refresh); a model saved
    after the test clips must still hold what calibration took."""
    estimator, frames = calibrated
    assert estimator.calibration_keyframes is not None
    before = [image.copy() for image in estimator.calibration_keyframes.images]
    store = estimator.tracker.keyframes
    original = store.images[0].copy(), store.points[0].copy(), store.taken_s[0]
    try:
        store.replace(0, frames[-1], store.points[0] + 5.0, 99.0)  # as an expiry would
        saved = SavedModel.from_estimator(estimator, {})
        np.testing.assert_array_equal(saved.keyframes.images[0], before[0])
        assert not np.array_equal(saved.keyframes.images[0], frames[-1])
        np.testing.assert_array_equal(saved.keyframes.points[0], original[1])
    finally:
        store.replace(0, *original)


def _rewrite(path: Path, edit: dict[str, np.ndarray]) -> None:
    with np.load(path, allow_pickle=False) as archive:
        arrays = {name: archive[name] for name in archive.files}
    arrays.update(edit)
    np.savez(path, **arrays)


def test_corrupted_array_is_refused(
    calibrated: tuple[Estimator, list[np.ndarray]], tmp_path: Path
) -> None:
    path = _saved(calibrated, tmp_path)
    with np.load(path) as archive:
        kept = archive["kept"].copy()
    kept[0] = not kept[0]
    _rewrite(path, {"kept": kept})
    with pytest.raises(ModelFileError, match="checksum"):
        load_model(path)


def test_truncated_file_is_refused(
    calibrated: tuple[Estimator, list[np.ndarray]], tmp_path: Path
) -> None:
    path = _saved(calibrated, tmp_path)
    path.write_bytes(path.read_bytes()[:500])
    with pytest.raises(ModelFileError, match="not a readable model file"):
        load_model(path)


def test_a_file_that_is_no_archive_is_refused_without_mention_of_pickles(tmp_path: Path) -> None:
    path = tmp_path / "notes.sjmodel"
    path.write_text("not a model\n")
    with pytest.raises(ModelFileError, match="not a readable model file") as error:
        load_model(path)
    assert "pickle" not in str(error.value)


def test_newer_version_is_refused(
    calibrated: tuple[Estimator, list[np.ndarray]], tmp_path: Path
) -> None:
    path = _saved(calibrated, tmp_path)
    with np.load(path) as archive:
        header = json.loads(archive["header"].tobytes())
    header["version"] = VERSION + 1
    _rewrite(path, {"header": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)})
    with pytest.raises(ModelFileError, match="newer"):
        load_model(path)
    header["version"] = str(VERSION)  # not "newer than this sonojoint reads (7)": not a number
    _rewrite(path, {"header": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)})
    with pytest.raises(ModelFileError, match=f"version '{VERSION}' is not a whole number"):
        load_model(path)


def test_not_a_model_and_missing_file(tmp_path: Path) -> None:
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(ModelFileError, match="not a sonojoint model"):
        load_model(other)
    with pytest.raises(ModelFileError, match="no such model file"):
        load_model(tmp_path / "absent.npz")


def test_file_holds_no_pickles(
    calibrated: tuple[Estimator, list[np.ndarray]], tmp_path: Path
) -> None:
    path = _saved(calibrated, tmp_path)
    with zipfile.ZipFile(path) as archive:
        assert all(name.endswith(".npy") for name in archive.namelist())
    with np.load(path, allow_pickle=False) as archive:
        assert all(archive[name].dtype != object for name in archive.files)


def test_slip_compensation_survives_the_round_trip(tmp_path: Path) -> None:
    clips = [open_clip(moving_clip(tmp_path, f"q{i}", n=70, t0_s=i * 70 / 63)) for i in range(2)]
    config = EstimatorConfig(
        tracker=TrackerConfig(max_corners=150, min_points=20), slip_time_constant_s=30.0
    )
    _, estimator = stream(clips, 1, config)
    assert estimator.slip is not None
    path = tmp_path / "slip.npz"
    save_model(path, SavedModel.from_estimator(estimator, {}))
    restored = load_model(path).to_estimator()
    assert restored.slip is not None
    np.testing.assert_allclose(restored.slip.centre, estimator.slip.centre)
    assert restored.slip.alpha == pytest.approx(1 / (30.0 * restored.fs_hz))


def test_saved_model_gets_the_umask_mode_not_mkstemps_0600(
    calibrated: tuple[Estimator, list[np.ndarray]], tmp_path: Path
) -> None:
    # The firmware's service user reads models the wizard's user wrote.
    previous = os.umask(0o027)
    try:
        path = _saved(calibrated, tmp_path)
    finally:
        os.umask(previous)
    assert stat.S_IMODE(path.stat().st_mode) == 0o640


def _as_older_version(
    path: Path,
    version: int,
    edit: Callable[[dict[str, Any]], None],
    drop_arrays: tuple[str, ...] = (),
) -> None:
    """Rewrite a saved model as an older version would have written it: `edit` removes from
    the header what that version did not have (and `drop_arrays` its arrays), and the
    checksum is made to match again."""
    with np.load(path) as archive:
        arrays = {name: archive[name] for name in archive.files if name not in drop_arrays}
    header = json.loads(arrays.pop("header").tobytes())
    del header["sha256"]
    header["version"] = version
    edit(header)
    header["sha256"] = _digest(arrays, header)
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(path, **arrays)


def test_the_quality_reference_round_trips_and_a_version_6_file_has_none(
    calibrated: tuple[Estimator, list[np.ndarray]], tmp_path: Path
) -> None:
    """Version 7 stores what calibration looked like (quality.py); a version 6 file lacks it,
    and its estimates carry no quality (the loop then sends the healthy share, as before)."""
    estimator, frames = calibrated
    reference = estimator.quality_reference
    assert reference is not None and reference.lk_residual > 0
    path = _saved(calibrated, tmp_path)
    loaded = load_model(path).quality_reference
    assert loaded is not None and loaded.lk_residual == reference.lk_residual
    np.testing.assert_array_equal(loaded.feature_low, reference.feature_low)
    np.testing.assert_array_equal(loaded.feature_high, reference.feature_high)

    def without_quality(header: dict[str, Any]) -> None:
        del header["quality_lk_residual"]

    _as_older_version(path, 6, without_quality, ("quality.feature_low", "quality.feature_high"))
    older = load_model(path)
    assert older.quality_reference is None
    live = older.to_estimator()
    live.tracker.reacquire(frames[0])
    assert live.step(frames[1]).quality is None


def test_a_version_2_file_reads_as_plain_point_features(
    calibrated: tuple[Estimator, list[np.ndarray]], tmp_path: Path
) -> None:
    """Version 2 had no displacement field: such a file loads without cleaning."""
    path = _saved(calibrated, tmp_path)

    def without_field(header: dict[str, Any]) -> None:
        del header["features"], header["field"]

    _as_older_version(path, 2, without_field)
    loaded = load_model(path)
    assert loaded.features == "points" and loaded.field is None
    assert loaded.to_estimator().field is None


@pytest.mark.parametrize(
    ("version", "missing"),
    [
        (1, ("refresh_age_s", "refresh_min_agree")),
        (3, ("shift_free_keyframes", "max_register_distance_px")),
        (4, ("expire_age_s",)),
        (5, ("register_rest_turns",)),
    ],
)
def test_an_older_file_reads_with_the_defaults_of_the_tracker_settings_it_lacked(
    calibrated: tuple[Estimator, list[np.ndarray]],
    tmp_path: Path,
    version: int,
    missing: tuple[str, ...],
) -> None:
    """Version 1 had no keyframe refresh, version 3 no shift-free keyframe distance and no
    registration distance limit, version 4 no keyframe expiry, version 5 no rest after a
    rejected registration: such files load with those settings off, as they were tracked
    (expiry is on by default since version 5; the rest of version 6 is opt-in)."""
    path = _saved(calibrated, tmp_path)

    def without(header: dict[str, Any]) -> None:
        for name in missing:
            del header["tracker"][name]

    _as_older_version(path, version, without)
    loaded = load_model(path)
    tracked_without = {"expire_age_s": 0.0}  # on by default now, absent from older files
    for name in missing:
        assert getattr(loaded.tracker, name) == tracked_without.get(
            name, getattr(TrackerConfig(), name)
        )
    assert TrackerConfig().expire_age_s > 0
