"""`sonojoint simulate OUTDIR`: write simulated trials in the import format of `evaluate`.

An OUTDIR that already holds clips is refused, and each trial appears under its names only when
complete (sonojoint/clip_files.py).
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from hal.errors import InputError
from hal.types import GreyImage

from ..arguments import natural_int, positive_int
from ..clip_files import check_no_clips, write_clip
from ..outputs import check_output_folder, writing
from ..progress import ProgressBar
from ..simulation import SimRecording, simulated_session

MIN_SIZE_PX = 64
# Measured at 2048 px: 1.6 GB resident and about 0.04 s a frame (12 s before the first frame);
# memory grows with the square of the side, so a larger frame only ends in swapping or an OOM.
MAX_SIZE_PX = 2048


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="write simulated trials as video + CSV",
        description=(
            "Simulate a participant following the paper's target and write each trial as "
            "OUTDIR/trialN.avi (lossless-ish MJPG, grey frames) with trialN.csv "
            "(frame,time_s,angle_deg,true_angle_deg): the import format of `sonojoint evaluate`. "
            "OUTDIR may be new or an existing folder without clips (other files are left "
            "alone); one that already holds .avi or .csv files or hidden .trial* files "
            "from an earlier run is refused, and nothing is written, so two sessions never mix. "
            "Each trial is written under hidden temporary names and renamed when complete: an "
            "interrupted run leaves only its complete trials, and the temporaries of a run that "
            "was killed are removed by the next one (one that is still writing is refused)."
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


def write_trial(recording: SimRecording, outdir: Path, progress: ProgressBar) -> Path:
    """Write `recording` as `<name>.avi` + `<name>.csv` in `outdir`; returns the video's path."""

    def frames() -> Iterator[GreyImage]:
        for frame in recording.frames():
            yield frame
            progress(1)

    video = outdir / f"{recording.name}.avi"
    rows = (
        [i, f"{t:.6f}", f"{a:.4f}", f"{true:.4f}"]
        for i, (t, a, true) in enumerate(
            zip(recording.t_s, recording.angle_deg, recording.true_angle_deg, strict=True)
        )
    )
    fps = recording.participant.config.frame_rate_hz
    header = ("frame", "time_s", "angle_deg", "true_angle_deg")
    write_clip(video, "MJPG", fps, frames(), header, rows, colour=True)
    return video


def run(args: argparse.Namespace) -> int:
    if not MIN_SIZE_PX <= args.size <= MAX_SIZE_PX:
        raise InputError(f"--size must be {MIN_SIZE_PX}..{MAX_SIZE_PX} px, got {args.size}")
    check_output_folder(args.outdir, "OUTDIR")
    check_no_clips(args.outdir, ".avi")
    args.outdir.mkdir(parents=True, exist_ok=True)
    session = simulated_session(args.trials, args.seed, args.cycles, args.size)
    total = sum(r.n_frames for r in session)
    with ProgressBar(total, "simulate") as progress, writing(args.outdir, "OUTDIR"):
        for recording in session:
            video = write_trial(recording, args.outdir, progress)
            print(f"wrote {video} and {video.with_suffix('.csv').name}")
    return 0
