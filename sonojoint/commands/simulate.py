"""`sonojoint simulate OUTDIR`: write simulated trials in the import format of `evaluate`.

A folder holds one session: trials of two runs side by side (a new trial1 beside an old trial2)
would be read as one session, so an OUTDIR that already holds trial files is refused. Each
trial is written under temporary names and renamed into place when complete, so an interrupted
run never leaves a cut-off video or a CSV without its video under a final name.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path
from typing import Any

import cv2

from hal.atomic_file import replaced_atomically
from hal.errors import InputError

from ..arguments import natural_int, positive_int
from ..outputs import check_output_folder, writing
from ..progress import ProgressBar
from ..simulation import SimRecording, simulated_session

MIN_SIZE_PX = 64
# Measured at 2048 px: 1.6 GB resident and about 0.04 s a frame (12 s before the first frame);
# memory grows with the square of the side, so a larger frame only ends in swapping or an OOM.
MAX_SIZE_PX = 2048
# What this command writes, and what an earlier (possibly interrupted) run left behind.
TRIAL_PATTERNS = ("trial*.avi", "trial*.csv", ".trial*")


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="write simulated trials as video + CSV",
        description=(
            "Simulate a participant following the paper's target and write each trial as "
            "OUTDIR/trialN.avi (lossless-ish MJPG, grey frames) with trialN.csv "
            "(frame,time_s,angle_deg,true_angle_deg): the import format of `sonojoint evaluate`. "
            "OUTDIR may be new or an existing folder without trial files (other files are left "
            "alone); one that already holds trial*.avi, trial*.csv or hidden .trial* files "
            "from an earlier run is refused, and nothing is written, so two sessions never mix. "
            "Each trial is written under hidden temporary names and renamed when complete: an "
            "interrupted run leaves only its complete trials."
        ),
    )
    p.add_argument("outdir", type=Path, metavar="OUTDIR")
    p.add_argument("--trials", type=positive_int, default=5, help="number of trials (default 5)")
    p.add_argument("--seed", type=natural_int, default=0, help="participant and phantom seed")
    p.add_argument(
        "--cycles", type=positive_int, default=18, help="target cycles per trial (default 18)"
    )
    p.add_argument(
        "--size",
        type=int,
        default=512,
        help=f"frame side in px, {MIN_SIZE_PX}..{MAX_SIZE_PX} (default 512)",
    )
    p.set_defaults(run=run)


def check_no_earlier_trials(outdir: Path) -> None:
    """Refuse an OUTDIR that holds trial files already: a new run would mix with them."""
    if not outdir.is_dir():
        return
    found = sorted({p.name for pattern in TRIAL_PATTERNS for p in outdir.glob(pattern)})
    if found:
        shown = ", ".join(found[:3]) + (f" and {len(found) - 3} more" if len(found) > 3 else "")
        raise InputError(
            f"OUTDIR {outdir}: holds trial files from an earlier run ({shown}); "
            "give a new or empty folder, or remove them"
        )


def write_trial(recording: SimRecording, outdir: Path, size_px: int, progress: ProgressBar) -> Path:
    """Write `recording` as `<name>.avi` + `<name>.csv` in `outdir`; returns the video's path.

    Both files are written under hidden temporary names (hal.atomic_file) and renamed when
    both are complete, the CSV first, so a video under its final name always has its CSV.
    """
    video = outdir / f"{recording.name}.avi"
    table = video.with_suffix(".csv")
    try:
        with replaced_atomically(video) as video_part, replaced_atomically(table) as table_part:
            _write_video(recording, video_part, size_px, progress)
            _write_csv(recording, table_part)
    except BaseException:  # Ctrl-C too
        if not video.exists():
            # Stopped between the two renames. The CSV is ours: OUTDIR held no trial files.
            table.unlink(missing_ok=True)
        raise
    return video


def _write_video(recording: SimRecording, path: Path, size_px: int, progress: ProgressBar) -> None:
    fps = recording.participant.config.frame_rate_hz
    fourcc = cv2.VideoWriter.fourcc(*"MJPG")
    writer = cv2.VideoWriter(str(path), fourcc, fps, (size_px, size_px))
    if not writer.isOpened():
        raise InputError(f"{path}: OpenCV cannot write an MJPG video here")
    try:
        for frame in recording.frames():
            writer.write(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
            progress(1)
    finally:
        writer.release()  # closes the file, so that it can be renamed or removed


def _write_csv(recording: SimRecording, path: Path) -> None:
    with path.open("w", newline="") as handle:
        out = csv.writer(handle)
        out.writerow(["frame", "time_s", "angle_deg", "true_angle_deg"])
        for i in range(recording.n_frames):
            out.writerow(
                [
                    i,
                    f"{recording.t_s[i]:.6f}",
                    f"{recording.angle_deg[i]:.4f}",
                    f"{recording.true_angle_deg[i]:.4f}",
                ]
            )


def run(args: argparse.Namespace) -> int:
    if not MIN_SIZE_PX <= args.size <= MAX_SIZE_PX:
        raise InputError(f"--size must be {MIN_SIZE_PX}..{MAX_SIZE_PX} px, got {args.size}")
    check_output_folder(args.outdir, "OUTDIR")
    check_no_earlier_trials(args.outdir)
    args.outdir.mkdir(parents=True, exist_ok=True)
    session = simulated_session(args.trials, args.seed, args.cycles, args.size)
    total = sum(r.n_frames for r in session)
    with ProgressBar(total, "simulate") as progress, writing(args.outdir, "OUTDIR"):
        for recording in session:
            video = write_trial(recording, args.outdir, args.size, progress)
            print(f"wrote {video} and {video.with_suffix('.csv').name}")
    return 0
