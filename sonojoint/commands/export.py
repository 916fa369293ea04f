"""`sonojoint export SESSION OUTDIR`: a session's complete trials as clips `evaluate` reads."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from firmware_py.calibration.session_file import TrialRecording, open_session
from hal.errors import InputError

from ..clip_files import check_no_clips, write_clip
from ..outputs import check_output_folder, writing

HELP = """\
Writes each complete trial of the session folder SESSION (made by `sonojoint record`) as
OUTDIR/<name>.mkv, lossless FFV1 grey frames, with OUTDIR/<name>.csv: one row per frame,
`frame,time_s,angle_deg,target_deg,trial_time_s`: the time on one clock for the whole session
(seconds since its first recording began, so `evaluate --calibrate` sees the rests between
trials as the pauses they were), the goniometer resampled to the frame, the on-screen target,
and the time since the trial began. That is the import format of `sonojoint evaluate`:

  sonojoint export out/session out/clips
  sonojoint evaluate out/clips/trial1.mkv out/clips/trial2.mkv --calibrate 1

Trials that were redone, aborted or cut short by a crash are left out unless --all is given
(their clips then carry the status in the name, e.g. trial2.incomplete.mkv). OUTDIR must be new
or hold no clips, and not lie inside SESSION; each clip appears under its names only when
complete, so an interrupted export leaves only complete clips (a killed one's hidden
temporaries are removed by the next export into OUTDIR; a folder another export is still
writing into is refused).
"""

FOURCC = "FFV1"  # lossless, and OpenCV (its bundled FFmpeg) writes and reads it back exactly
SUFFIX = ".mkv"


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "export",
        help="write a recorded session's trials as video + CSV (the evaluate import format)",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("session", type=Path, metavar="SESSION", help="a session folder")
    p.add_argument("outdir", type=Path, metavar="OUTDIR", help="where to write the clips")
    p.add_argument("--all", action="store_true", help="also trials that are not complete")
    p.set_defaults(run=run)


def _stem(trial: TrialRecording) -> str:
    return trial.name if trial.status == "complete" else f"{trial.name}.{trial.status}"


def export_trial(trial: TrialRecording, outdir: Path, session_start_s: float) -> Path:
    """Write one trial as `<stem>.mkv` + `<stem>.csv`; returns the video's path.

    `time_s` is on the session's clock (0 when `session_start_s`, the first recording's start,
    on the host clock): trial times restart at 0, and the stream protocol must see the rest
    between two trials as a pause (it re-acquires its points after one), not as time running
    backwards.
    """
    if trial.n_frames < 2:
        raise InputError(f"{trial.folder}: {trial.name} has {trial.n_frames} usable frames")
    step_s = float(np.median(np.diff(trial.t_s)))
    if not step_s > 0:  # a damaged frames.csv: repeated or backward times
        raise InputError(f"{trial.folder}: {trial.name}'s frame times do not increase")
    fps = 1.0 / step_s
    video = outdir / f"{_stem(trial)}{SUFFIX}"
    offset = trial.start_host_s - session_start_s
    columns = zip(trial.t_s, trial.angle_deg, trial.target_deg, strict=True)
    rows = (
        [i, f"{float(t) + offset:.6f}", f"{a:.4f}", f"{g:.4f}", f"{t:.6f}"]
        for i, (t, a, g) in enumerate(columns)
    )
    header = ("frame", "time_s", "angle_deg", "target_deg", "trial_time_s")
    write_clip(video, FOURCC, fps, trial.frames(), header, rows)
    return video


def run(args: argparse.Namespace) -> int:
    session = open_session(args.session)
    trials = session.trials if args.all else session.complete_trials()
    if not trials:
        raise InputError(
            f"{args.session}: no complete trial to export"
            + (" (use --all for the others)" if session.trials else "")
        )
    check_output_folder(args.outdir, "OUTDIR")
    outdir, folder = args.outdir.resolve(), args.session.resolve()
    if outdir == folder or folder in outdir.parents:
        raise InputError(f"OUTDIR {args.outdir}: is inside the session {args.session}")
    check_no_clips(args.outdir, SUFFIX)
    for trial in trials:  # before any is written: a trial that cannot be leaves no others
        if trial.n_frames < 2:
            raise InputError(f"{trial.folder}: {trial.name} has {trial.n_frames} usable frames")
    args.outdir.mkdir(parents=True, exist_ok=True)
    session_start_s = min(t.start_host_s for t in session.trials)
    with writing(args.outdir, "OUTDIR"):
        for trial in trials:
            video = export_trial(trial, args.outdir, session_start_s)
            print(f"wrote {video} and {video.with_suffix('.csv').name} ({trial.n_frames} frames)")
    if not session.complete:
        print(f"note: {args.session} is an incomplete session (interrupted or crashed)")
    return 0
