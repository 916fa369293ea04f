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
