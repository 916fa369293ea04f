"""Device clocks mapped to the host clock online, and goniometer samples resampled to frame times.

Two quartz clocks drift apart by tens of ppm (over 40 ms an hour), and every host timestamp is
the device time plus a transport delay that is never negative but often large (USB-serial
latency timers, scheduling). So the map `host = offset + (1 + drift) * device` is fitted to the
**lower envelope** of the (device, host) pairs: per block of device time only the pair with the
smallest host-minus-device delay is kept (the one that waited least), and a straight line is
fitted to those block minima. What remains is the smallest transport delay, which no timestamp
can reveal: the map is biased late by that (about 1 ms for a USB-serial adapter).

A process starved of CPU (a loaded machine, a sped-up simulation) reads whole blocks late: every
pair of such a block waited tens or hundreds of milliseconds, and its minimum is that late too.
A fit that trusts every block minimum reads a stretch of late blocks as a clock running fast
(an audit saw 5,750-22,481 ppm instead of 0.1). So the fit is robust:

- the envelope is the line under *every* block minimum (at the slope so far), and only blocks
  within `late_s` (3 ms) of it count: the minima of a healthy stream scatter by a fraction of
  a millisecond, those of a starved reader's blocks by tens to hundreds, and however many late
  blocks there are, they cannot lift the line; a block below it always counts (it is the
  envelope);
- the drift is refitted to the on-time blocks with a prior: quartz clocks differ by tens of
  ppm, so the slope is shrunk towards 0 (`DRIFT_PRIOR_PPM`, weighed by how much the blocks
  scatter) and bounded by `max_drift_ppm`; seconds of blocks cannot claim 1000 ppm from a
  millisecond of jitter;
- the fit is recomputed from the last `window_blocks` block minima at every block (an online
  estimate that follows slow changes such as temperature); a device clock that jumps back (the
  device restarted) starts a new fit.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from .types import AngleSample

FloatArray = npt.NDArray[np.float64]

# The drift's prior: quartz clocks differ by tens of ppm (HARDWARE.md: over 40 ms an hour is
# 11 ppm), and the minima of on-time blocks scatter by a fraction of a millisecond (at least
# this much is assumed; a loaded machine's, about 1 ms). Their ratio is how much device time the
# fit needs before it believes a drift: blocks that scatter by 0.2 ms keep 97 % of what they say
# over 10 s; by 1 ms, 13 % over 10 s, 76 % over a minute, 97 % over 2 minutes. So seconds of
# blocks that a reader falling behind made 1-3 ms late read as ppm, not thousands, and a real
# drift is believed once enough blocks say so (the map's error meanwhile: a few ms a minute).
DRIFT_PRIOR_PPM = 30.0
BLOCK_SCATTER_S = 0.0002
SCATTER_PRIOR_BLOCKS = 5


class ClockAligner:
    """Online estimate of `host_s = offset_s + device_s + drift * (device_s - device_ref)`.

    `block_s`: the device-time block over which the smallest delay is kept. `window_blocks`:
    how many block minima the fit uses (None: all, e.g. to map a recorded trial). `late_s`: how
    far above the envelope a block minimum may lie and still count. `max_drift_ppm`: the bound
    on the slope (no quartz clock is that far off). `late_blocks`: of the window's blocks, how
    many were left out as late.
    """

    def __init__(
        self,
        block_s: float = 0.5,
        *,
        window_blocks: int | None = 240,
        late_s: float = 0.003,
        max_drift_ppm: float = 500.0,
    ) -> None:
        self.block_s = block_s
        self.window_blocks = window_blocks
        self.late_s = late_s
        self.max_drift = max_drift_ppm * 1e-6
        self._reset()
        self.resets = 0  # times the device clock jumped back and the fit started again

    def _reset(self) -> None:
        self._ref: float | None = None  # first device time; keeps the regression well scaled
        self._block = 0  # index of the open block: floor((device - ref) / block_s)
        self._last_x = 0.0
        self._best: tuple[float, float] | None = None  # (delay, x) with the smallest delay
        self._x: deque[float] = deque(maxlen=self.window_blocks)
        self._y: deque[float] = deque(maxlen=self.window_blocks)
        self._theta = np.zeros(2)  # [offset_s, drift]
        self.blocks = 0  # blocks closed (since the start, or the last reset)
        self.late_blocks = 0  # of the blocks in the window, those rejected as late

    @property
    def ready(self) -> bool:
        return self.blocks >= 2

    @property
    def offset_s(self) -> float:
        """Host minus device time at the first device time seen."""
        return float(self._theta[0])

    @property
    def device_ref_s(self) -> float:
        """The first device time seen: the drift term counts from it."""
        return self._ref or 0.0

    def as_dict(self) -> dict[str, float]:
        """The map as plain numbers (`host_from_map` applies it), e.g. for a recording."""
        return {
            "device_ref_s": self.device_ref_s,
            "offset_s": self.offset_s,
            "drift_ppm": self.drift_ppm,
        }

    @property
    def drift_ppm(self) -> float:
        """Host clock rate minus device clock rate, in ppm (-50: the device runs 50 ppm fast)."""
        return float(self._theta[1]) * 1e6

    def add(self, device_s: float, host_s: float) -> None:
        self.add_many(np.array([device_s]), np.array([host_s]))

    def add_samples(self, samples: Sequence[AngleSample]) -> None:
        n = len(samples)
        device_s = np.fromiter((s.device_time_s for s in samples), float, n)
        host_s = np.fromiter((s.host_time_ns for s in samples), float, n) * 1e-9
        self.add_many(device_s, host_s)

    def add_many(self, device_s: npt.ArrayLike, host_s: npt.ArrayLike) -> None:
        """Pairs in device-time order (a driver's batch): each block keeps its smallest delay."""
        d = np.asarray(device_s, dtype=float).reshape(-1)
        h = np.asarray(host_s, dtype=float).reshape(-1)
        if d.size == 0:
            return
        if self._ref is not None and d[0] - self._ref < self._last_x - max(1.0, 2 * self.block_s):
            resets = self.resets + 1  # the device clock went back: a restarted device
            self._reset()
            self.resets = resets
        if self._ref is None:
            self._ref = float(d[0])
            # Centre the offset on the first delay: the host clock reads hours or days
            # (monotonic time since boot), the offset must not start from 0.
            self._theta[0] = float(h[0] - d[0])
        x = d - self._ref
        delay = h - d
        ids = np.floor(x / self.block_s).astype(np.int64)
        cuts = np.flatnonzero(np.diff(ids)) + 1
        for lo, hi in zip([0, *cuts.tolist()], [*cuts.tolist(), d.size], strict=True):
            block = int(ids[lo])
            if block > self._block:
                self._close_block()
                self._block = block
            j = lo + int(np.argmin(delay[lo:hi]))
            if self._best is None or delay[j] < self._best[0]:
                self._best = (float(delay[j]), float(x[j]))
        self._last_x = max(self._last_x, float(x[-1]))

    def _close_block(self) -> None:
        if self._best is None:
            return
        y, x = self._best
        self._best = None
        self._x.append(x)
        self._y.append(y)
        self.blocks += 1
        self._fit()

    def _fit(self) -> None:
        """The line under the on-time block minima (see the module docstring).

        From the drift so far (0 at first), the envelope is the line of that slope under every
        block minimum; the blocks within `late_s` of it are on time, and the slope is refitted
        to them (least squares with the quartz prior, weighed by how much they scatter about
        it); a few rounds settle it."""
        x = np.asarray(self._x)
        y = np.asarray(self._y)
        b = float(self._theta[1]) if self.blocks > 1 else 0.0
        for _ in range(8):
            envelope = float(np.min(y - b * x))
            on_time = (y - envelope - b * x) <= self.late_s
            b_new, _ = self._slope(x[on_time], y[on_time])
            if abs(b_new - b) < 1e-7:  # 0.1 ppm
                break
            b = b_new
        envelope = float(np.min(y - b * x))
        on_time = (y - envelope - b * x) <= self.late_s
        self._theta = np.array([float(np.mean(y[on_time] - b * x[on_time])), b])
        self.late_blocks = int(np.count_nonzero(~on_time))

    def _slope(self, x: FloatArray, y: FloatArray) -> tuple[float, float]:
        """Least-squares slope shrunk towards 0 by the quartz prior, bounded by `max_drift`, and
        the blocks' scatter about it (robust: 1.48 median absolute deviations, at least
        `BLOCK_SCATTER_S`, 1 ms while they are few): the more they scatter, the more device time
        the drift needs."""
        if len(x) < 2:
            return 0.0, BLOCK_SCATTER_S
        dx = x - np.mean(x)
        dy = y - np.mean(y)
        raw = float(np.dot(dx, dy) / np.dot(dx, dx)) if np.dot(dx, dx) > 0 else 0.0
        residual = dy - raw * dx
        mad = 1.4826 * float(np.median(np.abs(residual - np.median(residual))))
        # A few blocks cannot say how much they scatter: the loaded machine's 1 ms, weighed as
        # SCATTER_PRIOR_BLOCKS blocks, until they are many.
        n, k = len(x), SCATTER_PRIOR_BLOCKS
        scatter = max(BLOCK_SCATTER_S, float(np.sqrt((n * mad**2 + k * 0.001**2) / (n + k))))
        prior = (scatter / (DRIFT_PRIOR_PPM * 1e-6)) ** 2  # in s^2 of device time
        b = float(np.dot(dx, dy) / (np.dot(dx, dx) + prior))
        return float(np.clip(b, -self.max_drift, self.max_drift)), scatter

    def to_host(self, device_s: npt.ArrayLike) -> FloatArray:
        """Host seconds for device seconds (arrays welcome)."""
        ref = self._ref or 0.0
        d = np.asarray(device_s, dtype=float)
        x = d - ref
        return np.asarray(d + self._theta[0] + self._theta[1] * x, dtype=float)


def host_from_map(device_s: npt.ArrayLike, clock_map: dict[str, float]) -> FloatArray:
    """Host seconds for device seconds through a map stored by `ClockAligner.as_dict`."""
    d = np.asarray(device_s, dtype=float)
    x = d - float(clock_map["device_ref_s"])
    drift = float(clock_map["drift_ppm"]) * 1e-6
    return np.asarray(d + float(clock_map["offset_s"]) + drift * x, dtype=float)


def resample(src_t: npt.ArrayLike, values: npt.ArrayLike, dst_t: npt.ArrayLike) -> FloatArray:
    """Linear interpolation of values (n,) or (n, k) at dst_t; NaN outside the source span.

    No extrapolation: a frame outside the goniometer's span has no reference angle, and saying
    so (NaN) is safer than inventing one.
    """
    t = np.asarray(src_t, dtype=float)
    v = np.asarray(values, dtype=float)
    q = np.asarray(dst_t, dtype=float)
    cols = v.reshape(len(t), -1)
    out = np.column_stack([np.interp(q, t, c, left=np.nan, right=np.nan) for c in cols.T])
    return out.reshape((len(q), *v.shape[1:]))


def angles_at(
    samples: Sequence[AngleSample], aligner: ClockAligner, host_t_s: npt.ArrayLike
) -> FloatArray:
    """Both goniometer channels (m, 2) at host times, through the aligned device clock."""
    dev = np.fromiter((s.device_time_s for s in samples), dtype=float, count=len(samples))
    ang = np.array([s.angle_deg for s in samples], dtype=float).reshape(-1, 2)
    return resample(aligner.to_host(dev), ang, host_t_s)
