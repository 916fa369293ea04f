"""The wizard's non-UI parts: placement quality, the goniometer zero, the plot and image widgets."""

from __future__ import annotations

import numpy as np
import pytest
from rich.segment import Segment

from hal.calibration import GoniometerCalibration
from hal.errors import InputError
from sim_devices.gonio_sim import GoniometerSimCore, SimGoniometerConfig
from sim_devices.session import SimulatedSession
from tui.quality import PlacementCheck
from tui.widgets.bmode import HalfBlockImage, downsample, fit_size
from tui.widgets.plot import BRAILLE_BASE, Series, render_plot
from tui.zeroing import zero_at_neutral


@pytest.fixture(scope="module")
def bmode() -> np.ndarray:
    session = SimulatedSession(prepare=False)
    return session.frame_at(1.0)


def test_a_simulated_bmode_frame_looks_good(bmode: np.ndarray) -> None:
    q = PlacementCheck().assess(bmode)
    assert q.good, q.hints
    assert q.points >= 200


@pytest.mark.parametrize(
    ("image", "hint"),
    [
        (np.zeros((128, 160), np.uint8), "no echo"),
        (np.full((128, 160), 255, np.uint8), "saturated"),
    ],
)
def test_bad_images_get_their_hint(image: np.ndarray, hint: str) -> None:
    q = PlacementCheck().assess(image)
    assert not q.good
    assert any(hint in h for h in q.hints)


def test_dark_and_frozen_images_are_flagged(bmode: np.ndarray) -> None:
    check = PlacementCheck()
    dark = (bmode // 2).astype(np.uint8)  # mean about 16: dim, not blank
    assert any("too dark" in h for h in check.assess(dark).hints)
    for _ in range(2):
        q = check.assess(dark)  # the same bytes again: the runtime's frozen check
    assert q.frozen and any("frozen" in h for h in q.hints)


def test_smooth_tissue_without_corners_asks_to_move_the_probe() -> None:
    ramp = np.tile(np.linspace(40, 120, 160).astype(np.uint8), (128, 1))
    q = PlacementCheck().assess(np.ascontiguousarray(ramp))
    assert q.points < 50
    assert any("too few trackable points" in h for h in q.hints)


def test_zero_from_channel_0_angles_reads_0_deg_at_the_held_posture() -> None:
    """Angles the driver computed under a wrong zero: the new zero reads the posture as 0 deg,
    exactly, whatever channel 1 reads (crosstalk included)."""
    exact = GoniometerSimCore(SimGoniometerConfig()).exact_calibration()
    wrong = GoniometerCalibration(exact.sensor_serial, (0.0, 0.0), exact.gain_deg_per_count,
                                  exact.crosstalk)  # fmt: skip
    rng = np.random.default_rng(1)
    held = np.array([1234.0, -321.0])  # raw counts at neutral
    raw = held + rng.normal(0, 2, (500, 2))
    angle0 = np.array([wrong.apply(*r)[0] for r in raw])
    assert abs(angle0.mean()) > 5  # the wrong zero reads neutral as far from 0
    zeroed = zero_at_neutral(wrong, angle0)
    assert abs(float(np.mean([zeroed.apply(*r)[0] for r in raw]))) < 1e-9
    assert zeroed.zero_counts[1] == wrong.zero_counts[1]  # channel 1 left as calibrated
    assert zeroed.gain_deg_per_count == wrong.gain_deg_per_count


def test_zero_refuses_a_moving_wrist_and_no_samples() -> None:
    cal = GoniometerCalibration()
    with pytest.raises(InputError, match="moved while zeroing"):
        zero_at_neutral(cal, np.linspace(-20, 20, 500))
    with pytest.raises(InputError, match="only 0 goniometer samples"):
        zero_at_neutral(cal, np.zeros(0))


def test_plot_draws_a_sine_as_connected_braille_in_the_series_colour() -> None:
    t = np.linspace(0, 4, 400)
    text = render_plot([Series("target", t, 60 * np.sin(2 * np.pi * t / 4), "yellow")],
                       (0.0, 4.0), (-70.0, 70.0), (40, 8))  # fmt: skip
    lines = text.plain.split("\n")
    assert len(lines) == 8 and all(len(line) == 40 for line in lines)
    # Connected: every column of cells has at least one dot.
    for col in range(40):
        assert any(ord(line[col]) > BRAILLE_BASE for line in lines), col
    # The peak (+60 at t=1 s) is in the top rows, the trough (-60 at t=3 s) in the bottom rows.
    assert lines[0][10].strip() and not lines[7][10].strip()
    assert lines[7][30].strip() and not lines[0][30].strip()
    assert {span.style for span in text.spans} == {"yellow"}


def test_plot_of_nothing_is_blank() -> None:
    text = render_plot([Series("x", np.array([]), np.array([]), "red")], (0, 1), (-1, 1), (10, 3))
    assert text.plain == "\n".join([" " * 10] * 3)


def test_image_is_fitted_at_its_aspect_ratio(bmode: np.ndarray) -> None:
    h, w = bmode.shape
    cells = fit_size((h, w), (60, 20))
    assert cells[0] <= 60 and cells[1] <= 20
    assert abs(cells[0] / (2 * cells[1]) - w / h) < 0.1
    small = downsample(bmode, (60, 20))
    assert small.shape == (2 * cells[1], cells[0])
    assert abs(float(small.mean()) - float(bmode.mean())) < 2.0  # area average keeps the level
    rendered = list(HalfBlockImage(small).__rich_console__(None, None))  # type: ignore[arg-type]
    segments = [s for s in rendered if isinstance(s, Segment)]
    assert segments == rendered  # an image renders to segments only
    assert sum(s.text == "\n" for s in segments) == cells[1]
