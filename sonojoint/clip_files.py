"""Clips written for `evaluate` (video + CSV), by `simulate` and `export`: whole or not at all.

A folder of clips is one session: clips of two runs side by side (a new trial1 beside an old
trial2) would be read as one, so a folder that already holds clips is refused. Each clip's two
files are written under hidden temporary names (hal.atomic_file) and renamed when both are
complete, the CSV first, so that a video under its final name always has its CSV, and an
interrupted run leaves only complete clips.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Sequence
from pathlib import Path

import cv2

from hal.atomic_file import parse_temporary, remove_stale_temporaries, replaced_atomically
from hal.errors import InputError
from hal.types import GreyImage
from hal.video import opencv_name


def clip_inputs(video: Path) -> list[Path]:
    """The files a clip is read from: the video, its CSV and its frame times (if present)."""
    return [video, video.with_suffix(".csv"), video.with_suffix(".frames.csv")]


def check_no_clips(outdir: Path, video_suffix: str) -> None:
    """Refuse an OUTDIR that holds clips already, or that another run is writing clips into.

    A killed run's temporaries are removed first (hal.atomic_file: only those whose writer is
    certainly gone); a live run's stay, and are a reason to refuse.
    """
    if not outdir.is_dir():
        return
    remove_stale_temporaries(outdir)
    live = [t for p in sorted(outdir.iterdir()) if (t := parse_temporary(p)) is not None]
    if live:
        raise InputError(
            f"OUTDIR {outdir}: a clip is being written there ({live[0].path.name}, by process "
            f"{live[0].pid}); give another folder, or remove it if no sonojoint run writes there"
        )
    found = sorted(
        p.name
        for p in outdir.iterdir()
        if p.suffix in (video_suffix, ".csv") or p.name.startswith(".trial")
    )
    if found:
        shown = ", ".join(found[:3]) + (f" and {len(found) - 3} more" if len(found) > 3 else "")
        raise InputError(
            f"OUTDIR {outdir}: holds clip files from an earlier run ({shown}); "
            "give a new or empty folder, or remove them"
        )


def write_clip(
    video: Path,
    fourcc: str,
    fps: float,
    frames: Iterable[GreyImage],
    header: Sequence[str],
    rows: Iterable[Sequence[object]],
    colour: bool = False,
) -> None:
    """`video` (grey frames, `fourcc`; stored as colour if `colour`) and
    `video.with_suffix(".csv")` (`header`, `rows`)."""
    table = video.with_suffix(".csv")
    try:
        with replaced_atomically(video) as video_part, replaced_atomically(table) as table_part:
            _write_video(video_part, fourcc, fps, frames, colour)
            with table_part.open("w", newline="") as handle:
                out = csv.writer(handle)
                out.writerow(header)
                out.writerows(rows)
    except BaseException:  # Ctrl-C too
        if not video.exists():
            # Stopped between the two renames. The CSV is ours: OUTDIR held no clips.
            table.unlink(missing_ok=True)
        raise


def _write_video(
    path: Path, fourcc: str, fps: float, frames: Iterable[GreyImage], colour: bool
) -> None:
    writer: cv2.VideoWriter | None = None
    try:
        for image in frames:
            if writer is None:  # the size comes with the first frame
                height, width = image.shape
                writer = cv2.VideoWriter(
                    opencv_name(path),
                    cv2.VideoWriter.fourcc(*fourcc),
                    fps,
                    (width, height),
                    isColor=colour,
                )
                if not writer.isOpened():
                    raise InputError(f"{path}: OpenCV cannot write {fourcc} video here")
            writer.write(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if colour else image)
    finally:
        if writer is not None:
            writer.release()  # closes the file, so that it can be renamed or removed
