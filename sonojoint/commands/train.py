"""`sonojoint train SESSION...`: a model from recorded sessions, judged, then stored or refused."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from firmware_py.calibration.model_store import (
    ModelStore,
    default_store_root,
    with_store_metadata,
)
from firmware_py.calibration.session_file import open_session
from firmware_py.calibration.session_training import model_metadata, usable_trials
from firmware_py.calibration.training import (
    ModelRefused,
    TrainingReport,
    TrainingThresholds,
    train,
)
from firmware_py.estimation.model_file import save_model
from firmware_py.estimation.tracking import TrackerConfig
from hal.atomic_file import write_text_atomically
from hal.errors import InputError

from ..arguments import parse_lambda, positive_int
from ..outputs import (
    check_apart,
    check_each_once,
    check_not_inside,
    check_output_file,
    check_output_folder,
    writing,
)
from ..progress import ProgressBar
from ..report import plain_json, result_table
from .evaluate import add_feature_arguments, estimator_config, feature_options

DEFAULTS = TrainingThresholds()
HELP = """\
Trains a user's model from the complete trials of one or more recorded sessions (`sonojoint
record`, or the calibration wizard), in recording order; trials that were redone, aborted, cut
short by a crash, or lossy (more than 5 % of their frames or samples lost, or a 0.25 s gap: what
they lost and why is said) are skipped and listed.

Two results are printed. The paper's within-trial table: per trial, the first 2 and the last
cycle dropped, 4/5 trains and 1/5 validates (RMSE, R^2, mean and sd). And the stream protocol,
which makes the model: it calibrates on the first N trials (default all but the last) and
estimates the rest strictly causally, as the device will. With one trial, the model calibrates
on the first 4/5 of it and is validated on the last 1/5.

The model is refused (exit code 2, nothing saved) when it keeps fewer than --min-points
points, or its validation RMSE is above --max-rmse or its R^2 below --min-r2 (defaults below).
An accepted model goes into the model store (--store DIR, default $SONOJOINT_HOME or
~/.local/share/sonojoint; `sonojoint models` lists it), or to --out FILE; either way with the
participant, probe settings and image geometry it was trained with, so that `sonojoint run`
refuses it on a probe set up differently.
"""


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "train",
        help="train a model from recorded sessions and store it (or refuse it, with the reason)",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("sessions", nargs="+", type=Path, metavar="SESSION", help="session folders")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--out", type=Path, metavar="MODEL", help="write the model to this file")
    where.add_argument("--store", type=Path, metavar="DIR", help="model store (default above)")
    p.add_argument(
        "--calibrate", type=int, metavar="N", help="trials that calibrate (default all but last)"
    )
    p.add_argument(
        "--lam",
        type=parse_lambda,
        default=None,
        help="ridge lambda, or 'auto' (the default: h-block cross-validation holding out one "
        "movement period and one on each side, on the common scale; the scale's default lambda "
        "when the calibration is shorter than 6 periods)",
    )
    add_feature_arguments(p)
    p.add_argument(
        "--max-points",
        type=positive_int,
        metavar="N",
        default=TrackerConfig.max_corners,
        help=f"points to track (default {TrackerConfig.max_corners})",
    )
    p.add_argument(
        "--min-points",
        type=int,
        metavar="N",
        default=DEFAULTS.min_points,
        help=f"refuse a model using fewer tracked points (default {DEFAULTS.min_points})",
    )
    p.add_argument(
        "--max-rmse",
        type=float,
        metavar="DEG",
        default=DEFAULTS.max_rmse_deg,
        help=f"refuse a validation RMSE above this (default {DEFAULTS.max_rmse_deg:g} deg)",
    )
    p.add_argument(
        "--min-r2",
        type=float,
        metavar="R",
        default=DEFAULTS.min_r2,
        help=f"refuse a validation R^2 below this (default {DEFAULTS.min_r2:g})",
    )
    p.add_argument("--json", type=Path, metavar="FILE", help="write the results as JSON")
    p.set_defaults(run=run)


def trial_table(report: TrainingReport) -> str:
    """The paper's per-trial table; a trial the protocol could not run on says why."""
    width = max([len(r.name) for r in report.rows] + [12])
    lines = [f"{'trial':<{width}}  {'frames':>6}  {'RMSE deg':>8}  {'R^2':>6}"]
    for row in report.rows:
        if row.error:
            lines.append(f"{row.name:<{width}}  {row.frames:>6}  not evaluated: {row.error}")
        else:
            lines.append(
                f"{row.name:<{width}}  {row.frames:>6}  {row.rmse_deg:>8.2f}  {row.r2:>6.3f}"
            )
    within = report.within_trial
    if within is not None:
        n = len(within.evaluated())
        summary = report.summary()["within_trial"]
        lines.append(
            f"mean +/- sd over {n} trials: RMSE {within.rmse_deg:.2f} +/- "
            f"{within.rmse_sd_deg:.2f} deg, R^2 {summary['r2_mean']:.3f} +/- {summary['r2_sd']:.3f}"
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if args.out is not None and args.out.exists():
        raise InputError(f"--out {args.out}: the file exists (models are never overwritten)")
    for option, path in (("--out", args.out), ("--json", args.json)):
        if path is not None:
            check_output_file(path, option)
    if args.out is None:
        check_output_folder(args.store or default_store_root(), "the model store")
    check_each_once(args.sessions, "SESSION")
    check_apart({"--out": args.out, "--json": args.json}, [])
    store_dir = ModelStore(args.store or default_store_root()).models_dir
    for option, path in (("--out", args.out), ("--json", args.json)):
        for session in args.sessions:
            check_not_inside(path, option, session, "the session")
        if option == "--json":  # a model file belongs there; anything else reads as a broken one
            check_not_inside(path, option, store_dir, "the model store")
    sessions = [open_session(path) for path in args.sessions]
    trials, skipped = usable_trials(sessions)
    metadata = model_metadata(sessions, trials)
    thresholds = TrainingThresholds(args.min_points, args.max_rmse, args.min_r2)
    config = estimator_config(args, args.max_points, default_lam="auto", **feature_options(args))
    print(
        f"participant {metadata['participant_id']}: {len(trials)} complete trials from "
        f"{len(sessions)} session(s)" + (f"; skipped {', '.join(skipped)}" if skipped else "")
    )
    total = 2 * sum(t.n_frames for t in trials)  # each protocol tracks every frame
    with ProgressBar(total, "train") as progress:
        report = train(
            trials,
            n_calibrate=args.calibrate,
            lam=config.ridge_lambda,
            thresholds=thresholds,
            config=config,
            progress=progress,
        )
    print("\nwithin-trial (the paper's protocol: drop 2 first + last cycle, 4/5 train, 1/5 test)")
    print(trial_table(report))
    calibrated = " + ".join(report.trained_on)
    print(f"\nstream (the saved model: calibrated on {calibrated}, the rest causally)")
    print(result_table(report.stream))
    destination: str | None = None
    if report.refusal is None:
        if args.out is not None:
            with writing(args.out, "--out"):
                save_model(args.out, with_store_metadata(report.model, metadata))
            destination = str(args.out)
            print(f"\nsaved the model to {args.out}")
        else:
            store = ModelStore(args.store or default_store_root())
            entry = store.save(report.model, metadata)
            destination = str(entry.path)
            print(f"\nsaved model {entry.id} in {store.root} (sonojoint run --model {entry.id})")
    if args.json:
        doc = {**report.summary(), "participant_id": metadata["participant_id"]}
        doc.update(saved_to=destination, skipped=skipped)
        text = json.dumps(plain_json(doc), indent=2, allow_nan=False) + "\n"
        with writing(args.json, "--json"):
            write_text_atomically(args.json, text)
        print(f"wrote {args.json}")
    if report.refusal is not None:
        raise ModelRefused(f"model refused, nothing saved: {report.refusal}")
    return 0
