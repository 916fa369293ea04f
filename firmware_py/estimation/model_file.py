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
without its own `sha256` field, so any corruption is caught on load. Whatever the damage, loading
ends in `ModelFileError` (the CLI's one line): the archive is read member by member with each
member's sizes checked first (`_read_arrays`), and a file whose checksum holds is still checked
for arrays and settings that fit together, since another writer than `save_model` may have made
it (`_check_arrays`, `_config`). Files are written to a temporary file in the same folder and
renamed over the target (hal.atomic_file), so a crash leaves either the old file or the new
one, never half of one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tokenize
import typing
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, TypeVar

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
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):  # nested past the stack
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
        features = _feature_kind(header.get("features", "points"))
        field = None if header.get("field") is None else _config(FieldConfig, header["field"])
        ridge = RidgeModel.from_arrays(
            {k.removeprefix("ridge."): v for k, v in arrays.items() if k.startswith("ridge.")}
        )
        _check_arrays(arrays, features, field, ridge.n_features)
        keyframes = Keyframes()
        for image, points in zip(arrays["keyframes"], arrays["keyframe_points"], strict=True):
            keyframes.add(image, points)
        return SavedModel(
            _config(TrackerConfig, _TRACKED_WITHOUT | _object(header["tracker"], "tracker")),
            _config(FilterConfig, header["filter"]),
            _number(header["fs_hz"], "fs_hz"),
            keyframes,
            arrays["kept"],
            ridge,
            _object(header.get("metadata", {}), "metadata"),
            _flag(header.get("relative_features", False), "relative_features"),
            arrays.get("slip_centre"),
            _number(header.get("slip_time_constant_frames", 0.0), "slip_time_constant_frames"),
            arrays.get("relative_reference"),
            features,
            field,
            _quality_reference(header, arrays),
        )
    except KeyError as err:
        raise ModelFileError(f"{source}: incomplete model file (no {err})") from None
    except (TypeError, ValueError) as err:
        raise ModelFileError(f"{source}: damaged model file ({err})") from None


_Config = TypeVar("_Config")


def _config(cls: type[_Config], doc: object) -> _Config:
    """`cls` (a settings dataclass) from a header object, each value of its field's type.

    The checksum proves that a file is what its writer wrote, not that the writer wrote a
    model (another tool, a hand edit that computed the checksum again): a setting of the wrong
    type would fail only later, deep in OpenCV or SciPy, with their message.
    """
    what = cls.__name__
    if not isinstance(doc, dict):
        raise ValueError(f"{what} is not an object")
    hints = typing.get_type_hints(cls)
    for name, value in doc.items():
        if name not in hints:
            raise ValueError(f"{what} has no setting {name!r}")
        if not _fits(value, hints[name]):
            raise ValueError(f"{what}.{name} is {value!r}")
    return cls(**doc)


def _fits(value: object, hint: object) -> bool:
    """Whether a JSON value is of the (simple) type a settings field is annotated with; a
    number setting is also never NaN or negative (none of them means anything below 0)."""
    if typing.get_origin(hint) is typing.Literal:
        return value in typing.get_args(hint)
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool) and value >= 0
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool) and value >= 0
    raise TypeError(f"no check for settings of type {hint}")  # a field type added: add it here


def _number(value: object, what: str) -> float:
    """A finite number >= 0 (a rate, a time constant)."""
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not math.isfinite(value)
        or value < 0
    ):
        raise ValueError(f"{what} is {value!r}, not a number >= 0")
    return float(value)


def _flag(value: object, what: str) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{what} is {value!r}, not true or false")
    return value


def _object(value: object, what: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ValueError(f"{what} is not an object")
    return dict(value)


def _check_arrays(
    arrays: dict[str, npt.NDArray[Any]],
    features: FeatureKind,
    field: FieldConfig | None,
    n_features: int,
) -> None:
    """Raise KeyError or ValueError naming the first array whose type or shape does not fit
    the others (as `_config`: a checksum does not prove that a writer wrote a model)."""

    def check(name: str, kinds: str, ndim: int) -> npt.NDArray[Any]:
        array = arrays[name]
        if array.dtype.kind not in kinds or array.ndim != ndim:
            raise ValueError(f"{name} is {array.ndim}-d {array.dtype}")
        if array.dtype.kind == "f" and not np.isfinite(array).all():
            raise ValueError(f"{name} holds NaN or infinite values")
        return array

    keyframes = check("keyframes", "u", 3)
    if keyframes.dtype != np.uint8 or 0 in keyframes.shape:
        raise ValueError(f"keyframes are {keyframes.shape} {keyframes.dtype}, not uint8 images")
    points = check("keyframe_points", "f", 3)
    kept = check("kept", "b", 1)
    n_kept = int(kept.sum())
    if points.shape != (len(keyframes), len(kept), 2):
        raise ValueError(
            f"keyframe_points are {points.shape}, not ({len(keyframes)}, {len(kept)}, 2)"
        )
    expected = {"relative_reference": (n_kept, 2), "slip_centre": (2,)}
    for name, shape in expected.items():
        if name in arrays and check(name, "f", len(shape)).shape != shape:
            raise ValueError(f"{name} is {arrays[name].shape}, not {shape}")
    if field is not None and "relative_reference" not in arrays:
        raise KeyError("relative_reference")  # the field is measured from it
    if features == "field":
        if field is None:
            raise ValueError("field features without the field's settings")
        wanted = 2 * field.grid_x * field.grid_y
    else:
        wanted = 2 * n_kept
    if n_features != wanted:
        raise ValueError(f"the regression reads {n_features} features, the points give {wanted}")
    quality = ("quality.feature_low", "quality.feature_high")
    if any(name in arrays for name in quality):
        for name in quality:
            if check(name, "f", 1).shape != (n_features,):
                raise ValueError(f"{name} is {arrays[name].shape}, not ({n_features},)")


class _DamagedMemberError(Exception):
    """A member that must not be read: its message says which and why."""


# zlib's deflate expands at most 1032:1, so a member whose stated size is more than that of
# its compressed bytes is damaged: refused before numpy allocates what the size claims.
_MAX_DEFLATE_RATIO = 1032
# What a damaged archive raises while it is read: zipfile's own errors, a deflate stream that
# does not inflate (zlib.error), a feature zipfile does not implement (a version or method byte
# that changed), the end of the data before the end of a member, and numpy's refusals of an
# .npy header (ValueError; a header cut mid-way can also fail in numpy's tokenize fallback).
_DAMAGED_ARCHIVE = (
    _DamagedMemberError,
    zipfile.BadZipFile,
    tokenize.TokenError,
    zlib.error,
    NotImplementedError,
    EOFError,
    OSError,
    ValueError,
)


def _read_arrays(source: Path, only: str | None = None) -> dict[str, npt.NDArray[Any]]:
    """The archive's arrays (or just `only`, if it is there), never unpickling anything.

    Every way a damaged file can fail to read ends in `ModelFileError`: a member that is not
    stored or deflated, or encrypted (a flag bit that changed), one whose sizes disagree with
    its .npy header or with each other, one that does not inflate or fails its CRC.
    """
    if not source.is_file():
        raise ModelFileError(f"{source}: no such model file")
    # Checked first: on a file that is not a zip, np.load guesses at a pickle and says so.
    if not zipfile.is_zipfile(source):
        raise ModelFileError(
            f"{source}: not a readable model file (not a whole .npz archive: cut short, or "
            "not a model at all)"
        )
    try:
        size = source.stat().st_size
        with zipfile.ZipFile(source) as archive:
            members = [i for i in archive.infolist() if only is None or i.filename == only + ".npy"]
            arrays = {}
            for info in members:
                name = _member_name(info, size)
                with archive.open(info) as member:
                    arrays[name] = _read_member(info, member)
            return arrays
    except _DAMAGED_ARCHIVE as err:
        raise ModelFileError(f"{source}: not a readable model file ({err})") from None


def _member_name(info: zipfile.ZipInfo, archive_size: int) -> str:
    """The array name of a member that can be read safely (see `_read_arrays`)."""
    name = info.filename
    if not name.endswith(".npy"):
        raise _DamagedMemberError(f"member {name!r} is not an array")
    if info.flag_bits & 0x61:  # encrypted (bit 0), patched (5), strongly encrypted (6)
        raise _DamagedMemberError(f"member {name!r} is encrypted or patched")
    if info.compress_type == zipfile.ZIP_STORED:
        plausible = info.file_size == info.compress_size
    elif info.compress_type == zipfile.ZIP_DEFLATED:
        plausible = info.file_size <= _MAX_DEFLATE_RATIO * info.compress_size + 1024
    else:
        raise _DamagedMemberError(f"member {name!r} has compression method {info.compress_type}")
    if not plausible or info.compress_size > archive_size:
        raise _DamagedMemberError(f"member {name!r} states impossible sizes")
    return name.removesuffix(".npy")


def _read_member(info: zipfile.ZipInfo, member: IO[bytes]) -> npt.NDArray[Any]:
    """One .npy member, after its header was checked against the member's size."""
    version = np.lib.format.read_magic(member)
    if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(member)
    elif version == (2, 0):
        shape, _, dtype = np.lib.format.read_array_header_2_0(member)
    else:
        raise _DamagedMemberError(f"member {info.filename!r} has .npy version {version}")
    if dtype.hasobject:
        raise _DamagedMemberError(f"member {info.filename!r} holds Python objects")
    if any(n < 0 for n in shape):
        raise _DamagedMemberError(f"member {info.filename!r} has a negative shape {shape}")
    if member.tell() + math.prod(shape) * dtype.itemsize != info.file_size:
        raise _DamagedMemberError(f"member {info.filename!r} is not the size its header says")
    member.seek(0)
    array: npt.NDArray[Any] = np.lib.format.read_array(member, allow_pickle=False)
    if member.read(1):  # also what makes zipfile check the CRC, at the member's end
        raise _DamagedMemberError(f"member {info.filename!r} has bytes past its array")
    return array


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
