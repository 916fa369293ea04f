"""Clock alignment with the goniometer's clock 50 ppm fast and 2.5 s off (fault "clock_drift").

The real driver reads the simulated adapter through its URL in fast mode, whose virtual host
clock is true time plus a transport delay of 1 ms + exponential(2 ms) per 4 ms chunk. The
adapter samples the simulated participant (`sim_devices.session`): true angle plus 0.3 deg
RMS sensor noise. Frame times here are host times on that clock, so the aligned goniometer
angle at the frame times can be compared with `participant.true_angle_deg` directly.

Residual, stated (seed 0, frames over 49 s): aligned minus true angle 0.218 deg RMS, 0.95 deg
at worst, nearly all of it the sensor noise. The clock map's share, measured by resampling the
noise-free angle the same way, is 0.048 deg RMS (0.12 at worst; asserted < 0.08 RMS,
< 0.15 max): the map is late by the 1 ms minimum delay that no timestamp can reveal.
Without alignment (device time taken as host time) the error is tens of degrees.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from hal.clock import ClockAligner, angles_at, resample
from hal.goniometer import Goniometer, GoniometerConfig
from hal.types import AngleSample
from sim_devices.session import SimulatedSession


def test_aligned_angle_matches_truth_at_frame_times_despite_drift_and_offset(
    session: SimulatedSession,
) -> None:
    core, url = session.goniometer_url(faults=frozenset({"clock_drift"}))
    assert (core.clock_ppm, core.clock_offset_s) == (50.0, 2.5)
    config = GoniometerConfig(url, calibration=core.exact_calibration())
    samples: list[AngleSample] = []
    aligner = ClockAligner()
    with Goniometer(config, clock_ns=core.clock.now_ns) as g:
        g.start()
        while len(samples) < 60_000:  # one minute at 1 kHz
            batch = g.read_available(timeout_s=1.0)
            aligner.add_samples(batch)  # online: the estimate improves as samples come
            samples += batch

    assert abs(aligner.drift_ppm + 50.0) < 2.0
    assert abs(aligner.offset_s + 2.5 - 0.001) < 0.0005  # -2.5 s, late by the 1 ms minimum delay

    frame_t = np.arange(10.0, 59.0, 1 / 63.0)  # frames over the last 49 s, on the host clock
    truth = session.true_angle_deg(frame_t)
    aligned = angles_at(samples, aligner, frame_t)[:, 0]
    rms = float(np.sqrt(np.mean((aligned - truth) ** 2)))
    worst = float(np.max(np.abs(aligned - truth)))
    # The alignment's share: the same resampling of the noise-free angle at the samples' times.
    dev = np.array([s.device_time_s for s in samples])
    ch0 = np.array([s.angle_deg[0] for s in samples])
    clean = session.true_angle_deg(core.true_time(dev))  # type: ignore[arg-type]
    share = resample(aligner.to_host(dev), clean, frame_t) - truth
    share_rms = float(np.sqrt(np.mean(share**2)))
    print(
        f"aligned - true: {rms:.3f} deg RMS ({worst:.2f} max); alignment {share_rms:.3f} RMS "
        f"({np.max(np.abs(share)):.3f} max)"
    )
    assert rms < 0.3  # the participant's 0.3 deg sensor noise, a little less once interpolated
    assert share_rms < 0.08 and float(np.max(np.abs(share))) < 0.15, share_rms

    naive = resample(dev, ch0, frame_t)
    assert np.nanmax(np.abs(naive - truth)) > 10.0  # ignoring the clocks is not an option


def test_resample_does_not_extrapolate() -> None:
    out = resample([0.0, 1.0], [[0.0, 10.0], [1.0, 20.0]], [-0.5, 0.5, 1.5])
    assert np.isnan(out[0]).all() and np.isnan(out[2]).all()
    np.testing.assert_allclose(out[1], [0.5, 15.0])


def test_a_host_clock_that_has_run_for_a_day_does_not_bias_a_short_fit() -> None:
    # Host monotonic time is the time since boot: the offset is large, the recording short.
    # The fit's prior is centred on the first delay, not on 0, so its weight cannot pull it.
    rng = np.random.default_rng(1)
    dev = np.arange(0.0, 1.0, 0.001)
    host = dev + 86_400.0 + 0.001 + rng.exponential(0.002, dev.size)
    aligner = ClockAligner(block_s=0.25)
    for d, h in zip(dev, host, strict=True):
        aligner.add(float(d), float(h))
    error_s = aligner.to_host(dev) - (dev + 86_400.001)
    assert np.max(np.abs(error_s)) < 1e-4, np.max(np.abs(error_s))


def _starved_arrivals(
    rate_hz: float, pattern: str, seed: int = 3
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Device times, host arrivals and the true lower envelope of a stream read by a starved
    process: a device 40 ppm slow and 3.2 s off, 1 ms + exponential(0.5 ms) transport delay,
    and a reader that is held up. "stalls": 30 random stalls of 0.2-1.5 s (what was due
    arrives at once when it runs again). "lagging": from 40 % of the stream on, the reader
    stays 0.3-1 s behind to the end (a backlog it never catches up with, as the simulated
    bridge's ring buffer saw it: no block of that stretch is on time)."""
    rng = np.random.default_rng(seed)
    dev = np.arange(0.0, 120.0, 1 / rate_hz)
    envelope = 3.2 + dev + 40e-6 * dev + 0.001
    host = envelope + rng.exponential(0.0005, dev.size)
    if pattern == "stalls":
        for start in rng.uniform(0.0, 118.0, 30):
            end = start + rng.uniform(0.2, 1.5)
            held = (host - 3.2 >= start) & (host - 3.2 < end)
            host[held] = 3.2 + end + rng.exponential(0.0005, int(held.sum()))
    else:
        behind = dev >= 48.0
        lag = 0.3 + 0.7 * rng.random(int(behind.sum())).cumsum() / behind.sum()
        host[behind] += lag + 0.05 * rng.random(lag.size)
    return dev, np.maximum.accumulate(host), envelope  # arrivals keep their order


@pytest.mark.parametrize("rate_hz", [63.0, 1000.0])
@pytest.mark.parametrize("pattern", ["stalls", "lagging"])
@pytest.mark.parametrize("window", [1200, None])
def test_late_deliveries_of_a_starved_reader_do_not_fake_a_drift(
    rate_hz: float, pattern: str, window: int | None
) -> None:
    dev, host, envelope = _starved_arrivals(rate_hz, pattern)
    aligner = ClockAligner(window_blocks=window)
    for lo in range(0, dev.size, 16):  # in driver-sized batches, as the recorder feeds it
        aligner.add_many(dev[lo : lo + 16], host[lo : lo + 16])
    error_ms = (aligner.to_host(dev) - envelope) * 1e3
    print(f"drift {aligner.drift_ppm:.2f} ppm, map error {np.max(np.abs(error_ms)):.3f} ms, "
          f"{aligner.late_blocks} of {aligner.blocks} blocks late")  # fmt: skip
    assert abs(aligner.drift_ppm - 40.0) < 5.0
    assert np.max(np.abs(error_ms)) < 1.0
    assert aligner.late_blocks > 10  # the late blocks were seen, and left out


def test_a_device_clock_that_restarts_starts_a_new_fit() -> None:
    dev = np.arange(0.0, 20.0, 1 / 63)
    aligner = ClockAligner()
    aligner.add_many(dev, dev + 100.0 + 0.002)
    aligner.add_many(dev, dev + 130.0 + 0.002)  # rebooted 30 s later: its clock starts at 0
    assert aligner.resets == 1
    np.testing.assert_allclose(aligner.to_host(dev[:-40]), dev[:-40] + 130.002, atol=1e-4)
