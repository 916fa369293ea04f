"""Filters: the zero-phase one adds no delay; the causal one's reported delay is its real one."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_py.estimation.filters import CausalFilter, FilterConfig, delay_s, filter_offline
from hal.errors import InputError

FS = 63.0


def _sine(f_hz: float, seconds: float = 40.0) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0, seconds, 1 / FS)
    return t, np.sin(2 * np.pi * f_hz * t)


def _lag_s(reference: np.ndarray, delayed: np.ndarray, f_hz: float, t: np.ndarray) -> float:
    """Phase lag from projections on sine and cosine (steady state only)."""
    part = slice(len(t) // 2, None)

    def phase(x: np.ndarray) -> float:
        return float(np.angle(np.sum(x[part] * np.exp(-2j * np.pi * f_hz * t[part]))))

    return float((phase(reference) - phase(delayed)) / (2 * np.pi * f_hz))


def test_zero_phase_has_no_delay() -> None:
    t, x = _sine(0.25)
    y = filter_offline(x, FilterConfig("zerophase", 3.0, 4), FS)
    assert abs(_lag_s(x, y, 0.25, t)) < 1e-3
    assert delay_s(FilterConfig("zerophase"), FS, 0.25) == 0.0


@pytest.mark.parametrize(("cutoff", "order"), [(3.0, 4), (8.0, 2)])
def test_causal_delay_reported_matches_measured(cutoff: float, order: int) -> None:
    config = FilterConfig("causal", cutoff, order)
    t, x = _sine(0.25)
    y = filter_offline(x, config, FS)
    assert delay_s(config, FS, 0.25) == pytest.approx(_lag_s(x, y, 0.25, t), abs=1e-3)


def test_order4_at_3hz_delays_a_quarter_hertz_movement_by_about_140ms() -> None:
    assert delay_s(FilterConfig("causal", 3.0, 4), FS, 0.25) == pytest.approx(0.139, abs=0.005)


def test_frame_by_frame_equals_block() -> None:
    config = FilterConfig("causal", 5.0, 2)
    _, x = _sine(0.5, 4.0)
    block = filter_offline(x, config, FS)
    live = CausalFilter(config.sos(FS), (), x[0])
    np.testing.assert_allclose([live.step(v) for v in x], block, atol=1e-12)


def test_none_is_identity() -> None:
    x = np.random.default_rng(0).standard_normal((50, 3))
    assert filter_offline(x, FilterConfig("none"), FS) is x


@pytest.mark.parametrize("cutoff_hz", [0.0, 1e-9, 0.009, 31.5, 40.0])
def test_a_cutoff_the_frame_rate_cannot_carry_is_an_input_error(cutoff_hz: float) -> None:
    with pytest.raises(InputError, match="below half the frame rate"):
        FilterConfig(kind="causal", cutoff_hz=cutoff_hz).sos(63.0)


def test_the_zero_phase_filter_on_too_few_frames_is_an_input_error() -> None:
    """sosfiltfilt reflects 15 frames at each end (order 4): a shorter clip has none to spare."""
    config = FilterConfig("zerophase")
    assert filter_offline(np.zeros((16, 3)), config, FS).shape == (16, 3)
    with pytest.raises(InputError, match="needs more than 15 frames, got 15"):
        filter_offline(np.zeros((15, 3)), config, FS)
