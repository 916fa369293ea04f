"""`sonojoint simulate OUTDIR`: write simulated trials in the import format of `evaluate`."""

from __future__ import annotations

import argparse
import csv
from pathlib import Path
from typing import Any

import cv2

from hal.errors import InputError

from ..arguments import natural_int, positive_int
from ..outputs import check_output_folder
from ..progress import ProgressBar
from ..simulation import simulated_session


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="write simulated trials as video + CSV",
        description=(
            "Simulate a participant following the paper's target and write each trial as "
            "OUTDIR/trialN.avi (lossless-ish MJPG, grey frames) with trialN.csv "
            "(frame,time_s,angle_deg,true_angle_deg): the import format of `sonojoint evaluate`."
        ),
    )
    p.add_argument("outdir", type=Path, metavar="OUTDIR")
    p.add_argument("--trials", type=positive_int, default=5, help="number of trials (default 5)")
    p.add_argument("--seed", type=natural_int, default=0, help="participant and phantom seed")
    p.add_argument(
        "--cycles", type=positive_int, default=18, help="target cycles per trial (default 18)"
    )
    p.add_argument("--size", type=int, default=512, help="frame side in px (default 512)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.size < 64:
        raise InputError("--size must be >= 64")
    check_output_folder(args.outdir, "OUTDIR")
    args.outdir.mkdir(parents=True, exist_ok=True)
    session = simulated_session(args.trials, args.seed, args.cycles, args.size)
    total = sum(r.n_frames for r in session)
    with ProgressBar(total, "simulate") as progress:
        for recording in session:
            video = args.outdir / f"{recording.name}.avi"
            fps = recording.participant.config.frame_rate_hz
            size = (args.size, args.size)
            writer = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"MJPG"), fps, size)
            if not writer.isOpened():
                raise InputError(f"{video}: OpenCV cannot write an MJPG video here")
            for frame in recording.frames():
                writer.write(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
                progress(1)
            writer.release()
            with video.with_suffix(".csv").open("w", newline="") as handle:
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
            print(f"wrote {video} and {video.with_suffix('.csv').name}")
    return 0
