"""The tracker recovers known motion to sub-pixel, and keeps fixed-size arrays with health."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest

from firmware_py.estimation.tracking import (
    BoolArray,
    Points,
    PointTracker,
    TrackerConfig,
    configuration_distances,
)
from hal.errors import InputError

from .synthetic import texture, warp


def _expected(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    expected: np.ndarray = points @ matrix[:, :2].T + matrix[:, 2]
    return expected


@pytest.mark.parametrize(
    ("dx", "dy", "rotation_deg"),
    [(0.4, -0.7, 0.0), (3.25, 1.5, 0.0), (0.0, 0.0, 1.5), (1.2, -0.8, -2.0)],
)
def test_recovers_translation_and_rotation_to_subpixel(
    dx: float, dy: float, rotation_deg: float
) -> None:
    reference = texture(256)
    moved, matrix = warp(reference, dx, dy, rotation_deg)
    tracker = PointTracker(reference, TrackerConfig(max_corners=300, border_px=30))
    start = tracker.points.copy()
    step = tracker.update(moved)
    error = np.linalg.norm(tracker.points - _expected(start, matrix), axis=1)
    healthy = tracker.healthy
    assert step.n_healthy == healthy.sum() > 0.9 * tracker.n_points
    assert np.median(error[healthy]) < 0.1
    assert np.percentile(error[healthy], 90) < 0.3


def test_fixed_size_arrays_and_lost_points_are_marked() -> None:
    reference = texture(256)
    tracker = PointTracker(reference, TrackerConfig(max_corners=200))
    n = tracker.n_points
    # A blank frame: nothing to track, so points must not stay healthy everywhere.
    for _ in range(3):
        tracker.update(np.zeros_like(reference))
    assert tracker.points.shape == (n, 2)
    assert tracker.healthy.shape == (n,)
    # Points pushed outside the image are unhealthy.
    far, _ = warp(reference, dx=200.0)
    tracker2 = PointTracker(reference, TrackerConfig(max_corners=200))
    tracker2.update(far)
    assert tracker2.n_healthy < n


def test_new_keyframes_only_for_new_configurations() -> None:
    """Periodic motion reuses keyframes instead of piling them up."""
    reference = texture(256)
    config = TrackerConfig(max_corners=200, keyframe_spacing_px=2.0)
    tracker = PointTracker(reference, config)
    shifts = np.tile(np.linspace(0, 8, 17), 4)  # four identical sweeps of 8 px
    counts = []
    for dx in shifts:
        tracker.update(warp(reference, dx=float(dx))[0])
        counts.append(len(tracker.keyframes))
    assert counts[16] > 2  # the first sweep adds keyframes
    assert counts[-1] == counts[16]  # the repeats add none


def test_pause_reacquires_from_the_keyframe_that_looks_alike() -> None:
    reference = texture(256)
    tracker = PointTracker(reference, TrackerConfig(max_corners=200, border_px=30), t_s=0.0)
    for i, dx in enumerate(np.linspace(0, 6, 13), start=1):
        tracker.update(warp(reference, dx=float(dx))[0], t_s=i / 63)
    tracker.learning = False
    # After a 2 s pause the scene is back where it started: re-acquired from keyframe 0.
    step = tracker.update(reference, t_s=2.0)
    assert step.reacquired and step.keyframe == 0
    assert np.median(np.linalg.norm(tracker.points - tracker.keyframes.points[0], axis=1)) < 0.1
    # Time going back (a clip recorded earlier, given later) does not follow on either.
    tracker.update(warp(reference, dx=6.0)[0], t_s=2.0 + 1 / 63)
    step = tracker.update(reference, t_s=1.0)
    assert step.reacquired and step.keyframe == 0
    # Consecutive frames are not re-acquired.
    assert not tracker.update(reference, t_s=1.0 + 1 / 63).reacquired


def test_too_few_corners_is_a_clear_error() -> None:
    flat = np.full((128, 128), 90, dtype=np.uint8)
    with pytest.raises(InputError, match="trackable points"):
        PointTracker(flat)


def test_registration_from_a_keyframe_recovers_a_known_shift() -> None:
    """Registration against a keyframe corrects a start that is 1 px off."""
    reference = texture(256)
    tracker = PointTracker(reference, TrackerConfig(max_corners=300, border_px=30))
    moved, matrix = warp(reference, dx=2.3, dy=-1.1)
    expected = _expected(tracker.points, matrix).astype(np.float32)
    share = np.arange(tracker.n_points)
    target, ok = tracker._register(0, moved, share, expected + np.float32(1.0))
    error = np.linalg.norm(target - expected, axis=1)[ok]
    assert ok.mean() > 0.9
    assert np.median(error) < 0.1


def test_registration_against_a_keyframe_that_no_longer_matches_is_rejected() -> None:
    """A stale keyframe sends each point to its own false match; the spread check refuses them.

    The scene does not move, so frame-to-frame tracking is exact; keyframe 0's image is then
    swapped for an unrelated texture (all its speckle renewed) at the same point positions.
    """
    reference = texture(256)
    moved_px = {}
    for spread in (0.0, 1.0):
        config = TrackerConfig(max_corners=300, border_px=30, max_correction_spread_px=spread)
        tracker = PointTracker(reference, config)
        start = tracker.points.copy()
        tracker.learning = False
        tracker.keyframes.images[0] = texture(256, seed=7)
        for _ in range(4):  # every point registered once (a quarter a frame)
            tracker.update(reference)
        moved_px[spread] = np.linalg.norm(tracker.points - start, axis=1)
    # Measured: 10 % of the points taken to false matches without the check, 3.7 % with it.
    assert np.mean(moved_px[0.0] > 0.5) > 0.05
    assert np.mean(moved_px[1.0] > 0.5) < 0.5 * np.mean(moved_px[0.0] > 0.5)


def test_a_rejected_registration_rests_its_point_and_changes_nothing_by_it() -> None:
    """With `register_rest_turns`, a point whose registration was rejected sits out that many
    of its turns, then is tried again; a re-acquisition ends every rest at once. A rejected
    registration leaves the frame-to-frame position, so resting one moves no point: the
    tracker lands on the same points with fewer LK calls.

    As in the test above, the scene stands still and keyframe 0 no longer matches it; a zero
    tolerance rejects every registration that moves its point at all.
    """
    reference = texture(256)
    trackers = {}
    registered = {}
    for rest in (0, 2):
        config = TrackerConfig(
            max_corners=200, border_px=30, max_disagreement_px=0.0, register_rest_turns=rest
        )
        tracker = PointTracker(reference, config)
        tracker.learning = False
        tracker.keyframes.images[0] = texture(256, seed=7)
        registered[rest] = [tracker.update(reference).registered for _ in range(16)]
        trackers[rest] = tracker
    np.testing.assert_array_equal(trackers[2].points, trackers[0].points)
    np.testing.assert_array_equal(trackers[2].healthy, trackers[0].healthy)
    n_healthy = trackers[0].n_healthy
    rejected = trackers[0].disagreements / 4  # per round of 4 frames, every point once
    assert sum(registered[0][:4]) == n_healthy and rejected > 0.5 * n_healthy
    # Round 1 tries every point; rounds 2 and 3 only those accepted; round 4 all again.
    rounds = [sum(registered[2][k : k + 4]) for k in range(0, 16, 4)]
    assert rounds[0] == rounds[3] == n_healthy
    assert rounds[1] == rounds[2] < n_healthy - 0.5 * n_healthy
    assert rounds[1] == pytest.approx(n_healthy - rejected, abs=0.05 * n_healthy)
    # Re-acquired (from the stale keyframe, which loses a few points): every healthy point
    # is tried in the next round, none rests.
    healthy = trackers[2].reacquire(reference).n_healthy
    assert sum(trackers[2].update(reference).registered for _ in range(4)) == healthy


def test_a_full_keyframe_store_thins_itself_and_still_covers_late_postures() -> None:
    """Filling the store while calibrating doubles the spacing instead of freezing coverage."""
    reference = texture(256)
    config = TrackerConfig(max_corners=200, border_px=30, keyframe_spacing_px=1.0, max_keyframes=4)
    tracker = PointTracker(reference, config)
    start = tracker.points.copy()
    counts = []
    for dx in np.linspace(0.0, 12.0, 25):  # 0.5 px steps: one keyframe per 1 px at first
        tracker.update(warp(reference, dx=float(dx))[0])
        counts.append(len(tracker.keyframes))
    assert max(counts) <= 4
    assert tracker.keyframe_spacing_px == 2.0  # 12 px in 4 slots: doubled once
    np.testing.assert_array_equal(tracker.keyframes.images[0], reference)
    np.testing.assert_array_equal(tracker.keyframes.points[0], start)
    # The last posture (12 px) lies within the final spacing of a keyframe: still covered.
    _, distance = tracker.keyframes.nearest_by_points(tracker.points, tracker.healthy)
    assert distance <= tracker.keyframe_spacing_px


def test_shift_free_keyframe_distance_ignores_a_common_translation() -> None:
    rng = np.random.default_rng(0)
    base = rng.uniform(20, 200, (50, 2)).astype(np.float32)
    stretched = base.copy()
    stretched[:, 0] = 110 + 1.05 * (base[:, 0] - 110)  # the same tissue, deformed
    configurations = np.stack([base, stretched])
    slid = base + np.float32(6.0)  # the first configuration, the probe slid by 6 px
    healthy = np.ones(len(base), bool)
    raw = configuration_distances(configurations, slid, healthy, shift_free=False)
    free = configuration_distances(configurations, slid, healthy, shift_free=True)
    assert raw[0] == pytest.approx(6.0, abs=1e-4)
    assert free[0] == pytest.approx(0.0, abs=1e-4)
    assert free[1] > 0.5


@pytest.mark.parametrize("shift_free", [False, True])
def test_no_registration_from_a_keyframe_beyond_the_distance_limit(shift_free: bool) -> None:
    """A 3 px slide of the whole view is far from the only keyframe, unless the keyframe
    distance leaves the common translation out."""
    reference = texture(256)
    config = TrackerConfig(
        max_corners=200, border_px=30, max_register_distance_px=1.0, shift_free_keyframes=shift_free
    )
    tracker = PointTracker(reference, config)
    tracker.learning = False
    near = tracker.update(warp(reference, dx=0.5)[0])
    slid = tracker.update(warp(reference, dx=3.0)[0])
    assert near.registered > 0
    if shift_free:
        assert slid.registered > 0 and tracker.far_frames == 0
    else:
        assert slid.registered == 0 and tracker.far_frames == 1


def test_a_store_of_one_keyframe_stays_one() -> None:
    """Thinning keeps keyframe 0, so a full store of one cannot make room: no new keyframes."""
    reference = texture(256)
    tracker = PointTracker(reference, TrackerConfig(max_corners=200, max_keyframes=1))
    for dx in (1.0, 2.0, 3.0):
        tracker.update(warp(reference, dx=dx)[0])
    assert len(tracker.keyframes) == 1


def test_after_a_reacquire_on_its_own_the_next_frame_is_tracked_from_that_frame() -> None:
    """Start-up registration calls `reacquire` directly; the next `update` must track from
    the re-acquired frame, not from the image the tracker saw before it."""
    reference = texture(256)
    config = TrackerConfig(max_corners=200, border_px=30)
    calibrated = PointTracker(reference, config)
    restored = PointTracker.from_keyframes(calibrated.keyframes, config)
    start = restored.keyframes.points[0]
    first, _ = warp(reference, dx=4.0, dy=-3.0)
    second, matrix = warp(reference, dx=5.0, dy=-2.5)
    restored.reacquire(first)
    np.testing.assert_allclose(np.median(restored.points - start, axis=0), [4.0, -3.0], atol=0.05)
    restored.update(second)
    error = np.linalg.norm(restored.points - _expected(start, matrix), axis=1)
    assert np.median(error[restored.healthy]) < 0.1


def test_registration_waits_for_register_and_runs_once_per_tracked_frame() -> None:
    """`track` moves the points by frame-to-frame LK only; `register` then re-registers a
    share of them from the keyframe (the device sends its angle in between), once: a second
    call, or one after a re-acquisition, has nothing to do."""
    reference = texture(256)
    config = TrackerConfig(max_corners=200, border_px=30)
    tracker = PointTracker(reference, config)
    tracker.learning = False
    frame = warp(reference, dx=0.6, dy=-0.3)[0]
    tracked = tracker.track(frame)
    after_track = tracker.points.copy()
    assert tracked.registered == 0 and not tracked.reacquired
    done = tracker.register()
    assert done.registered > 0.2 * tracker.n_points  # a quarter of the points, those healthy
    assert tracker.register().registered == 0
    # The registered share starts where frame-to-frame LK left it, and may be corrected.
    moved = np.any(tracker.points != after_track, axis=1)
    assert moved.sum() <= done.registered
    # The whole frame is the two halves: a twin tracker's update lands on the same points.
    twin = PointTracker(reference, config)
    twin.learning = False
    assert twin.update(frame).registered == done.registered
    np.testing.assert_array_equal(twin.points, tracker.points)
    tracker.track(warp(reference, dx=0.8, dy=-0.3)[0])
    tracker.reacquire(frame)
    assert tracker.register().registered == 0


def test_lost_points_are_left_out_of_lk_and_the_others_land_where_a_full_pass_puts_them() -> None:
    """LK runs on the healthy points only (a lost one stays lost until re-acquisition); each
    point is tracked on its own, so the healthy points get exactly the full pass's result."""
    import cv2

    reference = texture(256)
    tracker = PointTracker(reference, TrackerConfig(max_corners=200, border_px=30))
    lost = np.arange(0, tracker.n_points, 5)
    tracker.healthy[lost] = False
    start = tracker.points.copy()
    frame = warp(reference, dx=1.3, dy=-0.4, rotation_deg=0.5)[0]
    passed: list[int] = []  # how many points each LK pass of the tracker gets
    lk_pass = tracker._lk_pass

    def counted(*args: Any, **kwargs: Any) -> tuple[Points, BoolArray]:
        passed.append(len(args[2]))  # (source, target, points, ...)
        return lk_pass(*args, **kwargs)

    tracker._lk_pass = counted  # type: ignore[method-assign]
    tracker.track(frame)
    assert passed == [tracker.n_points - len(lost)]
    c = tracker.config
    full, _, _ = cv2.calcOpticalFlowPyrLK(
        reference, frame, start, None, winSize=(c.win_size_px, c.win_size_px),
        maxLevel=c.max_level, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
    )  # fmt: skip
    full = full.reshape(-1, 2)
    healthy = tracker.healthy
    assert not healthy[lost].any() and healthy.sum() > 0.7 * tracker.n_points
    np.testing.assert_array_equal(tracker.points[healthy], full[healthy])
    np.testing.assert_array_equal(tracker.points[lost], start[lost])  # kept where they were lost


def test_a_frame_of_another_size_is_a_clear_error() -> None:
    """LK would assert deep in OpenCV: a clip of another size does not belong to this stream."""
    reference = texture(128, seed=1)
    tracker = PointTracker(reference, TrackerConfig(max_corners=100))
    with pytest.raises(
        InputError, match="a frame of 160x128 px, but the calibration's are 128x128"
    ):
        tracker.track(np.zeros((128, 160), np.uint8), 0.0)
    with pytest.raises(InputError, match="160x128"):
        tracker.reacquire(np.zeros((128, 160), np.uint8))


def test_with_no_healthy_point_the_distances_are_nan_without_a_warning() -> None:
    configurations = np.zeros((3, 4, 2), np.float32)
    points = np.ones((4, 2), np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's 0/0 warning would end up on the user's stderr
        distances = configuration_distances(configurations, points, np.zeros(4, bool), False)
    assert distances.shape == (3,) and np.isnan(distances).all()
