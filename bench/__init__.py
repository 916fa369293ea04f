"""Benchmarks: ratios measured in one run, never asserted by tests."""

from __future__ import annotations

import argparse
from collections.abc import Sequence


def parse_no_options(prog: str, doc: str | None, argv: Sequence[str] | None = None) -> None:
    """The command line of a bench that takes no options: `--help` prints its docstring (and
    does not start the run); anything else is refused with argparse's usual one-line error."""
    argparse.ArgumentParser(
        prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
    ).parse_args(argv)
