"""Option types the commands share: a bad value is an argparse usage error, in one line."""

from __future__ import annotations

import argparse
import math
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
    if not (value > 0 and math.isfinite(value)):  # NaN fails both
        raise argparse.ArgumentTypeError(f"lambda must be a finite number > 0, got {text!r}")
    return value


def parse_roi(text: str) -> Roi:
    """`--roi`: X,Y,W,H in whole pixels."""
    try:
        return Roi.parse(text)
    except InputError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def positive_float(text: str) -> float:
    """A number > 0 (a duration, a speed)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):  # NaN fails both
        raise argparse.ArgumentTypeError(f"must be > 0 and finite, got {text!r}")
    return value


def non_negative_float(text: str) -> float:
    """A number >= 0 (a rest, a countdown: 0 skips it)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value >= 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be >= 0 and finite, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """A whole number >= 1 (a count)."""
    return _int_at_least(text, 1)


def natural_int(text: str) -> int:
    """A whole number >= 0 (a seed, an index)."""
    return _int_at_least(text, 0)


def _int_at_least(text: str, least: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"must be >= {least}, got {value}")
    return value


def can_node_id(text: str) -> int:
    """`--node`, `--exo-node`: a CANopen node ID, 1..127."""
    value = _int_at_least(text, 1)
    if value > 127:
        raise argparse.ArgumentTypeError(f"a CANopen node ID is 1..127, got {value}")
    return value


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
