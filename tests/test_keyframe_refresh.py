"""Keyframe refresh: after calibration, a stale keyframe is re-taken from the current frame.

Speckle renews over minutes (elevational micro-movement), so a keyframe taken during calibration
stops being able to pin its points to their tissue, and registering against it pulls them off
(docs/drift.md). These tests check the mechanism (when a keyframe is re-taken, and when it is
not) and its point: on a phantom whose speckle renews, points stay on their tissue with it and
drift without it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from firmware_py.estimation.tracking import Keyframes, PointTracker, TrackerConfig
from sim_devices.phantom import Phantom, PhantomConfig

from .synthetic import texture, warp

CONFIG = TrackerConfig(max_corners=200, border_px=30, refresh_age_s=0.5, refresh_min_agree=0.9)


def _run(tracker: PointTracker, frames: list[np.ndarray], t0_s: float) -> None:
    for i, frame in enumerate(frames):
        tracker.update(frame, t_s=t0_s + i / 63)


def test_a_stale_keyframe_is_retaken_at_the_registered_positions() -> None:
    reference = texture(256)
    tracker = PointTracker(reference, CONFIG, t_s=0.0)
    tracker.learning = False
    moved = warp(reference, dx=0.3)[0]
    _run(tracker, [moved] * 3, t0_s=1.0)  # keyframe 0 is 1 s old: re-taken on the first frame
    assert tracker.refreshes == 1  # then it is young again
    np.testing.assert_array_equal(tracker.keyframes.images[0], moved)
    assert tracker.keyframes.taken_s[0] == pytest.approx(1.0)
    shift = np.median(tracker.keyframes.points[0][:, 0] - tracker.points[:, 0])
    assert abs(shift) < 0.05  # the stored points are where the tracker has them in that image


EXPIRING = dataclasses.replace(CONFIG, refresh_age_s=0.0, expire_age_s=0.5, register_share=1)


@pytest.mark.parametrize(
    ("config", "age_setting", "counter"),
    [(CONFIG, "refresh_age_s", "refreshes"), (EXPIRING, "expire_age_s", "expiries")],
)
def test_no_retake_while_learning_young_or_switched_off(
    config: TrackerConfig, age_setting: str, counter: str
) -> None:
    """Neither refresh nor expiry re-takes a keyframe during calibration (keyframes are what
    the regression learns), while it is young, or when its age limit is 0."""
    reference = texture(256)
    moved = warp(reference, dx=0.3)[0]
    switched_off: dict[str, Any] = {age_setting: 0.0}  # a field named at run time
    for case, learning, t0_s in (
        (config, True, 1.0),
        (config, False, 0.1),
        (dataclasses.replace(config, **switched_off), False, 1.0),
    ):
        tracker = PointTracker(reference, case, t_s=0.0)
        tracker.learning = learning
        tracker.config = dataclasses.replace(case, register_while_learning=True)
        _run(tracker, [moved] * 3, t0_s)
        assert getattr(tracker, counter) == 0
        assert not np.array_equal(tracker.keyframes.images[0], moved)


def test_a_restored_tracker_counts_keyframe_ages_from_its_first_live_frame() -> None:
    reference = texture(256)
    keyframes = Keyframes()
    keyframes.add(reference, PointTracker(reference, CONFIG).points)  # taken at t = 0
    tracker = PointTracker.from_keyframes(keyframes, CONFIG, t_s=1000.0)
    tracker.reacquire(reference)
    _run(tracker, [reference] * 3, t0_s=1000.0)
    assert tracker.refreshes == 0  # not 1000 s old: the model file's times mean nothing live
    _run(tracker, [reference] * 3, t0_s=1001.0)
    assert tracker.refreshes == 1


def _tissue_error_px(refresh_age_s: float) -> tuple[float, int]:
    """Median distance of the points from their tissue after 44 s of fast-renewing speckle
    (6 correlation lengths a minute: the phantom's realistic 10 minutes, compressed), and the
    registrations rejected on the way."""
    phantom = Phantom(
        PhantomConfig(
            seed=3,
            height_px=128,
            width_px=128,
            mm_per_px=0.16,  # the speckle grain of the 256 px session (docs/drift.md)
            speckle_decorrelation=6.0,
            noise_sd=4.0,
        )
    )
    config = TrackerConfig(
        max_corners=150, min_points=20, refresh_age_s=refresh_age_s, refresh_min_agree=0.5
    )
    period_frames = 126  # a 2 s movement cycle

    def angle(i: int) -> float:
        return 30.0 * float(np.sin(2 * np.pi * i / period_frames))

    tracker = PointTracker(phantom.render(angle(0), 0.0), config, t_s=0.0)
    tissue = phantom.tissue_xy(tracker.points, angle(0), 0.0)
    for i in range(1, 63 * 44):
        if i == 4 * period_frames:  # two cycles of calibration, then the run
            tracker.learning = False
        tracker.update(phantom.render(angle(i), i / 63), t_s=i / 63)
    error = np.linalg.norm(phantom.tissue_xy(tracker.points, angle(i), i / 63) - tissue, axis=1)
    return float(np.median(error[tracker.healthy])), tracker.disagreements


def test_refresh_keeps_points_nearer_their_tissue_while_speckle_renews() -> None:
    (without, rejected_without), (with_refresh, rejected_with) = (
        _tissue_error_px(0.0),
        _tissue_error_px(4.0),
    )
    # Measured: 1.84 px without, 1.34 px with; 5012 and 185 registrations rejected.
    assert with_refresh < 0.8 * without
    assert rejected_with < 0.1 * rejected_without


def test_an_expired_keyframe_is_retaken_at_the_frame_to_frame_positions_unregistered() -> None:
    reference = texture(256)
    tracker = PointTracker(reference, EXPIRING, t_s=0.0)
    tracker.learning = False
    moved = warp(reference, dx=0.3)[0]
    step = tracker.update(moved, t_s=1.0)  # keyframe 0 is 1 s old: it expires on this frame
    assert (tracker.expiries, step.registered) == (1, 0)
    np.testing.assert_array_equal(tracker.keyframes.images[0], moved)
    np.testing.assert_array_equal(tracker.keyframes.points[0], tracker.points)
    assert tracker.keyframes.taken_s[0] == pytest.approx(1.0)
    step = tracker.update(moved, t_s=1.0 + 1 / 63)  # young again: registered from
    assert (tracker.expiries, step.registered) == (1, tracker.n_healthy)
