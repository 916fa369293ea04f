"""`sonojoint demo`: the paper's experiment on a simulated participant, no hardware needed."""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

from firmware_py.estimation.model_file import SavedModel, save_model
from firmware_py.estimation.protocols import stream, within_trial
from hal.errors import InputError

from ..arguments import natural_int
from ..progress import ProgressBar
from ..report import result_table
from ..simulation import simulated_session
from . import run as run_command
from .evaluate import (
    add_feature_arguments,
    estimator_config,
    feature_options,
)

# The quick default fits in about 2 minutes on 2 cores; --full is the paper as published
# (5 trials of 18 cycles at 512x512, about 23,000 frames, tracked twice). 8 cycles, not 6: the
# within-trial protocol drops 3 of them, and with 6 its validation fifth was 0.6 of a cycle
# (2.4 s), too little to stand for the paper's three validation cycles (docs/drift.md).
QUICK = {"cycles": 8, "size": 256, "points": 400}
FULL = {"cycles": 18, "size": 512, "points": 1000}


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "demo",
        help="simulate a participant and run both protocols",
        description=(
            "Simulates a participant's trials (the paper's target: a 4 s sine about 0 deg, "
            "amplitude per cycle from 20/40/60 deg), runs the paper's within-trial protocol and "
            "prints its per-trial table, then the stream protocol (calibrate on trial 1, "
            "estimate trials 2.. causally). By default a shorter version that runs in about "
            f"2 minutes: {QUICK['cycles']} cycles per trial at {QUICK['size']}x{QUICK['size']} "
            f"with {QUICK['points']} points; --full runs the paper's protocol as published. "
            "Then the firmware loop: the calibrated model runs on the simulated probe (through "
            "the real pyusb driver) and streams over virtual CAN to a simulated exoskeleton, "
            "which reports the RMSE of the angles it accepted and the latency."
        ),
    )
    p.add_argument("--full", action="store_true", help="18 cycles, 512x512, 1000 points")
    p.add_argument(
        "--trials", type=int, default=5, help="trials; trial 1 calibrates the stream (5)"
    )
    p.add_argument("--seed", type=natural_int, default=0, help="participant and phantom seed (0)")
    add_feature_arguments(p)
    p.add_argument("--no-loop", action="store_true", help="skip the firmware loop over CAN")
    for option, what, full in (
        ("--cycles", "target cycles per trial", FULL["cycles"]),
        ("--size", "frame side in px", FULL["size"]),
        ("--points", "maximum tracked points", FULL["points"]),
    ):
        default = QUICK[option.removeprefix("--")]
        p.add_argument(option, type=int, help=f"override: {what} ({default}; --full {full})")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.trials < 2:
        raise InputError("--trials must be at least 2 (one calibrates the stream protocol)")
    shape = dict(FULL if args.full else QUICK)
    for key in ("cycles", "size", "points"):
        if getattr(args, key) is not None:
            shape[key] = getattr(args, key)
    if shape["cycles"] < 4 or shape["size"] < 64 or shape["points"] < 50:
        raise InputError("need --cycles >= 4 (3 are trimmed), --size >= 64, --points >= 50")
    session = simulated_session(args.trials, args.seed, shape["cycles"], shape["size"])
    config = estimator_config(args, shape["points"], **feature_options(args))
    scope = "the paper's protocol as published" if shape == FULL else "shortened; --full for all"
    print(
        f"simulated participant (seed {args.seed}): {args.trials} trials x {shape['cycles']} "
        f"cycles, {shape['size']}x{shape['size']} px, up to {shape['points']} points ({scope})"
    )
    total = sum(r.n_frames for r in session)
    with ProgressBar(total, "within-trial") as progress:
        paper = within_trial(session, config, period_s=4.0, progress=progress)
    print("\nwithin-trial (the paper's protocol: drop 2 first + last cycle, 4/5 train, 1/5 test)")
    print(result_table(paper))
    with ProgressBar(total, "stream") as progress:
        online, estimator = stream(session, 1, config, progress)
    print("\nstream (calibrate on trial 1, then every later frame causally, as the device runs)")
    print(result_table(online))
    if args.no_loop:
        return 0
    print(
        "\nthe firmware loop (`sonojoint run`): the trial-1 model, trial 2 imaged by the simulated "
        "probe through the real pyusb driver, angles over virtual CAN to the simulated exoskeleton"
    )
    with tempfile.TemporaryDirectory() as folder:
        model_path = Path(folder) / "demo-model.npz"
        save_model(model_path, SavedModel.from_estimator(estimator, {"source": "sonojoint demo"}))
        loop_args = argparse.Namespace(
            model=model_path,
            source="sim",
            can="virtual",
            node=1,
            exo_node=16,
            seconds=session[1].participant.duration_s,
            json=None,
            roi=None,
            realtime=False,
            vid=None,
            pid=None,
            sim_seed=args.seed,
            sim_trial=1,
            sim_cycles=shape["cycles"],
        )
        return run_command.run(loop_args)
