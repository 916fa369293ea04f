"""The model store: every model of every participant kept, listed, and checked before use.

Layout (docs/models.md): `<root>/models/<participant>/<UTC time>-<short sha>.sjmodel`, each a
model file (`firmware_py.estimation.model_file`: versioned npz, no pickle, sha256, written
atomically) whose metadata ties it to the participant, the probe settings and image geometry it
was trained with, the sessions and trials, the training results, the software version and the
time. Saving never replaces a file: a new model is a new name, and earlier models stay, so a
clinician can go back to yesterday's calibration.

A model only means something on the image it was trained on: another depth, gain or frequency
changes the speckle and the muscle's appearance, another size or scale moves every coordinate.
So `load(ref, live)` compares the model's recorded settings and geometry with the live probe's
first frame (`LiveProbe`) and refuses a mismatch, naming each difference.
"""

from __future__ import annotations

import builtins
import dataclasses
import math
import os
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

from firmware_py.estimation.model_file import (
    ModelFileError,
    SavedModel,
    load_model,
    read_header,
    save_model,
)
from hal.atomic_file import new_temporary, remove_stale_temporaries
from hal.errors import SonojointError
from hal.types import Frame

STORE_VERSION = 1
SUFFIX = ".sjmodel"
GEOMETRY_KEYS = ("height_px", "width_px", "mm_per_px_x", "mm_per_px_y")
# Settings are read back from the probe after snapping to its tables, and sent in thousandths
# (hal/usb_wire.py), so equal settings agree to far better than 0.1 %; pixel scales likewise.
REL_TOL = 1e-3
ABS_TOL = 1e-6
_PARTICIPANT = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")

Clock = Callable[[], datetime]


class ModelStoreError(SonojointError):
    """A model reference that names nothing, or metadata that cannot be stored."""


class ModelMismatchError(SonojointError):
    """The model was trained with other probe settings or another image geometry."""


def default_store_root() -> Path:
    """`$SONOJOINT_HOME`, else `~/.local/share/sonojoint` (the XDG data folder's default)."""
    home = os.environ.get("SONOJOINT_HOME")
    return Path(home).expanduser() if home else Path.home() / ".local" / "share" / "sonojoint"


def software_version() -> str:
    try:
        return importlib_metadata.version("sonojoint")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


@dataclass(frozen=True)
class LiveProbe:
    """What the live probe's first frame says about the image: settings and geometry."""

    settings: dict[str, float]
    height_px: int
    width_px: int
    mm_per_px_x: float | None  # None: the source does not know its scale (a video replay)
    mm_per_px_y: float | None
    roi: dict[str, int] | None = None  # the crop of a screen capture, if any

    @classmethod
    def from_frame(
        cls, frame: Frame, roi: Mapping[str, int] | None = None, scale_known: bool = True
    ) -> LiveProbe:
        """`scale_known` False for a source whose frames carry a default scale, not one
        measured (a video file has none): its mm per px is then not compared."""
        height, width = frame.pixels.shape[:2]
        return cls(
            dict(frame.settings),
            int(height),
            int(width),
            float(frame.mm_per_px_x) if scale_known else None,
            float(frame.mm_per_px_y) if scale_known else None,
            dict(roi) if roi is not None else None,
        )

    def geometry(self) -> dict[str, Any]:
        return {
            "height_px": self.height_px,
            "width_px": self.width_px,
            "mm_per_px_x": self.mm_per_px_x,
            "mm_per_px_y": self.mm_per_px_y,
            "roi": self.roi,
        }


@dataclass(frozen=True)
class ModelEntry:
    """One stored model as `list()` sees it (from the header alone: cheap, not verified)."""

    id: str
    path: Path
    participant_id: str
    created_utc: str
    probe: dict[str, float] = field(default_factory=dict)
    geometry: dict[str, Any] = field(default_factory=dict)
    rmse_deg: float | None = None  # the stream protocol's validation
    points: int | None = None  # points the model uses
    metadata: dict[str, Any] = field(default_factory=dict)
    problem: str | None = None  # why the file cannot be read, if it cannot

    def as_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["path"] = str(self.path)
        del out["metadata"]
        return out


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _close(a: object, b: object) -> bool:
    """Equal; numbers to within the tolerance."""
    if (
        isinstance(a, int | float)
        and isinstance(b, int | float)
        and _is_number(a)
        and _is_number(b)
    ):
        return math.isclose(a, b, rel_tol=REL_TOL, abs_tol=ABS_TOL)
    return a == b


def _show(value: object) -> str:
    return f"{value:g}" if isinstance(value, int | float) and _is_number(value) else str(value)


def model_geometry(model: SavedModel) -> dict[str, Any]:
    """The geometry recorded with the model; the frame size at least, from its keyframes."""
    recorded = dict(model.metadata.get("geometry") or {})
    height, width = model.keyframes.images[0].shape[:2]
    recorded.setdefault("height_px", int(height))
    recorded.setdefault("width_px", int(width))
    return recorded


def differences(model: SavedModel, live: LiveProbe) -> builtins.list[str]:
    """Each setting and geometry value in which the model and the live probe differ.

    Settings are compared where both report them (a video replay or a bridge that lacks a
    parameter cannot be checked on it); geometry always, as far as the model recorded it.
    """
    found = []
    probe = model.metadata.get("probe") or {}
    for name in sorted(set(probe) & set(live.settings)):
        if not _close(probe[name], live.settings[name]):
            found.append(
                f"{name} {_show(probe[name])} (model) vs {_show(live.settings[name])} (live)"
            )
    geometry = model_geometry(model)
    live_geometry = live.geometry()
    for name in GEOMETRY_KEYS:
        if live_geometry[name] is None:
            continue  # not known on the live side
        if name in geometry and not _close(geometry[name], live_geometry[name]):
            found.append(
                f"{name} {_show(geometry[name])} (model) vs {_show(live_geometry[name])} (live)"
            )
    model_roi, live_roi = geometry.get("roi"), live.roi
    recorded = "geometry" in model.metadata  # older files (evaluate) keep their roi elsewhere
    if recorded and (model_roi or live_roi) and model_roi != live_roi:
        found.append(f"roi {model_roi} (model) vs {live_roi} (live)")
    return found


def check_live(model: SavedModel, live: LiveProbe, name: str = "the model") -> None:
    """Raise `ModelMismatchError` naming every difference between model and live probe."""
    found = differences(model, live)
    if found:
        raise ModelMismatchError(
            f"{name} does not match the live probe: {'; '.join(found)} (set the probe as it "
            "was when the model was trained, or calibrate again)"
        )


def _number(value: object) -> float | None:
    """A finite number as a float; None for anything else (a listing shows "-")."""
    if isinstance(value, int | float) and _is_number(value) and math.isfinite(value):
        return float(value)
    return None


def metadata_problem(metadata: object) -> str | None:
    """What is wrong with a model's store metadata (docs/models.md), or None.

    Only what the listing and the live-probe check read, and only where present (older files
    have less): without this, a damaged or hand-edited header would fail in the middle of a
    comparison or a table with Python's message.
    """
    if not isinstance(metadata, dict):
        return "metadata is not an object"
    for key in ("probe", "geometry", "training"):
        if metadata.get(key) is not None and not isinstance(metadata[key], dict):
            return f"metadata {key} is not an object"
    for key in ("participant_id", "created_utc"):
        if key in metadata and not isinstance(metadata[key], str):
            return f"metadata {key} is {metadata[key]!r}, not text"
    for name, value in (metadata.get("probe") or {}).items():
        if not _is_number(value) or not math.isfinite(value):
            return f"probe setting {name} is {value!r}, not a number"
    geometry = metadata.get("geometry") or {}
    for name in ("height_px", "width_px"):
        value = geometry.get(name)
        if name in geometry and not (isinstance(value, int) and _is_number(value) and value > 0):
            return f"geometry {name} is {value!r}, not a whole number of pixels"
    for name in ("mm_per_px_x", "mm_per_px_y"):
        value = geometry.get(name)
        if value is not None and not (_is_number(value) and 0 < value < math.inf):
            return f"geometry {name} is {value!r}, not a size > 0"
    roi = geometry.get("roi")
    if roi is not None and not (
        isinstance(roi, dict) and all(isinstance(v, int) and _is_number(v) for v in roi.values())
    ):
        return f"geometry roi is {roi!r}, not whole pixels"
    training = metadata.get("training") or {}
    if training.get("stream") is not None and not isinstance(training["stream"], dict):
        return "metadata training stream is not an object"
    return None


def _entry(path: Path) -> ModelEntry:
    try:
        header = read_header(path)
    except ModelFileError as err:
        return ModelEntry(path.stem, path, path.parent.name, "", problem=str(err))
    problem = metadata_problem(header.get("metadata") or {})
    if problem is not None:
        return ModelEntry(path.stem, path, path.parent.name, "", problem=f"{path}: {problem}")
    meta: dict[str, Any] = dict(header.get("metadata") or {})
    training = meta.get("training") or {}
    stream = training.get("stream") or {}
    points = _number(training.get("points_kept"))
    return ModelEntry(
        path.stem,
        path,
        str(meta.get("participant_id", path.parent.name)),
        str(meta.get("created_utc", "")),
        dict(meta.get("probe") or {}),
        dict(meta.get("geometry") or {}),
        _number(stream.get("rmse_deg")),
        None if points is None else int(points),
        meta,
    )


def check_participant_id(participant: str, what: str = "participant id") -> None:
    """The store's rule for a participant id, which names its folder of models."""
    if not _PARTICIPANT.fullmatch(participant):
        raise ModelStoreError(
            f"{what} {participant!r}: use 1-64 letters, digits, '.', '_' or '-' (it names a folder)"
        )


def with_store_metadata(
    model: SavedModel, metadata: Mapping[str, Any], now: datetime | None = None
) -> SavedModel:
    """`model` with `metadata` on top of its own, checked, stamped with time and versions.

    What `ModelStore.save` writes, and what a model file written elsewhere should carry so
    that it can be checked against the live probe the same way.
    """
    check_participant_id(str(metadata.get("participant_id", "")))
    geometry = dict(metadata.get("geometry") or {})
    missing = [k for k in GEOMETRY_KEYS if k not in geometry]
    if missing or "probe" not in metadata:
        raise ModelStoreError(
            "model metadata needs the probe settings and the geometry "
            f"({', '.join(GEOMETRY_KEYS)}); missing: {', '.join(missing) or 'probe'}"
        )
    height, width = model.keyframes.images[0].shape[:2]
    if (geometry["height_px"], geometry["width_px"]) != (height, width):
        raise ModelStoreError(
            f"geometry says {geometry['width_px']}x{geometry['height_px']} px but the "
            f"model's frames are {width}x{height}"
        )
    when = (now or datetime.now(UTC)).astimezone(UTC)
    stamped = {
        **model.metadata,
        **metadata,
        "created_utc": when.isoformat(timespec="microseconds").replace("+00:00", "Z"),
        "software_version": software_version(),
        "store_version": STORE_VERSION,
    }
    return dataclasses.replace(model, metadata=stamped)


class ModelStore:
    """Models under `root/models/<participant>/`, never overwritten."""

    def __init__(self, root: Path | str | None = None, clock: Clock | None = None) -> None:
        self.root = Path(root) if root is not None else default_store_root()
        self._clock = clock or (lambda: datetime.now(UTC))

    @property
    def models_dir(self) -> Path:
        return self.root / "models"

    def save(self, model: SavedModel, metadata: Mapping[str, Any]) -> ModelEntry:
        """Store `model` with `metadata` (participant_id, probe, geometry, sessions, ...).

        The model's own metadata (its training results) is kept; `metadata` is added on top,
        with the creation time, software and store version (`with_store_metadata`). Returns
        the new entry.
        """
        now = self._clock().astimezone(UTC)
        stamped = with_store_metadata(model, metadata, now)
        participant = str(metadata["participant_id"])
        folder = self.models_dir / participant
        folder.mkdir(parents=True, exist_ok=True)
        # Written under a hidden name first (save_model is atomic on its own), then linked to
        # its final name: the sha in the name is the file's own checksum, and os.link fails
        # rather than replace a file that is already there. The hidden name is a temporary of
        # hal.atomic_file's rule, so that a killed save's is recognised, and removed here.
        remove_stale_temporaries(folder)
        pending = new_temporary(folder / f"new{SUFFIX}")
        try:
            save_model(pending, stamped)
            sha = str(read_header(pending)["sha256"])
            final = folder / f"{now.strftime('%Y%m%dT%H%M%SZ')}-{sha[:8]}{SUFFIX}"
            try:
                os.link(pending, final)
            except FileExistsError:
                raise ModelStoreError(f"{final}: a model of that name exists already") from None
            except OSError:
                # No hard links on this file system (FAT, some network shares): claim the name
                # exclusively, then rename over the claim (a crash between leaves an empty file,
                # which list() shows as unreadable).
                try:
                    os.close(os.open(final, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
                except FileExistsError:
                    raise ModelStoreError(f"{final}: a model of that name exists already") from None
                os.replace(pending, final)
        finally:
            pending.unlink(missing_ok=True)
        return _entry(final)

    def list(self, participant: str | None = None) -> builtins.list[ModelEntry]:
        """Every stored model (or one participant's), oldest first; unreadable ones included
        with their `problem`, so that a listing never hides a file."""
        if participant is not None and not _PARTICIPANT.fullmatch(participant):
            raise ModelStoreError(f"participant id {participant!r}: not a valid id")
        pattern = f"{participant}/*{SUFFIX}" if participant else f"*/*{SUFFIX}"
        paths = [p for p in self.models_dir.glob(pattern) if not p.name.startswith(".")]
        entries = [_entry(p) for p in paths]
        return sorted(entries, key=lambda e: (e.created_utc, e.id))

    def resolve(self, ref: str | Path) -> Path:
        """The file a reference names: a path, an id (or a unique start of one), or
        `PARTICIPANT/latest`."""
        text = str(ref)
        if not text.strip():  # the empty start of an id would match every model
            raise ModelStoreError("an empty model reference: give a file, an id or P/latest")
        as_path = Path(text).expanduser()
        if as_path.is_file():
            return as_path
        # A file name or a path, never an id (ids and participant ids never start with / . ~).
        if text.endswith((SUFFIX, ".npz")) or text.startswith(("/", ".", "~")):
            raise ModelStoreError(f"{text}: no such model file")
        entries = self.list()
        if not entries:
            raise ModelStoreError(
                f"no model {text!r}: the model store at {self.root} has no models "
                "(sonojoint train saves one there)"
            )
        participant, _, rest = text.partition("/")
        if rest == "latest":
            own = [e for e in entries if e.participant_id == participant and e.problem is None]
            if not own:
                raise ModelStoreError(
                    f"no readable model of participant {participant!r} in {self.root}"
                )
            return own[-1].path
        matches = [e for e in entries if e.id == text] or [
            e for e in entries if e.id.startswith(text)
        ]
        if len(matches) == 1:
            return matches[0].path
        if not matches:
            raise ModelStoreError(
                f"no model {text!r} in the store at {self.root} (`sonojoint models --store "
                f"{self.root}` lists them)"
            )
        raise ModelStoreError(
            f"{text!r} names {len(matches)} models: {', '.join(e.id for e in matches)}"
        )

    def load(self, ref: str | Path, live: LiveProbe | None = None) -> SavedModel:
        """The model `ref` names, verified (checksum, version); checked against `live`."""
        path = self.resolve(ref)
        model = load_model(path)
        problem = metadata_problem(model.metadata)
        if problem is not None:
            raise ModelFileError(f"{path}: {problem}")
        if live is not None:
            check_live(model, live, f"model {path.stem}")
        return model
