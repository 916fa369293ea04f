"""Video clips with their joint angles: the import format of `sonojoint evaluate`.

A clip is a video file that OpenCV can read, beside a `<stem>.csv` with at least `time_s` and
`angle_deg`:

- with a `frame` column, the CSV has one row per video frame (frame times are its `time_s`);
- without one, it is a goniometer log on its own clock (for example 1000 Hz), resampled here to
  the frame times, which come from `<stem>.frames.csv` (`frame,time_s`) or else from the video's
  frame rate, starting at the log's first time.

Frames are decoded lazily, turned to grey and cropped to the region of interest, so that a long
clip never has to fit in memory.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from hal.errors import InputError
from hal.read_ahead import read_ahead
from hal.types import GreyImage

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Roi:
    """A rectangle in pixels: left x, top y, width, height."""

    x: int
    y: int
    width: int
    height: int

    @classmethod
    def parse(cls, text: str) -> Roi:
        """Parse `X,Y,W,H` as given on the command line."""
        parts = text.split(",")
        try:
            x, y, w, h = (int(p) for p in parts)
        except ValueError:
            raise InputError(f"expected X,Y,W,H in whole pixels, got {text!r}") from None
        if x < 0 or y < 0 or w <= 0 or h <= 0:
            raise InputError(f"{text!r}: X and Y must be >= 0, W and H > 0")
        return cls(x, y, w, h)

    def check_inside(self, width: int, height: int, what: str) -> None:
        if self.x + self.width > width or self.y + self.height > height:
            raise InputError(
                f"ROI {self.x},{self.y},{self.width},{self.height} lies outside the "
                f"{width}x{height} frames of {what}"
            )


def to_grey(image: npt.NDArray[np.uint8]) -> GreyImage:
    """8-bit grey from whatever OpenCV decoded (grey, BGR or BGRA)."""
    if image.ndim == 2:
        return image
    code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
    return np.asarray(cv2.cvtColor(image, code), dtype=np.uint8)


@dataclass(frozen=True)
class Clip:
    """One recording: frame times, the angle at each frame, and lazily decoded frames."""

    name: str
    video_path: Path
    t_s: FloatArray
    angle_deg: FloatArray
    frame_size: tuple[int, int]  # (width, height) after the ROI
    fps: float
    roi: Roi | None = None

    @property
    def n_frames(self) -> int:
        return len(self.t_s)

    def frames(self) -> Iterator[GreyImage]:
        """Decode the frames in order: grey, cropped to the ROI, exactly `n_frames` of them.

        They are decoded a few frames ahead in a background thread (`hal.read_ahead`).
        """
        return read_ahead(self._decode())

    def _decode(self) -> Iterator[GreyImage]:
        capture = _capture(self.video_path)
        if not capture.isOpened():
            raise InputError(f"{self.video_path}: OpenCV cannot open this video")
        try:
            for index in range(self.n_frames):
                ok, image = capture.read()
                if not ok:
                    raise InputError(
                        f"{self.video_path}: the video ended after {index} frames but its CSV "
                        f"has {self.n_frames} rows"
                    )
                grey = to_grey(np.asarray(image, dtype=np.uint8))
                if self.roi is not None:
                    r = self.roi
                    grey = grey[r.y : r.y + r.height, r.x : r.x + r.width]
                yield np.ascontiguousarray(grey)
        finally:
            capture.release()


def _read_columns(
    path: Path, needed: tuple[str, ...], optional: tuple[str, ...] = ()
) -> dict[str, FloatArray]:
    """The columns `needed`, and those of `optional` that the header has, as numbers.

    Only these are parsed: any other column (a note, a torque channel) is left alone, so a
    text value there cannot refuse the clip.
    """
    try:
        # "utf-8-sig" drops the byte-order mark that Excel writes, which would otherwise stick
        # to the first column's name ("\ufeffframe") and hide that column.
        with path.open(newline="", encoding="utf-8-sig") as handle:
            reader = csv.DictReader(handle)
            header = reader.fieldnames or []
            missing = [name for name in needed if name not in header]
            if missing:
                raise InputError(
                    f"{path}: missing column(s) {', '.join(missing)} (has: {', '.join(header)})"
                )
            used = [*needed, *(name for name in optional if name in header)]
            columns: dict[str, list[float]] = {name: [] for name in used}
            for line, row in enumerate(reader, start=2):
                for name in used:
                    value = row.get(name)
                    try:
                        columns[name].append(float(value) if value not in (None, "") else math.nan)
                    except ValueError:
                        raise InputError(
                            f"{path}:{line}: {name}={value!r} is not a number"
                        ) from None
    except UnicodeDecodeError:
        raise InputError(f"{path} is not a UTF-8 text CSV (save it as CSV UTF-8)") from None
    except csv.Error as err:
        raise InputError(f"{path}: not a readable CSV ({err})") from None
    except OSError as err:
        raise InputError(f"{path}: cannot read ({err.strerror})") from None
    arrays = {name: np.asarray(values, dtype=np.float64) for name, values in columns.items()}
    for name in used:
        if len(arrays[name]) == 0:
            raise InputError(f"{path}: no data rows")
        if not np.all(np.isfinite(arrays[name])):
            raise InputError(f"{path}: column {name} has empty or non-numeric values")
    return arrays


def opencv_name(path: Path) -> str:
    """The path as OpenCV must be given it, or an InputError if OpenCV cannot take it.

    OpenCV converts the name to UTF-8 and crashes the process (a segfault, nothing printed)
    when it cannot: a name whose bytes are not UTF-8 comes to Python with surrogate escapes.
    Under a non-UTF-8 locale (LC_ALL=C) even a valid UTF-8 name does, so OpenCV is given the
    name decoded from its bytes rather than `str(path)`; the bytes are then the same on disk.
    """
    try:
        return os.fsencode(path).decode("utf-8")
    except UnicodeError:
        # The bad bytes escaped ("lat\\udce9n1.mp4"), so that printing the message cannot fail.
        shown = str(path).encode("utf-8", "backslashreplace").decode("utf-8")
        raise InputError(
            f"{shown}: its name is not valid UTF-8; OpenCV cannot open it: rename the file"
        ) from None


def _capture(path: Path) -> cv2.VideoCapture:
    """The video opened for decoding on one thread.

    The frames are decoded in a thread of their own beside the tracking (`read_ahead`), so
    FFmpeg's own decoding threads would only compete with OpenCV's LK for the cores: at 512 px,
    `evaluate`'s stream ran about 3 % faster with one (156-161 against 153-157 frames/s, five
    runs each, alternating, 2026-12-17).
    """
    return cv2.VideoCapture(opencv_name(path), cv2.CAP_ANY, [cv2.CAP_PROP_N_THREADS, 1])


def _probe_video(path: Path) -> tuple[int, int, int, float]:
    """(width, height, frame count, fps) as the container reports them."""
    if not path.is_file():
        raise InputError(f"{path}: no such video file")
    capture = _capture(path)
    try:
        if not capture.isOpened():
            raise InputError(f"{path}: OpenCV cannot open this video")
        ok, image = capture.read()
        if not ok:
            raise InputError(f"{path}: the video has no readable frame")
        height, width = image.shape[:2]
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = float(capture.get(cv2.CAP_PROP_FPS))
    finally:
        capture.release()
    return width, height, count, fps


def open_clip(video_path: Path | str, roi: Roi | None = None) -> Clip:
    """Check a clip's files and read its angles; frames are decoded later by `Clip.frames`."""
    video = Path(video_path)
    width, height, count, fps = _probe_video(video)
    if roi is not None:
        roi.check_inside(width, height, str(video))
        size = (roi.width, roi.height)
    else:
        size = (width, height)
    csv_path = video.with_suffix(".csv")
    if not csv_path.is_file():
        raise InputError(f"{video}: no angle file {csv_path.name} beside it")
    columns = _read_columns(csv_path, ("time_s", "angle_deg"), optional=("frame",))

    if "frame" in columns:
        t_s, angle_deg = columns["time_s"], columns["angle_deg"]
        expected = np.arange(len(t_s))
        if not np.array_equal(columns["frame"], expected):
            raise InputError(
                f"{csv_path}: the frame column must count 0, 1, 2, ... one row a frame"
            )
    else:
        t_s = _frame_times(video, count, fps, start_s=float(columns["time_s"][0]))
        angle_deg = resample_log(columns["time_s"], columns["angle_deg"], t_s, csv_path)

    if count > 0 and count != len(t_s):
        # Times from the frame rate always match the count, so they come from one of the CSVs.
        times_csv = csv_path if "frame" in columns else video.with_suffix(".frames.csv")
        raise InputError(
            f"{video}: the video has {count} frames but {len(t_s)} frame times ({times_csv.name})"
        )
    if np.any(np.diff(t_s) <= 0):
        raise InputError(f"{csv_path}: time_s must increase from frame to frame")
    return Clip(video.stem, video, t_s, angle_deg, size, fps, roi)


def _frame_times(video: Path, count: int, fps: float, start_s: float) -> FloatArray:
    frames_csv = video.with_suffix(".frames.csv")
    if frames_csv.is_file():
        columns = _read_columns(frames_csv, ("frame", "time_s"))
        return columns["time_s"]
    if count <= 0 or not fps > 0:
        raise InputError(
            f"{video}: no {frames_csv.name} and the video reports no usable frame rate or count"
        )
    return start_s + np.arange(count, dtype=np.float64) / fps


def resample_log(
    log_t_s: FloatArray, log_angle_deg: FloatArray, frame_t_s: FloatArray, source: Path
) -> FloatArray:
    """Linear interpolation of a goniometer log at the frame times (which it must cover)."""
    if np.any(np.diff(log_t_s) <= 0):
        raise InputError(f"{source}: time_s must increase")
    if frame_t_s[0] < log_t_s[0] - 1e-9 or frame_t_s[-1] > log_t_s[-1] + 1e-9:
        raise InputError(
            f"{source}: the log covers {log_t_s[0]:.3f}..{log_t_s[-1]:.3f} s but the frames "
            f"run {frame_t_s[0]:.3f}..{frame_t_s[-1]:.3f} s"
        )
    return np.interp(frame_t_s, log_t_s, log_angle_deg)
