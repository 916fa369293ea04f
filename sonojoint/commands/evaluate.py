"""`sonojoint evaluate`: run a protocol on recorded clips and report the accuracy."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np

from firmware_py.estimation.estimator import COMMON_SCALE_LAMBDA, PAPER_LAMBDA, EstimatorConfig
from firmware_py.estimation.field import FieldConfig
from firmware_py.estimation.filters import FilterConfig, FilterKind, delay_s
from firmware_py.estimation.model_file import SavedModel, save_model
from firmware_py.estimation.protocols import ProtocolResult, frame_rate_hz, stream, within_trial
from firmware_py.estimation.tracking import TrackerConfig
from hal.errors import InputError
from hal.video import open_clip

from ..arguments import parse_lambda, parse_roi, positive_float, positive_int
from ..clip_files import clip_inputs
from ..outputs import check_apart, check_each_once, check_output_file, check_output_folder, writing
from ..progress import ProgressBar
from ..report import result_table, write_figures, write_json

HELP = """\
A CLIP is a video OpenCV reads, beside <stem>.csv with time_s and angle_deg (one row per frame
with a `frame` column; otherwise a goniometer log resampled to the frame times from
<stem>.frames.csv or the video's frame rate).

--calibrate N: the clips are one stream; the first N calibrate, the rest are estimated
strictly causally, as the device would. --within-trial: the paper's protocol per clip (first
4/5 trains, last 1/5 validates; --period-s drops the first 2 and last movement cycle).
"""


def add_feature_arguments(p: argparse.ArgumentParser) -> None:
    """How points become features (`--[no-]relative-features`, `--[no-]clean`, `--features`,
    `--[no-]common-scale`), shared by evaluate and demo; `feature_options` turns them into
    EstimatorConfig fields."""
    p.add_argument(
        "--relative-features",
        action=argparse.BooleanOptionalAction,
        default=EstimatorConfig.relative_features,
        help="subtract the points' common translation each frame, so that probe slip and "
        "common tracking drift are not read as angle (default: on; --no-relative-features "
        "gives the paper's absolute coordinates; see docs/drift.md)",
    )
    p.add_argument(
        "--clean",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="clip each point's departure from a robust smooth displacement field, so that "
        "points sliding off their tissue stop pulling the angle (default: on)",
    )
    p.add_argument(
        "--features",
        choices=["points", "field"],
        default="points",
        help="points: every point's x and y (default); field: the fitted field's node "
        "displacements (worse on the real clips; docs/drift.md)",
    )
    p.add_argument(
        "--common-scale",
        action=argparse.BooleanOptionalAction,
        default=EstimatorConfig.common_scale,
        help="scale every feature by one pooled standard deviation, so that a point that "
        "barely moves cannot get a weight that turns its drift into degrees (default: on; "
        f"a fixed lambda then defaults to {COMMON_SCALE_LAMBDA:g}); --no-common-scale z-scores "
        f"each feature by its own, as the paper does (lambda {PAPER_LAMBDA:g}); docs/drift.md",
    )


def estimator_config(
    args: argparse.Namespace,
    max_corners: int,
    default_lam: float | Literal["auto"] | None = None,
    **fields: Any,
) -> EstimatorConfig:
    """`EstimatorConfig.for_session` with `--lam` (the command may have none): at most
    `max_corners` points, `fields` replacing any setting, and `default_lam` when `--lam` is
    not given (else the scale's own lambda)."""
    return EstimatorConfig.for_session(
        max_corners, getattr(args, "lam", None), default_lam, **fields
    )


def feature_options(args: argparse.Namespace) -> dict[str, Any]:
    """The EstimatorConfig fields that `add_feature_arguments` set."""
    field = FieldConfig() if args.clean or args.features == "field" else None
    return {
        "relative_features": args.relative_features,
        "features": args.features,
        "field": field,
        "common_scale": args.common_scale,
    }


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="evaluate the estimator on recorded clips",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("clips", nargs="+", type=Path, metavar="CLIP", help="video files, in order")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument(
        "--calibrate", type=int, metavar="N", help="stream protocol: N clips calibrate"
    )
    mode.add_argument("--within-trial", action="store_true", help="the paper's per-trial protocol")
    p.add_argument("--roi", type=parse_roi, help="crop X,Y,W,H (the B-mode region of a capture)")
    p.add_argument(
        "--lam",
        type=parse_lambda,
        default=None,
        help=f"ridge lambda, or 'auto' (h-block cross-validation, 4 s blocks and gaps, on the "
        f"calibration, or with --within-trial on each trial's training frames; the default "
        f"below where those are under 24 s); default {COMMON_SCALE_LAMBDA:g} on the common scale, "
        f"{PAPER_LAMBDA:g} (the paper's) with --no-common-scale",
    )
    p.add_argument(
        "--filter",
        choices=("none", "causal", "zerophase"),
        default=None,
        help="low-pass on features: stream default none (causal only), within-trial zerophase",
    )
    p.add_argument(
        "--cutoff-hz", type=positive_float, default=3.0, help="filter cutoff (default 3 Hz)"
    )
    p.add_argument(
        "--period-s",
        type=positive_float,
        help="movement period, for --within-trial's cycle trimming (default: none, no trimming)",
    )
    p.add_argument(
        "--max-points",
        type=positive_int,
        default=TrackerConfig.max_corners,
        help=f"points to track at most (default {TrackerConfig.max_corners})",
    )
    add_feature_arguments(p)
    p.add_argument(
        "--json",
        type=Path,
        metavar="FILE",
        help="write the results as JSON: per clip (frames, RMSE, R^2, a test clip's quality), "
        "overall, points, lambda, frames/s",
    )
    p.add_argument(
        "--report",
        type=Path,
        metavar="DIR",
        help="write PNG figures: angle over time (the test frames' quality under it), "
        "estimated vs measured, RMSE per clip",
    )
    p.add_argument("--save-model", type=Path, metavar="FILE", help="save the calibrated model")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.save_model and args.calibrate is None:
        raise InputError("--save-model needs --calibrate N (the model of the first N clips)")
    if args.calibrate is not None and not 0 < args.calibrate < len(args.clips):
        raise InputError(
            f"--calibrate {args.calibrate}: need 1 <= N < the number of clips ({len(args.clips)})"
        )
    if args.max_points < TrackerConfig.min_points:
        raise InputError(
            f"--max-points {args.max_points}: a calibration needs at least "
            f"{TrackerConfig.min_points} points"
        )
    check_each_once(args.clips, "clip")
    for option, path in (("--json", args.json), ("--save-model", args.save_model)):
        if path is not None:
            check_output_file(path, option)
    if args.report is not None:
        check_output_folder(args.report, "--report")
    check_apart(
        {"--json": args.json, "--save-model": args.save_model},
        [file for clip in args.clips for file in clip_inputs(clip)],
    )
    clips = [open_clip(path, args.roi) for path in args.clips]
    if args.calibrate is not None:  # one stream, one tracker: one image size
        first = clips[0]
        for clip in clips[1:]:
            if clip.frame_size != first.frame_size:
                raise InputError(
                    f"{clip.name} has {_size(clip.frame_size)} frames, {first.name} "
                    f"{_size(first.frame_size)}: one stream needs one size (crop with --roi)"
                )
    kind = args.filter or ("zerophase" if args.within_trial else "none")
    if args.calibrate is not None and kind == "zerophase":
        raise InputError("the stream protocol is causal: use --filter none or causal")
    filter_config = FilterConfig(kind=cast(FilterKind, kind), cutoff_hz=args.cutoff_hz)
    config = estimator_config(
        args,
        args.max_points,
        filter=filter_config if args.calibrate is not None else FilterConfig(),
        **feature_options(args),
    )
    total = sum(c.n_frames for c in clips)
    result: ProtocolResult
    with ProgressBar(total, "evaluate") as progress:
        if args.within_trial:
            result = within_trial(clips, config, args.period_s, filter_config, progress)
        else:
            result, estimator = stream(clips, args.calibrate, config, progress)
    if filter_config.kind == "causal":
        fs_hz = frame_rate_hz(clips[0].t_s)
        result.extra["filter_delay_ms_at_0.25Hz"] = 1000 * delay_s(filter_config, fs_hz, 0.25)
    print(result_table(result))
    warn_untracked(result)
    if args.json:
        with writing(args.json, "--json"):
            write_json(result, args.json)
        print(f"wrote {args.json}")
    if args.report:
        with writing(args.report, "--report"):
            figures = write_figures(result, args.report)
        for path in figures:
            print(f"wrote {path}")
    if args.save_model:
        metadata = {
            "calibration_clips": [c.name for c in clips[: args.calibrate]],
            "roi": dataclasses.asdict(args.roi) if args.roi else None,
            "frame_size": list(clips[0].frame_size),
            "lambda": result.lam,
            "calibration_rmse_deg": result.clips[0].rmse_deg,
        }
        with writing(args.save_model, "--save-model"):
            save_model(args.save_model, SavedModel.from_estimator(estimator, metadata))
        print(f"wrote {args.save_model}")
    return 0


# A test clip whose frames average under this quality was hardly tracked. The 22 test clips of
# the 12 real splits average 0.48-0.90 (2026-12-17, the default estimator); noise after a
# textured calibration 0.0004 (tests/test_cli_evaluate.py).
LOW_QUALITY = 0.2


def warn_untracked(result: ProtocolResult) -> None:
    """One line on stderr per estimated clip of low mean quality: its RMSE is no result."""
    for clip in result.evaluated():
        if clip.quality is None or not np.isfinite(clip.quality).any():
            continue
        mean = float(np.nanmean(clip.quality))
        if mean < LOW_QUALITY:
            print(
                f"sonojoint evaluate: warning: {clip.name}: mean quality {mean:.2f} (points "
                "lost, or frames unlike the calibration's): its RMSE says little",
                file=sys.stderr,
            )


def _size(frame_size: tuple[int, int]) -> str:
    return f"{frame_size[0]}x{frame_size[1]} px"
