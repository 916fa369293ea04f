"""Entry point of the `sonojoint` command.

Each subcommand lives in `sonojoint.commands.<name>` and exposes `add_parser(subparsers)` and
`run(args) -> int`. Expected faults (`SonojointError`) end in one line on stderr and exit code 2;
anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from typing import NoReturn

from hal.errors import SonojointError

from . import __version__

# FFmpeg's own log lines ("moov atom not found", "overread 8") would come before the one line
# that says what is wrong with the file; quiet unless someone asks for them (set before any
# command imports OpenCV, which reads it once).
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

# Order is the order shown in --help.
COMMANDS = (
    "demo",
    "simulate",
    "evaluate",
    "record",
    "export",
    "train",
    "models",
    "calibrate",
    "run",
    "devices",
    "probe_check",
)


class OneLineParser(argparse.ArgumentParser):
    """A usage error in one line, as every other bad input: argparse would print the whole
    usage block before it (ten lines for evaluate), which buries the line that matters."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> OneLineParser:
    parser = OneLineParser(
        prog="sonojoint",
        description="Continuous wrist-angle estimation from forearm ultrasound.",
    )
    parser.add_argument("--version", action="version", version=f"sonojoint {__version__}")
    subparsers = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", parser_class=OneLineParser
    )
    for name in COMMANDS:
        module = importlib.import_module(f"sonojoint.commands.{name}")
        module.add_parser(subparsers)
    parser.set_defaults(commands=subparsers.choices)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # the command's own parser says so, so that the line names the command
        args.commands[args.command].error(f"unrecognized arguments: {' '.join(unknown)}")
    try:
        code: int = args.run(args)
    except SonojointError as err:
        print(f"sonojoint {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sonojoint {args.command}: interrupted", file=sys.stderr)
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
