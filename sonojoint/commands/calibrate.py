"""`sonojoint calibrate [--sim]`: the calibration wizard in the terminal (keyboard only, SSH).

Six steps: devices, probe placement, goniometer zero, guided recording, training, save and go
live. Without hardware (or with --sim) it runs on the simulated devices, through the real
drivers; `--speed X` makes simulated time run X times faster (demos, tests) and is refused with
real devices, whose time cannot be sped up. Each screen's keys are on its bottom line; q quits
from any screen (a recording in progress is kept, marked incomplete). The session goes to
STORE/sessions/ID/, the model to STORE/models/ID/ (`sonojoint models` lists them). Exit code 0
once a model is saved, 1 if quit before. Walk-through: docs/calibration.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from firmware_py.estimation.estimator import COMMON_SCALE_LAMBDA
from hal.errors import InputError

from ..arguments import add_usb_id_arguments, can_node_id, parse_lambda, positive_int


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "calibrate",
        help="calibrate a user in a terminal wizard: devices, placement, zero, record, train, live",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--sim", action="store_true", help="use the simulated probe and goniometer")
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        metavar="X",
        help="with --sim: run simulated time X times faster than real time (1)",
    )
    p.add_argument(
        "--participant",
        default="P001",
        metavar="ID",
        help="participant id, stored with the session and the model (P001)",
    )
    p.add_argument(
        "--store",
        type=Path,
        metavar="DIR",
        help="model store and sessions folder (default $SONOJOINT_HOME or "
        "~/.local/share/sonojoint)",
    )
    p.add_argument("--trials", type=int, default=5, metavar="N", help="guided trials (5)")
    p.add_argument(
        "--cycles",
        type=int,
        default=18,
        metavar="C",
        help="target cycles per trial, 4 s each; the first 2 and the last are "
        "dropped in training (18)",
    )
    # Both spellings, so that a `sonojoint record` command line works here too.
    p.add_argument(
        "--rest", "--rest-s", type=float, metavar="S", help="rest between trials, s (10)"
    )
    p.add_argument(
        "--countdown",
        "--countdown-s",
        type=float,
        metavar="S",
        help="countdown before each trial, s (3)",
    )
    p.add_argument("--seed", type=int, default=0, help="target amplitudes; simulated participant")
    add_usb_id_arguments(p)
    p.add_argument("--port", help="goniometer adapter serial port (e.g. /dev/ttyUSB0)")
    p.add_argument(
        "--gonio-calibration",
        type=Path,
        metavar="FILE",
        help="the goniometer's calibration (gain, crosstalk; its zero is redone)",
    )
    p.add_argument(
        "--can",
        metavar="SPEC",
        help="CAN for going live: virtual, socketcan:CHANNEL (default: virtual "
        "with simulated devices, socketcan:can0 with hardware)",
    )
    p.add_argument(
        "--node", type=can_node_id, default=1, help="CANopen node ID of sonojoint (1..127, 1)"
    )
    p.add_argument(
        "--sim-height",
        type=int,
        default=256,
        metavar="PX",
        help="simulated image depth in pixels; width follows the 60 mm array (256)",
    )
    p.add_argument(
        "--max-points",
        type=positive_int,
        default=1000,
        metavar="N",
        help="Shi-Tomasi points tracked (1000)",
    )
    p.add_argument(
        "--lam",
        type=parse_lambda,
        default="auto",
        help="ridge lambda of the trained model, or 'auto' (default: h-block cross-validation, "
        f"as `sonojoint train`; {COMMON_SCALE_LAMBDA:g} is the fixed default of `evaluate`, "
        "docs/ridge.md)",
    )
    p.set_defaults(run=run)  # fmt: skip


def options_from(args: argparse.Namespace) -> Any:
    """The wizard's options from the arguments; bad combinations refused with one line."""
    from tui.state import WizardOptions

    if not args.speed > 0:
        raise InputError(f"--speed must be > 0, got {args.speed:g}")
    if args.speed != 1.0 and not args.sim:
        raise InputError(
            "--speed runs simulated devices faster than real time; real devices cannot be "
            "sped up: add --sim, or drop --speed"
        )
    # The store's own rule (the id names the session and model folders): refused now, not
    # after the recording.
    from firmware_py.calibration.model_store import check_participant_id

    check_participant_id(args.participant, "--participant")
    if args.trials < 1:
        raise InputError(f"--trials must be >= 1, got {args.trials}")
    if args.cycles < 4:
        raise InputError(
            f"--cycles must be >= 4 (2 and 1 are dropped in training), got {args.cycles}"
        )
    for name in ("rest", "countdown"):
        value = getattr(args, name)
        if value is not None and not value >= 0:
            raise InputError(f"--{name} must be >= 0 s, got {value:g}")
    if args.sim_height < 64:
        raise InputError(f"--sim-height must be >= 64 px, got {args.sim_height}")
    return WizardOptions(
        sim=args.sim,
        speed=args.speed,
        participant=args.participant,
        store=args.store,
        trials=args.trials,
        cycles=args.cycles,
        seed=args.seed,
        vid=args.vid,
        pid=args.pid,
        port=args.port,
        gonio_calibration=args.gonio_calibration,
        can=args.can,
        node=args.node,
        sim_height_px=args.sim_height,
        max_points=args.max_points,
        lam=args.lam,
        rest_s=args.rest,
        countdown_s=args.countdown,
    )


def run(args: argparse.Namespace) -> int:
    from tui.app import CalibrationApp

    app = CalibrationApp(options_from(args))
    code = app.run()
    return 1 if code is None else int(code)
