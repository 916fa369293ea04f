"""Option types the commands share: a bad value is an argparse usage error, in one line."""

from __future__ import annotations

import argparse
from typing import Literal

from hal.errors import InputError
from hal.video import Roi


def parse_lambda(text: str) -> float | Literal["auto"]:
    """`--lam`: a ridge lambda > 0, or 'auto' (chosen by cross-validation)."""
    if text == "auto":
        return "auto"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'auto', got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError("lambda must be > 0")
    return value


def parse_roi(text: str) -> Roi:
    """`--roi`: X,Y,W,H in whole pixels."""
    try:
        return Roi.parse(text)
    except InputError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def parse_usb_id(text: str) -> int:
    """`--vid`, `--pid`: a USB id in hex, as lsusb prints it."""
    try:
        value = int(text, 16)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a hex USB id (e.g. 1209), got {text!r}"
        ) from None
    if not 0 <= value <= 0xFFFF:
        raise argparse.ArgumentTypeError(f"a USB id is 4 hex digits, got {text!r}")
    return value


def add_usb_id_arguments(parser: argparse.ArgumentParser, device: str = "probe bridge") -> None:
    """`--vid` and `--pid` of the probe's USB bridge."""
    parser.add_argument("--vid", type=parse_usb_id, help=f"{device} USB vendor id (hex, see lsusb)")
    parser.add_argument("--pid", type=parse_usb_id, help=f"{device} USB product id (hex)")
