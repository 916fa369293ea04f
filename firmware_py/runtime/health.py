"""Per-frame health measurements that need no model: blank and frozen images, latency.

Both keep fixed-size state allocated once, so the loop's memory does not grow with the session.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from hal.types import GreyImage


@dataclass(frozen=True, slots=True)
class ImageCheckConfig:
    blank_mean: float = 8.0  # mean grey below this: no echo (probe lifted, no gel)
    blank_std: float = 4.0  # standard deviation below this: a flat image carries no texture
    subsample: int = 4  # blank check on every 4th row and column: 1/16 of the cost, same answer
    frozen_frames: int = 2  # K: identical to the previous frame this many frames in a row


class ImageCheck:
    """Blank and frozen detection. A live B-mode image always has electronic noise, so two
    byte-identical frames in a row mean the source is repeating itself (a hung bridge or SDK)."""

    def __init__(self, config: ImageCheckConfig | None = None) -> None:
        self.config = config or ImageCheckConfig()
        self._previous: GreyImage | None = None  # allocated on the first frame, then reused
        self._identical = 0

    def blank(self, image: GreyImage) -> bool:
        s = self.config.subsample
        view = image[::s, ::s]
        # One OpenCV pass over a compact copy of the subsampled view (1/16 of the frame):
        # numpy's mean then std are two passes, and std makes frame-sized temporaries.
        mean, std = cv2.meanStdDev(np.ascontiguousarray(view))
        return bool(mean[0, 0] < self.config.blank_mean or std[0, 0] < self.config.blank_std)

    def frozen(self, image: GreyImage) -> bool:
        previous = self._previous
        if previous is None or previous.shape != image.shape:
            self._previous = image.copy()
            self._identical = 0
            return False
        # The largest absolute difference, in one pass with no temporary (array_equal makes a
        # frame-sized boolean array).
        if cv2.norm(previous, image, cv2.NORM_INF) == 0:
            self._identical += 1
        else:
            self._identical = 0
            np.copyto(previous, image)
        return self._identical >= self.config.frozen_frames


class LatencyHistogram:
    """Fixed bins (0.1 ms wide up to 100 ms, and one overflow bin): percentiles without keeping
    every sample. Percentiles are read at the bin's upper edge: never optimistic by more than a
    bin."""

    def __init__(self, bin_ms: float = 0.1, max_ms: float = 100.0) -> None:
        self.bin_ms = bin_ms
        self.n_bins = round(max_ms / bin_ms)
        self.counts: npt.NDArray[np.int64] = np.zeros(self.n_bins + 1, dtype=np.int64)
        self.max_ms = 0.0
        self.n = 0

    def add(self, latency_ms: float) -> None:
        index = min(int(max(latency_ms, 0.0) / self.bin_ms), self.n_bins)
        self.counts[index] += 1
        self.n += 1
        if latency_ms > self.max_ms:
            self.max_ms = latency_ms

    def percentile(self, q: float) -> float:
        """The q-th percentile (0..100) in ms; NaN if empty; the max if in the overflow bin."""
        if self.n == 0:
            return float("nan")
        rank = max(1, int(np.ceil(q / 100.0 * self.n)))
        index = int(np.searchsorted(np.cumsum(self.counts), rank))
        if index >= self.n_bins:
            return self.max_ms
        return min((index + 1) * self.bin_ms, self.max_ms)


class ImageClock:
    """Each frame's age: host time now minus the host time at which the probe imaged it.

    The probe stamps frames on its own clock; the host clock differs by an unknown offset and a
    drift of tens of ppm. A frame can never arrive before it was imaged, so the smallest
    `host receipt - device time` seen is the offset plus the shortest transport delay (the
    lower envelope, as in `hal.clock.ClockAligner`). The estimate is that minimum, allowed to
    rise by at most `creep_ppm` of the elapsed device time so that it follows a device clock
    slower than the host, and never faster: a backlog (a late loop, a bridge that queues) makes
    `receipt - device` grow at 1 s per s, far faster than any quartz, so it shows up as age
    instead of being absorbed into the offset. The smallest transport delay stays invisible:
    ages are low by that (about 2 ms for a frame over USB 2.0).

    A device clock that goes back, or leaps more than `max_leap_s` ahead of the host, restarts
    the estimate from that frame (a bridge that rebooted, a replay that jumped): its age is
    then taken as its transport delay alone.
    """

    def __init__(self, creep_ppm: float = 200.0, max_leap_s: float = 5.0) -> None:
        self.creep = creep_ppm * 1e-6
        self.max_leap_s = max_leap_s
        self._offset_ns: float | None = None  # host ns minus device ns, lower envelope
        self._last_device_s = 0.0
        self.restarts = 0

    def observe(self, device_time_s: float, host_time_ns: int) -> None:
        """One frame's device time and host receipt time."""
        delay_ns = host_time_ns - device_time_s * 1e9
        if self._offset_ns is not None:
            step_s = device_time_s - self._last_device_s
            leap_s = (self._offset_ns - delay_ns) * 1e-9  # how far the device ran ahead
            if step_s < 0 or leap_s > self.max_leap_s:
                self._offset_ns = None
                self.restarts += 1
        if self._offset_ns is None:
            self._offset_ns = delay_ns
        else:
            elapsed_ns = max(device_time_s - self._last_device_s, 0.0) * 1e9
            allowed = self._offset_ns + self.creep * elapsed_ns
            self._offset_ns = min(allowed, delay_ns)
        self._last_device_s = device_time_s

    def age_s(self, device_time_s: float, now_ns: int) -> float:
        """How long ago (s, host clock) the frame stamped `device_time_s` was imaged."""
        if self._offset_ns is None:
            return 0.0
        return (now_ns - (device_time_s * 1e9 + self._offset_ns)) * 1e-9
