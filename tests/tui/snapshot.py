"""Text snapshots of wizard screens: the rendered screen's characters against a checked-in file.

pytest-textual-snapshot is not a dependency, so a screen is compared as plain text (one line
per terminal row, styles dropped): stable across Textual's SVG details, and a diff a reviewer
can read. `SONOJOINT_UPDATE_SNAPSHOTS=1 pytest tests/tui` rewrites the expected files.
"""

from __future__ import annotations

import difflib
import os
from pathlib import Path
from typing import Any

from textual.app import App

SNAPSHOTS = Path(__file__).parent / "snapshots"


def screen_text(app: App[Any]) -> str:
    """The current screen as text. `_compositor` is Textual's own renderer of the screen (what
    `App.export_screenshot` prints); it has no public text export."""
    strips = app.screen._compositor.render_strips()
    return "\n".join(strip.text.rstrip() for strip in strips) + "\n"


def assert_snapshot(name: str, text: str) -> None:
    path = SNAPSHOTS / f"{name}.txt"
    if os.environ.get("SONOJOINT_UPDATE_SNAPSHOTS"):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        return
    if not path.exists():
        raise AssertionError(f"{path} is missing (SONOJOINT_UPDATE_SNAPSHOTS=1 writes it)")
    expected = path.read_text()
    if text != expected:
        diff = "".join(
            difflib.unified_diff(
                expected.splitlines(True), text.splitlines(True), "expected", "rendered"
            )
        )
        raise AssertionError(
            f"screen {name} differs from {path} (SONOJOINT_UPDATE_SNAPSHOTS=1 to accept):\n{diff}"
        )
