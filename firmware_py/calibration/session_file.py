"""The session recording: frames, goniometer samples and metadata, written crash-safe.

A session is a folder (byte-exact format in docs/formats.md, readable with numpy, json and csv
alone):

    session.json                     format, version, state, complete, metadata
    trial-000/trial.json             one folder per recording, in recording order
    trial-000/frames.bin             raw uint8 pixels, height x width bytes a frame, appended
    trial-000/frames.csv             frame,seq,device_time_s,host_time_ns (one row a frame)
    trial-000/goniometer.csv         seq,device_time_s,host_time_ns,angle0_deg,angle1_deg,...

Why it survives a kill -9 or a power cut: samples are buffered for about a second (`chunk_s`)
and then appended, pixels first, each file fsynced before the next is touched, so a row of
frames.csv never points at pixels that are not on disk. The JSON files are only ever replaced
whole (temporary file, fsync, rename, fsync of the folder); a kill between leaves the
temporary, which the reader removes once its writer is certainly gone (hal.atomic_file). What
a crash costs is the chunk in flight: the reader takes the complete lines of each CSV up to the
first one that does not parse (a torn last line, or a cell that is not a finite number), and as
many frames as both frames.csv and frames.bin hold. A trial whose trial.json still says
"recording" reads back as "incomplete", a session whose session.json was never closed as
`complete == False`. A trial.json whose values are not of the types the writer stores is
refused with the reason (`SessionFileError`).

Times: `host_time_ns` is the host clock that stamped each sample as it arrived (the clock the
guided protocol runs on); `device_time_s` each device's own clock. The reader maps both device
clocks to the host clock (`hal.clock.ClockAligner`, the lower envelope of the transport delay)
and resamples the goniometer to the frame times, so a trial reads back as a `Recording`.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Self

import numpy as np
import numpy.typing as npt

from hal.atomic_file import fsync_folder, remove_stale_temporaries, replaced_atomically
from hal.calibration import GoniometerCalibration
from hal.clock import ClockAligner, host_from_map
from hal.errors import InputError
from hal.types import AngleSample, Frame, GreyImage

from .delivery import TrialDelivery, from_rows
from .guided import TrialTarget

FloatArray = npt.NDArray[np.float64]

FORMAT = "sonojoint-session"
VERSION = 1
FRAMES_HEADER = "frame,seq,device_time_s,host_time_ns"
ANGLES_HEADER = "seq,device_time_s,host_time_ns,angle0_deg,angle1_deg,raw0,raw1,status"
END_STATUSES = ("complete", "redone", "aborted")


class SessionFileError(InputError):
    """A session folder that cannot be written or read as asked."""


def goniometer_calibration_dict(cal: GoniometerCalibration) -> dict[str, Any]:
    """The calibration as JSON-ready data (tuples as lists), for the session metadata."""
    d = dataclasses.asdict(cal)
    d["crosstalk"] = [list(row) for row in cal.crosstalk]
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def software_version() -> str:
    try:
        return importlib_metadata.version("sonojoint")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def _utc_now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def _write_json_atomic(path: Path, doc: dict[str, Any]) -> None:
    try:
        text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    except (TypeError, ValueError) as err:
        raise SessionFileError(f"{path}: metadata must be plain JSON ({err})") from err
    with replaced_atomically(path) as temporary:
        temporary.write_text(text)


class _TrialFiles:
    """The open files of the trial being recorded, and its unflushed chunk."""

    def __init__(self, folder: Path, doc: dict[str, Any]) -> None:
        self.folder = folder
        self.doc = doc
        self.pixels: IO[bytes] = (folder / "frames.bin").open("ab")
        self.frames_csv: IO[str] = (folder / "frames.csv").open("a", newline="")
        self.angles_csv: IO[str] = (folder / "goniometer.csv").open("a", newline="")
        self.frames_csv.write(FRAMES_HEADER + "\n")
        self.angles_csv.write(ANGLES_HEADER + "\n")
        self.shape: tuple[int, int] | None = None
        self.n_frames = 0
        self.n_angles = 0
        self.chunk_pixels: list[bytes] = []
        self.chunk_frames: list[str] = []
        self.chunk_angles: list[str] = []
        self.chunk_start_ns: int | None = None
        self.sync()

    def sync(self) -> None:
        # Pixels first: a frames.csv row must never point at pixels that are not on disk.
        for handle in (self.pixels, self.frames_csv, self.angles_csv):
            handle.flush()
            os.fsync(handle.fileno())

    def flush(self) -> None:
        if self.chunk_pixels:
            self.pixels.write(b"".join(self.chunk_pixels))
            self.pixels.flush()
            os.fsync(self.pixels.fileno())
        if self.chunk_frames:
            self.frames_csv.write("".join(self.chunk_frames))
            self.frames_csv.flush()
            os.fsync(self.frames_csv.fileno())
        if self.chunk_angles:
            self.angles_csv.write("".join(self.chunk_angles))
            self.angles_csv.flush()
            os.fsync(self.angles_csv.fileno())
        self.chunk_pixels.clear()
        self.chunk_frames.clear()
        self.chunk_angles.clear()
        self.chunk_start_ns = None

    def close(self) -> None:
        self.flush()
        for handle in (self.pixels, self.frames_csv, self.angles_csv):
            handle.close()


class SessionWriter:
    """Writes one session folder incrementally; thread-safe (one lock around every call).

    `root` is the session folder: created if missing, refused if it holds anything. Missing
    metadata keys are filled in: `created_utc`, `software_version`, and `probe` / `geometry`
    from the first frame written (its settings, size and mm per pixel).
    """

    def __init__(self, root: Path, metadata: dict[str, Any], *, chunk_s: float = 1.0) -> None:
        self.root = Path(root)
        if self.root.exists() and (not self.root.is_dir() or any(self.root.iterdir())):
            raise SessionFileError(
                f"{self.root}: exists and is not an empty folder (a session is never overwritten)"
            )
        if not chunk_s > 0:
            raise SessionFileError(f"chunk_s must be > 0 (got {chunk_s})")
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise SessionFileError(f"{self.root}: cannot create ({err.strerror})") from err
        self.chunk_ns = round(chunk_s * 1e9)
        self._lock = threading.RLock()
        self.metadata: dict[str, Any] = {
            "participant_id": None, "probe": None, "geometry": None,
            "goniometer_calibration": None, "software_version": software_version(),
            "clock_alignment": None, "plan": None, "created_utc": _utc_now(),
        }  # fmt: skip
        self.metadata.update(metadata)
        self._trial: _TrialFiles | None = None
        self._recordings = 0
        self._takes: dict[int, int] = {}
        self._names: dict[int, str] = {}  # recording number -> its name
        self._closed = False
        self._write_session(state="recording", complete=False)

    # -- session ----------------------------------------------------------------------------

    def _write_session(self, state: str, complete: bool) -> None:
        doc = {
            "format": FORMAT, "version": VERSION, "state": state, "complete": complete,
            "metadata": self.metadata,
        }  # fmt: skip
        _write_json_atomic(self.root / "session.json", doc)

    def update_metadata(self, updates: dict[str, Any]) -> None:
        """Merge `updates` into the metadata and rewrite session.json (atomically)."""
        with self._lock:
            self._check_open()
            previous = dict(self.metadata)
            self.metadata.update(updates)
            try:
                self._write_session(state="recording", complete=False)
            except SessionFileError:
                self.metadata = previous  # a value that is not JSON must not poison later writes
                raise

    def close(self, complete: bool = True) -> None:
        """Finish: a trial still open ends "aborted" (and the session is then incomplete)."""
        with self._lock:
            if self._closed:
                return
            if self._trial is not None:
                self.end_trial("aborted")
                complete = False
            self._closed = True
            self._write_session(state="closed", complete=complete)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close(complete=exc_type is None)

    def _check_open(self) -> None:
        if self._closed:
            raise SessionFileError(f"{self.root}: the session is closed")

    # -- trials -----------------------------------------------------------------------------

    @property
    def recording(self) -> bool:
        return self._trial is not None

    def begin_trial(self, index: int, target: TrialTarget, start_host_ns: int | None = None) -> int:
        """Open the next recording of trial `index`; returns its recording number.

        `start_host_ns` is when the trial's recording began on the host clock (the guided
        protocol's scheduled start); without it, the first sample's arrival time.
        """
        with self._lock:
            self._check_open()
            if self._trial is not None:
                raise SessionFileError("begin_trial: the previous trial was not ended")
            number = self._recordings
            take = self._takes.get(index, 0) + 1
            name = f"trial{index + 1}" + (f"-take{take}" if take > 1 else "")
            folder = self.root / f"trial-{number:03d}"
            folder.mkdir()
            doc: dict[str, Any] = {
                "recording": number, "index": index, "name": name, "status": "recording",
                "start_host_ns": start_host_ns, "height_px": None, "width_px": None,
                "mm_per_px_x": None, "mm_per_px_y": None, "settings": None,
                "target": {
                    "cycle_amplitudes_deg": [float(a) for a in target.cycle_amplitudes_deg],
                    "period_s": target.period_s, "drop_first": target.drop_first,
                    "drop_last": target.drop_last,
                },
                "frames": 0, "angles": 0,
            }  # fmt: skip
            _write_json_atomic(folder / "trial.json", doc)
            self._trial = _TrialFiles(folder, doc)
            fsync_folder(self.root)
            self._recordings += 1
            self._takes[index] = take
            self._names[number] = name
            return number

    def trial_name(self, recording: int) -> str:
        """The name of recording number `recording` (`trial2`, `trial1-take2`)."""
        return self._names.get(recording, f"recording {recording}")

    def add_frame(self, frame: Frame) -> None:
        with self._lock:
            trial = self._open_trial("add_frame")
            pixels = frame.pixels
            shape = (int(pixels.shape[0]), int(pixels.shape[1]))
            if trial.shape is None:
                self._first_frame(trial, frame, shape)
            elif shape != trial.shape:
                raise SessionFileError(
                    f"frame {frame.seq} is {shape[1]}x{shape[0]} px but this trial's frames are "
                    f"{trial.shape[1]}x{trial.shape[0]}: a trial keeps one image size"
                )
            self._start_chunk(trial, frame.host_time_ns)
            trial.chunk_pixels.append(np.ascontiguousarray(pixels, dtype=np.uint8).tobytes())
            trial.chunk_frames.append(
                f"{trial.n_frames},{frame.seq},{frame.device_time_s:.6f},{frame.host_time_ns}\n"
            )
            trial.n_frames += 1
            self._maybe_flush(trial, frame.host_time_ns)

    def add_angle(self, sample: AngleSample) -> None:
        with self._lock:
            trial = self._open_trial("add_angle")
            self._start_chunk(trial, sample.host_time_ns)
            a0, a1 = sample.angle_deg
            r0, r1 = sample.raw_counts
            trial.chunk_angles.append(
                f"{sample.seq},{sample.device_time_s:.6f},{sample.host_time_ns},"
                f"{float(a0)!r},{float(a1)!r},{r0},{r1},{sample.status}\n"
            )
            trial.n_angles += 1
            self._maybe_flush(trial, sample.host_time_ns)

    def add_angles(self, samples: list[AngleSample]) -> None:
        """Several goniometer samples in one call (a driver's batch): one lock, one chunk check."""
        if not samples:
            return
        with self._lock:
            trial = self._open_trial("add_angle")
            self._start_chunk(trial, samples[0].host_time_ns)
            trial.chunk_angles.extend(
                f"{s.seq},{s.device_time_s:.6f},{s.host_time_ns},"
                f"{float(s.angle_deg[0])!r},{float(s.angle_deg[1])!r},"
                f"{s.raw_counts[0]},{s.raw_counts[1]},{s.status}\n"
                for s in samples
            )
            trial.n_angles += len(samples)
            self._maybe_flush(trial, samples[-1].host_time_ns)

    def flush(self) -> None:
        """Write the chunk in progress now (the writer does this about every `chunk_s`)."""
        with self._lock:
            if self._trial is not None:
                self._trial.flush()

    def end_trial(
        self,
        status: str,
        delivery: TrialDelivery | None = None,
        clock_map: dict[str, dict[str, float]] | None = None,
    ) -> None:
        """Close the open trial as "complete", "redone" or "aborted".

        `delivery`: what the trial should have received and did (the recorder counts it),
        written into trial.json with `lossy`, and summarised in session.json's metadata.
        `clock_map`: per device the map from its clock to the host's that cut the trial
        (`hal.clock.ClockAligner.as_dict`), so that reading it back puts every sample where
        the recorder did.
        """
        if status not in END_STATUSES:
            raise SessionFileError(f"end_trial: status must be one of {END_STATUSES}")
        with self._lock:
            trial = self._open_trial("end_trial")
            trial.close()
            trial.doc.update(status=status, frames=trial.n_frames, angles=trial.n_angles)
            if delivery is not None:
                trial.doc.update(lossy=delivery.lossy, delivery=delivery.as_dict())
            if clock_map is not None:
                trial.doc["clock_map"] = clock_map
            _write_json_atomic(trial.folder / "trial.json", trial.doc)
            self._trial = None
            if delivery is not None:
                self._summarise(trial.doc, delivery)

    def _summarise(self, doc: dict[str, Any], delivery: TrialDelivery) -> None:
        """session.json's `delivery`: each recording's counts and, if lossy, why."""
        summary = dict(self.metadata.get("delivery") or {"lossy_trials": [], "trials": []})
        entry = {
            "recording": doc["recording"], "name": doc["name"], "status": doc["status"],
            "lossy": delivery.lossy,
            "frames": [delivery.probe.received, delivery.probe.expected],
            "samples": [delivery.goniometer.received, delivery.goniometer.expected],
            "causes": [c.text for c in delivery.causes()],
        }  # fmt: skip
        summary["trials"] = [*summary["trials"], entry]
        summary["lossy_trials"] = [t["name"] for t in summary["trials"] if t["lossy"]]
        self.update_metadata({"delivery": summary})

    def set_trial_status(self, recording: int, status: str) -> None:
        """Change an ended trial's status (a complete trial the user chose to redo)."""
        if status not in END_STATUSES:
            raise SessionFileError(f"set_trial_status: status must be one of {END_STATUSES}")
        with self._lock:
            self._check_open()
            path = self.root / f"trial-{recording:03d}" / "trial.json"
            if self._trial is not None and self._trial.doc["recording"] == recording:
                raise SessionFileError(f"recording {recording} is still open: end it instead")
            try:
                doc = json.loads(path.read_text())
            except (OSError, ValueError) as err:
                raise SessionFileError(f"{path}: cannot update ({err})") from err
            doc["status"] = status
            _write_json_atomic(path, doc)
            summary = self.metadata.get("delivery")
            if summary is not None:
                trials = [{**t, "status": status} if t["recording"] == recording else t
                          for t in summary["trials"]]  # fmt: skip
                self.update_metadata({"delivery": {**summary, "trials": trials}})

    # -- internals --------------------------------------------------------------------------

    def _open_trial(self, action: str) -> _TrialFiles:
        self._check_open()
        if self._trial is None:
            raise SessionFileError(f"{action}: no trial is open (begin_trial first)")
        return self._trial

    def _first_frame(self, trial: _TrialFiles, frame: Frame, shape: tuple[int, int]) -> None:
        trial.shape = shape
        geometry = {
            "height_px": shape[0], "width_px": shape[1],
            "mm_per_px_x": float(frame.mm_per_px_x), "mm_per_px_y": float(frame.mm_per_px_y),
        }  # fmt: skip
        settings = {k: float(v) for k, v in frame.settings.items()}
        trial.doc.update(geometry, settings=settings)
        if trial.doc["start_host_ns"] is None:
            trial.doc["start_host_ns"] = frame.host_time_ns
        _write_json_atomic(trial.folder / "trial.json", trial.doc)
        missing = {k: v for k, v in (("geometry", geometry), ("probe", settings))
                   if self.metadata.get(k) is None}  # fmt: skip
        if missing:
            self.metadata.update(missing)
            self._write_session(state="recording", complete=False)

    def _start_chunk(self, trial: _TrialFiles, host_ns: int) -> None:
        if trial.chunk_start_ns is None:
            trial.chunk_start_ns = host_ns

    def _maybe_flush(self, trial: _TrialFiles, host_ns: int) -> None:
        start = trial.chunk_start_ns
        if start is not None and host_ns - start >= self.chunk_ns:
            trial.flush()


# -- reading ------------------------------------------------------------------------------


def _complete_rows(path: Path, header: str, n_columns: int) -> list[list[str]]:
    """The rows of a CSV up to the first one that is torn or does not parse."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return []
    except OSError as err:
        raise SessionFileError(f"{path}: cannot read ({err.strerror})") from err
    lines = data.split(b"\n")[:-1]  # the part after the last newline is torn (or empty)
    if not lines:
        return []
    if lines[0].decode("ascii", "replace") != header:
        raise SessionFileError(f"{path}: not a session file (header {lines[0][:80]!r})")
    rows = []
    for raw in lines[1:]:
        try:
            cells = raw.decode("ascii").split(",")
            if len(cells) != n_columns:
                break
            # Every cell is a finite number; a torn or zeroed line is not (nor "nan", "inf").
            if not all(math.isfinite(float(c)) for c in cells):
                break
        except (UnicodeDecodeError, ValueError):
            break
        rows.append(cells)
    return rows


def _to_host_s(
    device_s: FloatArray, host_s: FloatArray, clock_map: dict[str, float] | None = None
) -> FloatArray:
    """Device times on the host clock: through the map that cut the trial when trial.json has
    it (never after the arrival, as the recorder had it), else fitted to the lower envelope of
    the delay (`ClockAligner`).

    Over less than two alignment blocks (a trial cut very short) the drift cannot be
    estimated: the smallest delay seen is used as the offset.
    """
    if len(device_s) == 0:
        return np.zeros(0)
    if clock_map is not None:
        return np.minimum(host_from_map(device_s, clock_map), host_s)
    aligner = ClockAligner(block_s=0.5, window_blocks=None)
    aligner.add_many(device_s, host_s)
    if aligner.ready:
        return aligner.to_host(device_s)
    return np.asarray(device_s + float(np.min(host_s - device_s)))


@dataclass
class TrialRecording:
    """One recording of one trial, read back; a `firmware_py.estimation.recording.Recording`.

    `t_s` are frame times in seconds since the trial's recording began (on the host clock,
    after clock alignment; `start_host_s` is that beginning, so `start_host_s + t_s` puts the
    trials of a session on one clock, rests included), `angle_deg` goniometer channel 0
    resampled to them, `target_deg` what the screen showed then. Only frames inside the
    goniometer's span are included (a frame before the first or after the last goniometer
    sample has no reference angle).
    """

    name: str
    index: int
    recording: int
    status: str  # "complete" | "incomplete" | "redone" | "aborted"
    folder: Path
    start_host_s: float  # when the trial began on the host clock (t_s counts from here)
    target: TrialTarget
    shape: tuple[int, int]  # (height, width); (0, 0) when no frame was written
    mm_per_px: tuple[float, float]
    settings: dict[str, float]
    t_s: FloatArray
    angle_deg: FloatArray
    target_deg: FloatArray
    frame_rows: npt.NDArray[np.int64]  # which stored frames the recording uses
    frame_seq: npt.NDArray[np.int64]
    angles: FloatArray = field(repr=False)  # (m, 3): time since start (s), channel 0, channel 1
    # What the trial should have received and did (trial.json's `delivery`; counted from the
    # files for sessions recorded without one): `delivery.lossy` trials are not trained on.
    delivery: TrialDelivery | None = field(default=None, repr=False)

    @property
    def lossy(self) -> bool:
        return self.delivery is not None and self.delivery.lossy

    @property
    def period_s(self) -> float:
        return self.target.period_s

    @property
    def n_frames(self) -> int:
        return len(self.t_s)

    def frames(self) -> Iterator[GreyImage]:
        if self.n_frames == 0:
            return
        h, w = self.shape
        stored = np.memmap(self.folder / "frames.bin", dtype=np.uint8, mode="r")
        images = stored[: (stored.size // (h * w)) * h * w].reshape(-1, h, w)
        for row in self.frame_rows.tolist():
            yield np.array(images[row])


@dataclass
class SessionData:
    path: Path
    metadata: dict[str, Any]
    complete: bool
    trials: list[TrialRecording]

    def complete_trials(self) -> list[TrialRecording]:
        return [t for t in self.trials if t.status == "complete"]


def _is_number(value: object) -> bool:
    """A finite JSON number (not true or false)."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _whole(value: object, what: str) -> int:
    """A whole number >= 0, as the writer stores counts, sizes and host nanoseconds."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{what} is {value!r}, not a whole number >= 0")
    return value


def _size(value: object, what: str) -> float:
    """A finite number > 0 (a period, a pixel size)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < math.inf:
        raise ValueError(f"{what} is {value!r}, not a number > 0")
    return float(value)


def _read_json(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise SessionFileError(f"{path.parent}: not a session folder (no {path.name})") from None
    except (OSError, ValueError, RecursionError) as err:  # RecursionError: nested past the stack
        raise SessionFileError(f"{path}: cannot read ({err})") from err
    if not isinstance(doc, dict):
        raise SessionFileError(f"{path}: not a session file")
    return doc


def open_session(path: Path | str) -> SessionData:
    """Read a session folder, complete or cut short by a crash.

    A killed writer's temporaries (of session.json or a trial.json, hal.atomic_file) are
    removed on the way, when their writer is certainly gone.
    """
    root = Path(path)
    doc = _read_json(root / "session.json")
    remove_stale_temporaries(root)
    if doc.get("format") != FORMAT:
        raise SessionFileError(f"{root}: not a sonojoint session (format {doc.get('format')!r})")
    version = doc.get("version")
    if not isinstance(version, int) or version > VERSION:
        raise SessionFileError(
            f"{root}: session format version {version}, this sonojoint reads up to {VERSION}: "
            "update sonojoint"
        )
    complete = doc.get("state") == "closed" and bool(doc.get("complete"))
    # A folder without trial.json is a trial that crashed as it began: it holds nothing.
    folders = sorted(root.glob("trial-[0-9][0-9][0-9]"))
    trials = [_read_trial(f) for f in folders if (f / "trial.json").is_file()]
    metadata = doc.get("metadata") or {}
    if not isinstance(metadata, dict):
        raise SessionFileError(f"{root / 'session.json'}: metadata is not a JSON object")
    return SessionData(root, metadata, complete, trials)


def _read_trial(folder: Path) -> TrialRecording:
    remove_stale_temporaries(folder)
    doc = _read_json(folder / "trial.json")
    try:
        t = doc["target"]
        if not isinstance(t, dict):
            raise TypeError("target is not an object")
        amplitudes = np.asarray(t["cycle_amplitudes_deg"], dtype=np.float64)
        if amplitudes.ndim != 1 or not len(amplitudes) or not np.isfinite(amplitudes).all():
            raise ValueError("target cycle_amplitudes_deg is not a list of numbers")
        target = TrialTarget(
            _whole(doc["index"], "index"),
            amplitudes,
            _size(t["period_s"], "target period_s"),
            _whole(t["drop_first"], "target drop_first"),
            _whole(t["drop_last"], "target drop_last"),
        )
        status = str(doc["status"])
        start_ns = doc["start_host_ns"]
        if start_ns is not None:
            start_ns = _whole(start_ns, "start_host_ns")
        h, w = (_whole(doc[k] or 0, k) for k in ("height_px", "width_px"))
        mm = tuple(
            math.nan if doc.get(k) is None else _size(doc[k], k)
            for k in ("mm_per_px_x", "mm_per_px_y")
        )
        settings = doc.get("settings") or {}
        if not isinstance(settings, dict) or not all(_is_number(v) for v in settings.values()):
            raise ValueError("settings is not an object of numbers")
        recording = _whole(doc.get("recording", 0), "recording")
        name = doc.get("name") or folder.name
        if not isinstance(name, str):
            raise TypeError(f"name is {name!r}")
    except (KeyError, TypeError, ValueError, OverflowError) as err:
        raise SessionFileError(f"{folder / 'trial.json'}: malformed ({err})") from err
    if status not in END_STATUSES:
        status = "incomplete"  # never ended: the recording process died mid-trial
    frames = _complete_rows(folder / "frames.csv", FRAMES_HEADER, 4)
    if h * w:
        # A missing frames.bin holds no frame: like a trial cut short before its first chunk.
        pixels = folder / "frames.bin"
        stored = pixels.stat().st_size // (h * w) if pixels.is_file() else 0
        frames = frames[:stored]
    else:
        frames = []
    angles = _complete_rows(folder / "goniometer.csv", ANGLES_HEADER, 8)
    f = np.asarray(frames, dtype=np.float64).reshape(-1, 4)
    a = np.asarray(angles, dtype=np.float64).reshape(-1, 8)
    start_s = start_ns * 1e-9 if start_ns is not None else 0.0
    maps = _clock_maps(folder, doc)
    frame_t = _to_host_s(f[:, 2], f[:, 3] * 1e-9, maps.get("probe")) - start_s
    angle_t = _to_host_s(a[:, 1], a[:, 2] * 1e-9, maps.get("goniometer")) - start_s
    if len(angle_t) >= 2:
        inside = (frame_t >= angle_t[0]) & (frame_t <= angle_t[-1])
    else:
        inside = np.zeros(len(frame_t), dtype=bool)
    t_s = frame_t[inside]
    angle_deg = np.interp(t_s, angle_t, a[:, 3]) if len(t_s) else np.zeros(0)
    delivery = _delivery(folder, doc, status, target, f, a, frame_t, angle_t)
    return TrialRecording(
        name=name, index=target.index,
        recording=recording, status=status, folder=folder,
        start_host_s=start_s, target=target,
        shape=(h, w), mm_per_px=(mm[0], mm[1]), settings=dict(settings),
        t_s=t_s, angle_deg=angle_deg, target_deg=target.target_deg(t_s),
        frame_rows=np.flatnonzero(inside).astype(np.int64),
        frame_seq=f[inside, 1].astype(np.int64),
        angles=np.column_stack([angle_t, a[:, 3], a[:, 4]]) if len(a) else np.zeros((0, 3)),
        delivery=delivery,
    )  # fmt: skip


def _clock_maps(folder: Path, doc: dict[str, Any]) -> dict[str, dict[str, float]]:
    stored = doc.get("clock_map")
    if stored is None:
        return {}
    try:
        return {
            k: {n: float(stored[k][n]) for n in ("device_ref_s", "offset_s", "drift_ppm")}
            for k in ("probe", "goniometer")
        }
    except (KeyError, TypeError, ValueError) as err:
        raise SessionFileError(f"{folder / 'trial.json'}: malformed clock_map ({err})") from err


def _delivery(
    folder: Path, doc: dict[str, Any], status: str, target: TrialTarget, frames: FloatArray,
    angles: FloatArray, frame_t: FloatArray, angle_t: FloatArray,
) -> TrialDelivery:  # fmt: skip
    """The recorder's account from trial.json, or one counted from the rows (older sessions,
    and trials written without a recorder). A trial that did not run its course is counted
    over what it holds."""
    stored = doc.get("delivery")
    if isinstance(stored, dict):
        try:
            return TrialDelivery.from_dict(stored)
        except (KeyError, TypeError, ValueError) as err:
            raise SessionFileError(f"{folder / 'trial.json'}: malformed delivery ({err})") from err
    if status == "complete":
        duration = target.duration_s
    else:
        duration = float(max([0.0, *frame_t[-1:].tolist(), *angle_t[-1:].tolist()]))
    return from_rows(duration, {
        "probe": (frames[:, 1].astype(np.int64), frames[:, 2], frame_t),
        "goniometer": (angles[:, 0].astype(np.int64), angles[:, 1], angle_t),
    })  # fmt: skip
