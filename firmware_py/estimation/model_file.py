"""The model file: a calibrated estimator as data, never code.

Layout: an uncompressed-or-deflated NumPy `.npz` archive (a zip of `.npy` arrays, read with
`allow_pickle=False`, so loading can never run code) holding

- `header`: UTF-8 JSON, with `format` ("sonojoint-model"), `version`, the tracker and filter
  configuration, free-form metadata, and `sha256` (lambda is the `ridge.lam` array);
- `keyframes`: (K, H, W) uint8, keyframe 0 being the reference frame of the calibration;
- `keyframe_points`: (K, n, 2) float32, the point positions in each keyframe;
- `kept`: (n,) bool, the points the regression uses;
- `ridge.*`: the regression's arrays (`RidgeModel.to_arrays`);
- `relative_reference`: (kept, 2) float64, the kept points' mean positions over the
  calibration, when the features are relative (the common translation is then taken from the
  healthy points only; files without it subtract the mean of all kept points);
- `slip_centre`: (2,) float64, the calibration's mean point position, when slip compensation
  is on (its time constant, in frames, is in the header).
- `quality.feature_low`, `quality.feature_high`: (features,) float64, the range of each feature
  over the calibration with its margins (quality.py; its typical LK residual is the header's
  `quality_lk_residual`). Files before version 7 have none.

The header's `features` ("points" or "field") and `field` (the `FieldConfig`, or null) say how
the points become the regression's input; the field's reference is `relative_reference`.

`sha256` covers every array (name, dtype, shape and bytes, in name order) and the header
without its own `sha256` field, so any corruption is caught on load. Files are written to a
temporary file in the same folder and renamed over the target, so a crash leaves either the old
file or the new one, never half of one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from hal.atomic_file import replaced_atomically
from hal.errors import SonojointError

from .estimator import Estimator, FeatureKind, SlipCompensator
from .field import DisplacementField, FieldConfig
from .filters import FilterConfig
from .quality import QualityReference
from .ridge import RidgeModel
from .tracking import Keyframes, PointTracker, TrackerConfig

FORMAT = "sonojoint-model"
# 2: tracker refresh settings, Cholesky-form downdate; 3: field features and point cleaning;
# 4: the tracker's shift-free keyframe distance and registration distance limit; 5: keyframe
# expiry; 6: the registration's rest after a rejection; 7: the quality reference (docs/formats.md).
VERSION = 7


# Tracker settings whose default is on but that files of older versions were tracked without:
# such a file reads with them off, so that a model runs as it was calibrated.
_TRACKED_WITHOUT: dict[str, Any] = {"expire_age_s": 0.0}


class ModelFileError(SonojointError):
    """A model file that cannot be used: missing, corrupted, or from a newer version."""


@dataclass
class SavedModel:
    tracker: TrackerConfig
    filter: FilterConfig
    fs_hz: float
    keyframes: Keyframes
    kept: npt.NDArray[np.bool_]
    ridge: RidgeModel
    metadata: dict[str, Any]
    relative_features: bool = False
    slip_centre: npt.NDArray[np.float64] | None = None  # calibration centre, if compensating
    slip_time_constant_frames: float = 0.0
    relative_reference: npt.NDArray[np.float64] | None = None
    features: FeatureKind = "points"
    field: FieldConfig | None = None  # the robust field's settings, if the model uses one
    quality_reference: QualityReference | None = None  # None in files before version 7

    @classmethod
    def from_estimator(cls, estimator: Estimator, metadata: dict[str, Any]) -> SavedModel:
        """The model of `estimator`, with the keyframes its calibration took (not those its
        tracker has re-taken since, estimating later frames)."""
        tracker = estimator.tracker
        keyframes = estimator.calibration_keyframes
        return cls(
            tracker.config,
            estimator.filter_config,
            estimator.fs_hz,
            tracker.keyframes if keyframes is None else keyframes,
            estimator.kept,
            estimator.model,
            metadata,
            estimator.relative_features,
            None if estimator.slip is None else estimator.slip.centre,
            0.0 if estimator.slip is None else 1.0 / estimator.slip.alpha,
            estimator.relative_reference,
            estimator.feature_kind,
            None if estimator.field is None else estimator.field.config,
            estimator.quality_reference,
        )

    def to_estimator(self) -> Estimator:
        """An estimator whose tracker starts from the stored keyframes (re-acquire first)."""
        tracker = PointTracker.from_keyframes(self.keyframes, self.tracker)
        slip = None
        if self.slip_centre is not None:
            slip = SlipCompensator(self.slip_centre, self.slip_time_constant_frames)
        field = None
        if self.field is not None:
            if self.relative_reference is None:
                raise ModelFileError("a model with a displacement field needs its reference")
            field = DisplacementField(self.relative_reference, self.field, self.relative_features)
        return Estimator(
            tracker,
            self.ridge,
            self.kept,
            self.filter,
            self.fs_hz,
            self.relative_features,
            slip,
            self.relative_reference,
            field,
            self.features,
            self.quality_reference,
        )


def _digest(arrays: dict[str, np.ndarray], header: dict[str, Any]) -> str:
    sha = hashlib.sha256()
    sha.update(json.dumps(header, sort_keys=True).encode())
    for name in sorted(arrays):
        array = np.ascontiguousarray(arrays[name])
        sha.update(f"{name}|{array.dtype.str}|{array.shape}".encode())
        sha.update(array.tobytes())
    return sha.hexdigest()


def save_model(path: Path | str, model: SavedModel) -> None:
    target = Path(path)
    arrays: dict[str, np.ndarray] = {
        "keyframes": np.stack(model.keyframes.images),
        "keyframe_points": model.keyframes.points.copy(),
        "kept": model.kept.astype(bool),
    }
    arrays.update({f"ridge.{k}": v for k, v in model.ridge.to_arrays().items()})
    if model.slip_centre is not None:
        arrays["slip_centre"] = model.slip_centre
    if model.relative_reference is not None:
        arrays["relative_reference"] = model.relative_reference
    quality = model.quality_reference
    if quality is not None:
        arrays["quality.feature_low"] = quality.feature_low
        arrays["quality.feature_high"] = quality.feature_high
    header: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "tracker": dataclasses.asdict(model.tracker),
        "filter": dataclasses.asdict(model.filter),
        "fs_hz": model.fs_hz,
        "relative_features": model.relative_features,
        "slip_time_constant_frames": model.slip_time_constant_frames,
        "features": model.features,
        "field": None if model.field is None else dataclasses.asdict(model.field),
        # JSON has no NaN: a calibration without a measured residual stores null.
        "quality_lk_residual": None
        if quality is None or not math.isfinite(quality.lk_residual)
        else quality.lk_residual,
        "metadata": model.metadata,
    }
    header["sha256"] = _digest(arrays, header)
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)

    with replaced_atomically(target) as temporary, temporary.open("wb") as handle:
        # A handle, not the path: given a name without ".npz", numpy would append it.
        np.savez_compressed(handle, **arrays)  # type: ignore[arg-type]


def _decode_header(source: Path, raw: np.ndarray) -> dict[str, Any]:
    try:
        header: dict[str, Any] = json.loads(raw.tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise ModelFileError(f"{source}: corrupted header") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ModelFileError(f"{source}: not a sonojoint model file")
    version = header.get("version")
    if not isinstance(version, int):
        raise ModelFileError(f"{source}: model format version {version!r} is not a whole number")
    if version > VERSION:
        raise ModelFileError(
            f"{source}: model format version {version} is newer than this sonojoint reads "
            f"({VERSION}); upgrade sonojoint"
        )
    return header


def read_header(path: Path | str) -> dict[str, Any]:
    """The header alone (format, version, metadata, `sha256`), for listings.

    Reads only the header member, so it is cheap, and verifies neither the checksum nor the
    arrays: `load_model` does that before a model is used.
    """
    source = Path(path)
    arrays = _read_arrays(source, only="header")
    if "header" not in arrays:
        raise ModelFileError(f"{source}: not a sonojoint model (no header)")
    return _decode_header(source, arrays["header"])


def load_model(path: Path | str) -> SavedModel:
    source = Path(path)
    arrays = _read_arrays(source)
    if "header" not in arrays:
        raise ModelFileError(f"{source}: not a sonojoint model (no header)")
    header = _decode_header(source, arrays.pop("header"))
    stored = header.pop("sha256", None)
    if stored != _digest(arrays, header):
        raise ModelFileError(f"{source}: checksum mismatch: the file is corrupted")
    try:
        keyframes = Keyframes()
        for image, points in zip(arrays["keyframes"], arrays["keyframe_points"], strict=True):
            keyframes.add(image, points)
        ridge = RidgeModel.from_arrays(
            {k.removeprefix("ridge."): v for k, v in arrays.items() if k.startswith("ridge.")}
        )
        return SavedModel(
            TrackerConfig(**(_TRACKED_WITHOUT | header["tracker"])),
            FilterConfig(**header["filter"]),
            float(header["fs_hz"]),
            keyframes,
            arrays["kept"].astype(bool),
            ridge,
            dict(header.get("metadata", {})),
            bool(header.get("relative_features", False)),
            arrays.get("slip_centre"),
            float(header.get("slip_time_constant_frames", 0.0)),
            arrays.get("relative_reference"),
            _feature_kind(header.get("features", "points")),
            None if header.get("field") is None else FieldConfig(**header["field"]),
            _quality_reference(header, arrays),
        )
    except (KeyError, TypeError, ValueError) as err:
        raise ModelFileError(f"{source}: incomplete model file ({err})") from None


def _read_arrays(source: Path, only: str | None = None) -> dict[str, npt.NDArray[Any]]:
    """The archive's arrays (or just `only`, if it is there), never unpickling anything."""
    if not source.is_file():
        raise ModelFileError(f"{source}: no such model file")
    # Checked first: on a file that is not a zip, np.load guesses at a pickle and says so.
    if not zipfile.is_zipfile(source):
        raise ModelFileError(
            f"{source}: not a readable model file (not a whole .npz archive: cut short, or "
            "not a model at all)"
        )
    try:
        with np.load(source, allow_pickle=False) as archive:
            names = archive.files if only is None else [n for n in archive.files if n == only]
            return {name: archive[name] for name in names}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise ModelFileError(f"{source}: not a readable model file ({err})") from None


def _quality_reference(
    header: dict[str, Any], arrays: dict[str, npt.NDArray[Any]]
) -> QualityReference | None:
    if "quality.feature_low" not in arrays:
        return None  # a file before version 7: the angle frame's quality is the healthy share
    residual = header.get("quality_lk_residual")
    return QualityReference(
        math.nan if residual is None else float(residual),
        arrays["quality.feature_low"],
        arrays["quality.feature_high"],
    )


def _feature_kind(value: object) -> FeatureKind:
    if value == "points" or value == "field":
        return value
    raise ValueError(f"unknown features {value!r}")
