"""Which recorded trials training may use: a hole in the goniometer's samples disqualifies one."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware_py.calibration.session_file import open_session
from firmware_py.calibration.session_training import (
    MAX_GONIOMETER_GAP_S,
    goniometer_gap_s,
    usable_trials,
)
from hal.errors import InputError

from ..synthetic_trials import trial, write_session


def test_a_trial_with_a_goniometer_hole_is_skipped_with_the_reason(tmp_path: Path) -> None:
    recs = [trial(0, n_cycles=2), trial(1, n_cycles=2)]
    root = write_session(tmp_path / "s", recs, goniometer_holes={1: (0.8, 1.4)})
    session = open_session(root)
    whole, holed = session.trials
    assert goniometer_gap_s(whole) < 0.01  # 500 Hz samples
    assert goniometer_gap_s(holed) == pytest.approx(0.6, abs=0.01)
    assert goniometer_gap_s(holed) > MAX_GONIOMETER_GAP_S
    trials, skipped = usable_trials([session])
    assert [t.name for t in trials] == ["trial1"]
    (note,) = skipped
    # A hole is a loss: the trial reads back lossy, with the stretch without samples.
    assert "trial2 (LOSSY" in note and "no goniometer samples for 0.60 s" in note


def test_a_session_whose_only_trial_has_a_hole_is_refused(tmp_path: Path) -> None:
    root = write_session(tmp_path / "s", [trial(0, n_cycles=2)], goniometer_holes={0: (0.5, 1.0)})
    with pytest.raises(InputError, match=r"no trial to train on in .*: s/trial1 \(LOSSY.*0\.50 s"):
        usable_trials([open_session(root)])
