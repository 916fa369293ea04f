"""Guided trials in memory, small and fast: a texture that slides and stretches with the angle.

Each trial follows the paper's kind of target (a sine about 0 deg, amplitude per cycle from
20/40/60 deg) with a short period so that a trial is a few hundred frames, and has its times
from 0, as session trials do. The image moves linearly with `image_angle_deg`, while the
goniometer reads `angle_deg`: the two differ only where a test makes them (an offset, noise,
a stuck goniometer) to build a model that should be refused. The stretch (as muscle deforms)
keeps the angle learnable by relative features, which ignore a pure slide by design.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from firmware_py.calibration.guided import GuidedPlan
from firmware_py.calibration.session_file import SessionWriter
from firmware_py.estimation.recording import ArrayRecording
from hal.types import AngleSample, Frame

from .synthetic import texture, warp

FS_HZ = 63.0
PERIOD_S = 1.0
SIZE = 128


def target_deg(t_s: npt.NDArray[np.float64], amplitudes: list[float]) -> npt.NDArray[np.float64]:
    cycle = np.minimum((t_s // PERIOD_S).astype(int), len(amplitudes) - 1)
    amplitude: npt.NDArray[np.float64] = np.asarray(amplitudes, dtype=np.float64)[cycle]
    return amplitude * np.sin(2 * np.pi * t_s / PERIOD_S)


def trial(
    index: int,
    n_cycles: int = 5,
    seed: int = 0,
    image_scale: float = 1.0,
    angle_offset_deg: float = 0.0,
    angle_noise_deg: float = 0.0,
    stuck_goniometer: bool = False,
) -> ArrayRecording:
    """Trial `index` of one participant (one texture, so trials share the model's points)."""
    rng = np.random.default_rng(seed * 100 + index)
    amplitudes = list(rng.choice([20.0, 40.0, 60.0], n_cycles))
    t_s = np.arange(int(n_cycles * PERIOD_S * FS_HZ)) / FS_HZ
    image_angle = image_scale * target_deg(t_s, amplitudes)
    base = texture(SIZE + 40, seed)
    images = np.stack(
        [
            warp(base, dx=a / 10.0, stretch_x=1.0 + a / 300.0)[0][20 : 20 + SIZE, 20 : 20 + SIZE]
            for a in image_angle
        ]
    )
    angle = image_angle + angle_offset_deg + angle_noise_deg * rng.standard_normal(len(t_s))
    if stuck_goniometer:  # reads one value whatever the wrist does
        angle = np.full_like(t_s, 3.0)
    return ArrayRecording(f"trial{index + 1}", t_s, angle, images)


def write_session(
    root: Path,
    trials: list[ArrayRecording],
    participant: str = "p01",
    settings: dict[str, float] | None = None,
    mm_per_px: float = 0.1,
    redone: tuple[int, ...] = (),
    goniometer_holes: dict[int, tuple[float, float]] | None = None,
) -> Path:
    """`trials` recorded through the real `SessionWriter`, back to back with 2 s of rest.

    Frames arrive 2 ms after their device time, goniometer samples (500 Hz, the trial's angle
    interpolated) 1 ms after theirs, both on a host clock 5 s ahead. Trials whose position is in
    `redone` are recorded twice, the first take marked "redone" (so training must skip it).
    `goniometer_holes` maps a trial's position to a (start, end) in trial seconds without
    goniometer samples (a stalled adapter or host).
    """
    host0_ns = 5_000_000_000
    t0 = 0.0
    seq = 0
    with SessionWriter(root, {"participant_id": participant}) as writer:
        for i, rec in enumerate(trials):
            # The plan of as many cycles as the trial has: a trial shorter than its plan is one
            # that lost its end, and reads back lossy.
            cycles = round(len(rec.t_s) / FS_HZ / PERIOD_S)
            first, last = (2, 1) if cycles >= 4 else (0, 0)
            plan = GuidedPlan(len(trials), cycles, PERIOD_S, drop_first=first, drop_last=last)
            for take in range(2 if i in redone else 1):
                start_ns = host0_ns + round(t0 * 1e9)
                number = writer.begin_trial(i, plan.trial(i), start_host_ns=start_ns)
                for t, image in zip(rec.t_s, rec.images, strict=True):
                    device_s = t0 + float(t)
                    host_ns = host0_ns + round((device_s + 0.002) * 1e9)
                    frame = Frame(
                        seq, device_s, host_ns, image, mm_per_px, mm_per_px, settings or {}
                    )
                    writer.add_frame(frame)
                    seq += 1
                gonio_t = np.arange(0.0, float(rec.t_s[-1]) + 0.01, 1 / 500)
                hole = (goniometer_holes or {}).get(i, (np.inf, np.inf))
                for n, (t, a) in enumerate(
                    zip(gonio_t, np.interp(gonio_t, rec.t_s, rec.angle_deg), strict=True)
                ):
                    if hole[0] <= t < hole[1]:
                        continue
                    device_s = t0 + float(t)
                    host_ns = host0_ns + round((device_s + 0.001) * 1e9)
                    writer.add_angle(AngleSample(n, device_s, host_ns, (float(a), 0.0)))
                writer.end_trial("complete")
                if take == 0 and i in redone:
                    writer.set_trial_status(number, "redone")
                t0 += float(rec.t_s[-1]) + 2.0
    return root
