"""Host calibration of the goniometer: fitted to the simulated sensor, saved with its serial."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hal.calibration import GoniometerCalibration
from hal.errors import InputError
from sim_devices import gonio_sim as gs


def raw_counts(core: gs.GoniometerSimCore, angles: np.ndarray) -> np.ndarray:
    """What the simulated sensor reports for given true (ch0, ch1) angles."""
    zero = np.asarray(core.config.zero_counts, dtype=float)
    counts: np.ndarray = np.rint(zero + angles @ core._sensor.T)
    return counts


def test_zero_gain_and_crosstalk_are_recovered_from_single_plane_moves(tmp_path: Path) -> None:
    core = gs.GoniometerSimCore()
    sweep = np.linspace(-60, 60, 41)
    flex = np.column_stack([sweep, np.zeros_like(sweep)])  # flexion only
    dev = np.column_stack([np.zeros_like(sweep), sweep / 2])  # deviation only
    moves = np.vstack([flex, dev])

    cal = GoniometerCalibration("SG110A-SIM-0001")
    cal = cal.with_zero(raw_counts(core, np.zeros((50, 2))))
    cal = cal.with_moves(raw_counts(core, moves), moves)

    uncalibrated = GoniometerCalibration()
    test = np.array([[45.0, -10.0], [-30.0, 12.0]])
    raw = raw_counts(core, test)
    for r, t in zip(raw, test, strict=True):
        got = cal.apply(int(r[0]), int(r[1]))
        assert math.dist(got, t) < 0.03  # rounding to whole counts is all that is left
        # ... where the nominal scale alone is off by degrees (zero, gain error, crosstalk).
        assert math.dist(uncalibrated.apply(int(r[0]), int(r[1])), t) > 1.0

    path = tmp_path / "gonio.json"
    cal.save(path)
    assert GoniometerCalibration.load(path, expect_serial="SG110A-SIM-0001") == cal
    with pytest.raises(InputError, match="recalibrate"):
        GoniometerCalibration.load(path, expect_serial="OTHER-SENSOR")


def test_bad_files_and_degenerate_moves_are_input_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="cannot read"):
        GoniometerCalibration.load(bad)
    with pytest.raises(InputError, match="both planes"):
        GoniometerCalibration().with_moves([[1, 0], [2, 0], [3, 0]], [[1, 0], [2, 0], [3, 0]])
