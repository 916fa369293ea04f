"""Low-pass filters for feature series: the paper's zero-phase one, and causal ones for a device.

A zero-phase Butterworth (`scipy.signal.sosfiltfilt`) needs the whole recording: fine offline,
impossible online. A causal Butterworth delays the signal by its group delay, and at the
movement's frequency that delay turns straight into angle error (a 60 deg, 0.25 Hz sine delayed
by 10 ms is off by about 2.7 deg at its steepest), so `delay_s` reports it for every filter and
the online default is no filter at all.

Because the regression is linear, filtering every feature with one linear filter is the same as
filtering the estimated angle: the causal filter can run on one channel at run time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy import signal

from hal.errors import InputError

FloatArray = npt.NDArray[np.float64]
FilterKind = Literal["none", "zerophase", "causal"]


class FilterInputError(InputError, ValueError):
    """A filter that cannot be designed at this frame rate (a cutoff at or past Nyquist)."""


# A lower cutoff is no movement filter (a period of minutes), and near 1e-9 Hz the design's
# steady state cannot be solved for (scipy's lfilter_zi: a singular matrix).
MIN_CUTOFF_HZ = 0.01


@dataclass(frozen=True)
class FilterConfig:
    """Which low-pass, and its Butterworth design."""

    kind: FilterKind = "none"
    cutoff_hz: float = 3.0
    order: int = 4

    def sos(self, fs_hz: float) -> FloatArray:
        if not MIN_CUTOFF_HZ <= self.cutoff_hz < fs_hz / 2:
            raise FilterInputError(
                f"filter cutoff {self.cutoff_hz:g} Hz must lie in [{MIN_CUTOFF_HZ:g}, "
                f"{fs_hz / 2:.4g}) Hz, below half the frame rate"
            )
        return signal.butter(self.order, self.cutoff_hz, fs=fs_hz, output="sos")  # type: ignore[no-any-return]

    def describe(self) -> str:
        if self.kind == "none":
            return "no filter"
        return f"{self.kind} Butterworth order {self.order} at {self.cutoff_hz:g} Hz"


def filter_offline(series: FloatArray, config: FilterConfig, fs_hz: float) -> FloatArray:
    """Filter (n_frames, ...) along time with the configured kind, from a standing start."""
    if config.kind == "none":
        return series
    sos = config.sos(fs_hz)
    if config.kind == "zerophase":
        # sosfiltfilt pads each end by reflection, as many frames as its default padlen (its
        # formula): a shorter series has nothing to reflect.
        padlen = 3 * (
            2 * len(sos) + 1 - min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
        )
        if series.shape[0] <= padlen:
            raise FilterInputError(
                f"the zero-phase filter needs more than {padlen} frames, got {series.shape[0]} "
                "(a longer clip, or no filter)"
            )
        return signal.sosfiltfilt(sos, series, axis=0)  # type: ignore[no-any-return]
    return CausalFilter(sos, series.shape[1:], series[0]).process(series)


class CausalFilter:
    """A causal IIR filter with its state, fed one frame at a time (or a block of frames)."""

    def __init__(
        self, sos: FloatArray, shape: tuple[int, ...], initial: FloatArray | float
    ) -> None:
        self.sos = sos
        # Start in steady state at `initial`, so the first frames carry no start-up transient.
        zi = signal.sosfilt_zi(sos)  # (sections, 2)
        value = np.broadcast_to(np.asarray(initial, dtype=np.float64), shape)
        self.state = zi.reshape(zi.shape + (1,) * len(shape)) * value

    def process(self, block: FloatArray) -> FloatArray:
        """Filter a (n_frames, *shape) block, carrying the state forward."""
        out, self.state = signal.sosfilt(self.sos, block, axis=0, zi=self.state)
        return out  # type: ignore[no-any-return]

    def step(self, value: float) -> float:
        """Filter one sample of a scalar channel (the estimated angle)."""
        out = self.process(np.array([value], dtype=np.float64))
        return float(out[0])


def delay_s(config: FilterConfig, fs_hz: float, at_hz: float) -> float:
    """Delay the filter adds at `at_hz` (phase delay, seconds); zero for none and zero-phase."""
    if config.kind != "causal":
        return 0.0
    _, response = signal.sosfreqz(config.sos(fs_hz), worN=[at_hz], fs=fs_hz)
    phase = float(np.angle(response[0]))
    return -phase / (2 * np.pi * at_hz)
