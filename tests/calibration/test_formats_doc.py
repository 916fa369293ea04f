"""docs/formats.md's numpy-only reader example runs on a real session and agrees with sonojoint."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import numpy as np

from firmware_py.calibration.guided import GuidedPlan
from firmware_py.calibration.session_file import SessionWriter, open_session
from hal.types import AngleSample, Frame

DOC = Path(__file__).resolve().parents[2] / "docs" / "formats.md"


def example_code() -> str:
    text = DOC.read_text()
    blocks: list[str] = re.findall(r"```python\n(.*?)```", text, flags=re.DOTALL)
    (code,) = [b for b in blocks if "np.fromfile" in b]
    return code


def test_the_documented_reader_runs_and_matches_open_session(tmp_path: Path) -> None:
    root = tmp_path / "session"
    target = GuidedPlan(n_cycles=4, drop_first=1).trial(0)
    writer = SessionWriter(root, {"participant_id": "doc"})
    writer.begin_trial(0, target, start_host_ns=10**12)
    for k in range(120):
        t = k / 60
        pixels = np.full((4, 6), k, dtype=np.uint8)
        writer.add_frame(Frame(k, t, 10**12 + round(t * 1e9) + 1000, pixels))
        for n in range(k * 1000 // 60, (k + 1) * 1000 // 60):
            ts = n / 1000
            writer.add_angle(AngleSample(n, ts, 10**12 + round(ts * 1e9), (10 * ts, 0.0)))
    writer.flush()  # the writer is never closed: the trial reads as incomplete
    with (root / "trial-000" / "frames.csv").open("a") as handle:
        handle.write("120,120,2.0")  # a torn last line

    code = example_code().replace('"out/session"', repr(str(root)))
    namespace: dict[str, object] = {}
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, str(DOC), "exec"), namespace)
    assert out.getvalue().startswith("trial1 recording (120, 4, 6)")

    frames = np.asarray(namespace["frames"])
    angle = np.asarray(namespace["angle_deg"])
    (trial,) = open_session(root).trials
    assert trial.status == "incomplete"
    np.testing.assert_array_equal(frames[trial.frame_rows], np.stack(list(trial.frames())))
    np.testing.assert_allclose(angle[trial.frame_rows], trial.angle_deg, atol=0.05)
