"""Point tracking: Shi–Tomasi corners on a reference frame, pyramidal Lucas–Kanade after it.

Frame-to-frame LK alone drifts (a few pixels per movement cycle on real muscle), and cannot
bridge a pause in the recording or a probe put back on the skin. So the tracker keeps
*keyframes*: images with the point positions it had in them. A new keyframe is stored whenever
the point configuration is farther than `keyframe_spacing_px` from every stored one (so periodic
movement reuses them instead of piling them up; a full store doubles the spacing and thins
itself, so that the whole calibration stays covered), and each frame a rotating share of the
points is re-registered by LK from the nearest keyframe, starting from the frame-to-frame estimate.
That pins the coordinates to what they were at the same posture during calibration, which is
what the regression learned. A frame is two calls: `track` (frame-to-frame LK and the health
checks) and `register` (the keyframes, the registration), so that the device can send the angle
in between (`update` is both). Where speckle renews (minutes), a keyframe stops pinning anything,
so after calibration one older than `expire_age_s` is re-taken from the current frame instead
of registered from. A jump in time (or an explicit request) re-acquires every point
from the keyframe that looks most like the new frame.

All point arrays have a fixed size, set by the reference detection; a health mask says which
points are still trusted. Points are marked unhealthy (for good, until the next re-acquisition)
when LK loses them or when they leave the image. A registration that disagrees with
frame-to-frame tracking by more than `max_disagreement_px` is rejected (the keyframe may just be
too far from this posture) and counted in `disagreements`: the cheap stand-in for a full
forward–backward check, which would double the cost of a frame and, on strong contractions,
loses most points (bench/README.md). With `register_rest_turns` a rejected point then sits out
that many turns (opt-in): rejections repeat, and a registration bound to be rejected is the
dearest LK call of a frame while it changes nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from hal.errors import InputError
from hal.types import GreyImage

Points = npt.NDArray[np.float32]  # (n, 2) x, y in pixels
BoolArray = npt.NDArray[np.bool_]

THUMB_SIZE = 48  # side of the thumbnails used to pick a keyframe by appearance


# LK stops a point once its update is under this (px): OpenCV's default. Looser is cheaper but
# biased (each stop falls short along the motion, and frame-to-frame tracking adds the
# shortfalls up): 0.03 and 0.05 cut the frame-to-frame pass by 11 and 15 % and cost 2.1 and
# 2.3 deg over the 12 real splits; 0.005 and 0.002 cost 7 and 12 % and were level (docs/drift.md).
LK_EPSILON_PX = 0.01


@dataclass(frozen=True)
class TrackerConfig:
    """Tracking parameters; defaults chosen on the simulator and the baxter-mg clips together."""

    max_corners: int = 1000  # Shi–Tomasi: at most this many points
    quality_level: float = 0.01  # Shi–Tomasi: minimum corner quality, relative to the best
    min_distance_px: float = 7.0  # Shi–Tomasi: minimum distance between corners
    block_size: int = 7  # Shi–Tomasi: neighbourhood for the corner measure
    border_px: int = 12  # ignore corners this close to the image edge
    min_points: int = 50  # fewer than this found on the reference: refuse to calibrate
    win_size_px: int = 21  # LK window
    max_level: int = 3  # LK pyramid levels above the base
    register_share: int = 4  # each frame, 1/register_share of the points are re-registered
    register_level: int = 1  # pyramid levels for registration (it starts close)
    register_iterations: int = 30  # LK iterations for registration (cost: it rarely converges)
    max_disagreement_px: float = 3.0  # registration vs frame-to-frame beyond this: rejected
    # A point whose registration was rejected sits out this many of its next turns (0 = never).
    # A rejection repeats: on the real clips 91 % of the points rejected at one turn were
    # rejected at the next, so those LK calls change nothing and cost the most (they rarely
    # converge). A point retries after its rest, and at once after a re-acquisition. Off by
    # default: 3 saves a third of registration on real frames, but one simulated 10-minute
    # session of five drifted with it (docs/drift.md, "A rejected point rests").
    register_rest_turns: int = 0
    # A registration whose correction strays more than this (px, either axis) from the median
    # correction of the points registered with it is rejected too (0 = off). Real drift moves
    # neighbouring points alike; a keyframe that no longer matches sends each point to a false
    # match of its own, and accepting those within max_disagreement_px ratchets points away.
    max_correction_spread_px: float = 0.0
    keyframe_spacing_px: float = 0.5  # new keyframe when farther than this from all others
    # Registration only from a keyframe whose configuration is within this (mean px, common
    # translation removed); farther, LK from it finds false matches within max_disagreement_px
    # and ratchets the points away, so the frame keeps its frame-to-frame positions instead.
    max_register_distance_px: float = 0.0
    # Keyframe distance without the common translation of the points (a slipping probe moves
    # them all alike; the keyframe that matters is the one at the same deformation).
    shift_free_keyframes: bool = False
    # Bounded memory (128 x 512x512 = 32 MiB). Full while calibrating: the spacing doubles and
    # the store is thinned to it, so late postures still get keyframes.
    max_keyframes: int = 128
    register_while_learning: bool = False  # on real clips registration helps only after calibration
    # After calibration, a keyframe older than this (s) whose registration agreed is re-taken
    # from the current frame at the registered positions (0 = never). Where speckle renews over
    # minutes a stale keyframe can no longer pin the tissue; on the real clips the calibration's
    # keyframes stay good and re-taking them costs accuracy, so it is off (docs/drift.md).
    refresh_age_s: float = 0.0
    refresh_min_agree: float = 0.9  # share of the registered points that must agree to refresh
    # After calibration, a keyframe older than this (s) is never registered from: where speckle
    # renews, LK from a keyframe a minute old lands no nearer the tissue than where it started,
    # and the false matches it finds within max_disagreement_px ratchet the points away
    # (docs/drift.md). The next frame that would use it re-takes it instead, from the current
    # frame at the frame-to-frame positions (0 = never). No real clip's keyframe gets that old.
    expire_age_s: float = 60.0
    gap_s: float = 0.1  # a pause longer than this (or time going back) triggers re-acquisition
    fb_check: bool = False  # full forward-backward check each frame (slow; for comparison)
    fb_max_px: float = 1.0

    @classmethod
    def long_session(cls, **overrides: Any) -> TrackerConfig:
        """Settings for sessions of many minutes, where the speckle renews (docs/drift.md).

        Keyframes are matched without the common translation, registration only runs from a
        keyframe within 1.5 px, and a keyframe whose registration agrees is re-taken after 30 s
        so that it follows the speckle (one still not re-taken expires at 60 s, as in the
        default tracker). Better on the simulator's long and full-size streams; worse on the
        short real clips, whose test postures lie far from every keyframe, so that the distance
        limit stops registration there. `overrides` replace any field.
        """
        settings: dict[str, Any] = {
            "shift_free_keyframes": True,
            "max_register_distance_px": 1.5,
            "refresh_age_s": 30.0,
        }
        return cls(**(settings | overrides))


def _thumbnail(image: GreyImage) -> npt.NDArray[np.float32]:
    small = cv2.resize(image, (THUMB_SIZE, THUMB_SIZE), interpolation=cv2.INTER_AREA)
    vec = small.astype(np.float32).ravel()
    vec -= vec.mean()
    norm = float(np.linalg.norm(vec))
    return vec / norm if norm > 0 else vec


def configuration_distances(
    configurations: npt.NDArray[np.float32],
    points: Points,
    healthy: BoolArray,
    shift_free: bool,
    out: npt.NDArray[np.float32] | None = None,
) -> npt.NDArray[np.float32]:
    """Mean |difference| (px) over the healthy points between `points` and each configuration.

    `shift_free` removes each configuration's mean offset first. The weighted sum is one
    matrix-vector product with 0/1 weights: indexing the healthy points out of every
    configuration would copy them. `out` (same shape as `configurations`) is scratch space."""
    n_healthy = int(healthy.sum())
    if n_healthy == 0:
        # No point to compare by: NaN, which compares false, so that no keyframe is added
        # for it (the 0/0 it used to be, without numpy's warning on stderr).
        return np.full(len(configurations), np.nan, dtype=np.float32)
    diff = np.subtract(configurations, points, out=out)
    if shift_free:
        shift = np.einsum("knc,n->kc", diff, healthy.astype(np.float32)) / n_healthy
        diff -= shift[:, None, :]
    np.abs(diff, out=diff)
    weights = np.repeat(healthy, 2).astype(np.float32)
    distance = diff.reshape(len(diff), -1) @ weights
    distance /= np.float32(2 * n_healthy)
    return distance


@dataclass
class Keyframes:
    """Stored images with the point positions the tracker had in them."""

    images: list[GreyImage] = field(default_factory=list)
    thumbs: list[npt.NDArray[np.float32]] = field(default_factory=list)
    taken_s: list[float] = field(default_factory=list)  # stream time each image was taken
    # All keyframes' points in one array (grown by doubling), so the per-frame search does not
    # re-stack them; `points` is a view of its filled part.
    _stack: npt.NDArray[np.float32] = field(default_factory=lambda: np.zeros((0, 0, 2), np.float32))
    _diff: npt.NDArray[np.float32] = field(default_factory=lambda: np.zeros((0, 0, 2), np.float32))

    def add(self, image: GreyImage, points: Points, t_s: float = 0.0) -> None:
        count = len(self.images)
        if count == len(self._stack):
            grown = np.zeros((max(8, 2 * count), len(points), 2), dtype=np.float32)
            if count:
                grown[:count] = self._stack[:count]
            self._stack = grown
        self._stack[count] = points
        self.images.append(image.copy())
        self.thumbs.append(_thumbnail(image))
        self.taken_s.append(t_s)

    def copy(self) -> Keyframes:
        """An independent copy, images included (`replace` changes them in place)."""
        copied = Keyframes()
        for image, points, t_s in zip(self.images, self.points, self.taken_s, strict=True):
            copied.add(image, points, t_s)
        return copied

    def replace(self, index: int, image: GreyImage, points: Points, t_s: float) -> None:
        """Re-take keyframe `index` from `image` in place: the store allocates nothing that
        outlives the call, so a long run's memory stays what calibration left."""
        np.copyto(self.images[index], image)
        self._stack[index] = points
        np.copyto(self.thumbs[index], _thumbnail(image))
        self.taken_s[index] = t_s

    @property
    def points(self) -> npt.NDArray[np.float32]:
        """(K, n, 2): the point positions in each keyframe."""
        return self._stack[: len(self.images)]

    def __len__(self) -> int:
        return len(self.images)

    def nearest_by_points(
        self, points: Points, healthy: BoolArray, shift_free: bool = False
    ) -> tuple[int, float]:
        """Index of the keyframe whose configuration is closest, and the mean distance in px.

        `shift_free`: each keyframe's mean offset over the healthy points is removed first."""
        if not healthy.any():
            return 0, float("inf")
        # The difference goes into a buffer kept between frames (1 MB at 128 keyframes of 1000
        # points: a fresh one each frame costs more than the arithmetic).
        count = len(self.images)
        if self._diff.shape[0] < count or self._diff.shape[1:] != points.shape:
            self._diff = np.empty_like(self._stack)
        distance = configuration_distances(
            self.points, points, healthy, shift_free, out=self._diff[:count]
        )
        best = int(np.argmin(distance))
        return best, float(distance[best])

    def thin(self, spacing_px: float, healthy: BoolArray, shift_free: bool) -> None:
        """Keep the first keyframe and each later one farther than `spacing_px` from all kept.

        Greedy in the order they were taken, so the reference (keyframe 0) always stays."""
        configurations = self.points
        keep = [0]
        for index in range(1, len(self.images)):
            kept = configurations[keep]
            distance = configuration_distances(kept, configurations[index], healthy, shift_free)
            if distance.min() > spacing_px:
                keep.append(index)
        self._stack[: len(keep)] = configurations[keep]
        self.images = [self.images[i] for i in keep]
        self.thumbs = [self.thumbs[i] for i in keep]
        self.taken_s = [self.taken_s[i] for i in keep]

    def nearest_by_look(self, image: GreyImage) -> int:
        """Index of the keyframe that looks most like `image` (normalised correlation)."""
        scores = np.asarray(self.thumbs) @ _thumbnail(image)
        return int(np.argmax(scores))


@dataclass(frozen=True)
class TrackStep:
    """What one frame did to the points."""

    n_healthy: int
    keyframe: int
    reacquired: bool
    registered: int  # points re-registered this frame


class PointTracker:
    """Tracks a fixed set of points from a reference frame through a stream of frames."""

    def __init__(
        self, reference: GreyImage, config: TrackerConfig | None = None, t_s: float | None = None
    ) -> None:
        """Detect the points on `reference` (the first calibration frame)."""
        config = config or TrackerConfig()
        points = detect_corners(reference, config)
        if len(points) < config.min_points:
            raise InputError(
                f"only {len(points)} trackable points on the reference frame (need "
                f"{config.min_points}): check the ROI and the image (gel, gain, probe contact)"
            )
        keyframes = Keyframes()
        keyframes.add(reference, points, t_s or 0.0)
        self._start(keyframes, config, t_s)

    @classmethod
    def from_keyframes(
        cls, keyframes: Keyframes, config: TrackerConfig, t_s: float | None = None
    ) -> PointTracker:
        """A tracker restored from a model file; call `reacquire` on the first live frame."""
        tracker = cls.__new__(cls)
        tracker._start(keyframes, config, t_s)
        tracker.learning = False
        tracker._restored = True  # the stored keyframes' ages start at the first live frame
        return tracker

    def _start(self, keyframes: Keyframes, config: TrackerConfig, t_s: float | None) -> None:
        self.config = config
        self.keyframes = keyframes
        self.reference = keyframes.images[0]
        self.points = keyframes.points[0].copy()
        self.n_points = len(self.points)
        self.healthy: BoolArray = np.ones(self.n_points, dtype=bool)
        # Turns each point still sits out after a rejected registration (register_rest_turns).
        self._rest_turns = np.zeros(self.n_points, dtype=np.int16)
        self.learning = True  # while calibrating, new keyframes may be added
        self._previous = self.reference
        self._previous_t_s = t_s
        self._frame_index = 0
        self._now_s = t_s or 0.0
        self._restored = False
        self._pending: GreyImage | None = None  # the frame `register` is due for
        self.refreshes = 0  # keyframes re-taken since start
        self.disagreements = 0  # registrations rejected since start: a tracking-quality signal
        # The last frame's LK residual: the median over its tracked points of LK's own error
        # (mean absolute grey-level difference of the point's window), NaN before any frame.
        self.lk_residual = math.nan
        self._lk_error: npt.NDArray[np.float32] = np.zeros(0, dtype=np.float32)
        self.far_frames = 0  # frames not registered: no keyframe near enough
        self.expiries = 0  # keyframes re-taken because they expired (TrackerConfig.expire_age_s)
        # Doubles each time the keyframe store fills while learning (TrackerConfig.max_keyframes).
        self.keyframe_spacing_px = config.keyframe_spacing_px
        self._register_criteria = (
            cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
            config.register_iterations,
            LK_EPSILON_PX,
        )
        self._lk: dict[str, Any] = {
            "winSize": (config.win_size_px, config.win_size_px),
            "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, LK_EPSILON_PX),
        }

    @property
    def n_healthy(self) -> int:
        return int(self.healthy.sum())

    def update(self, frame: GreyImage, t_s: float | None = None) -> TrackStep:
        """One whole frame: `track`, then `register` (unless the frame was re-acquired)."""
        step = self.track(frame, t_s)
        return step if step.reacquired else self.register()

    def track(self, frame: GreyImage, t_s: float | None = None) -> TrackStep:
        """Move the points onto `frame` by frame-to-frame LK, with the health checks.

        `t_s` (frame time) lets a pause trigger re-acquisition. The drift control (keyframes,
        registration) is left to `register`, so that a caller with a deadline can send its
        estimate first: the device does (runtime/loop.py), and so the offline protocols do too.
        """
        self._check_size(frame)
        # A pause, or time going back (clips given out of their recorded order): either way
        # this frame does not follow the last one.
        step_s = None if t_s is None or self._previous_t_s is None else t_s - self._previous_t_s
        gap = step_s is not None and (step_s > self.config.gap_s or step_s < 0)
        self._previous_t_s = t_s
        self._frame_index += 1
        # Without frame times, the nominal frame period keeps the keyframes' ages.
        self._now_s = t_s if t_s is not None else self._now_s + 1.0 / 63.0
        if self._restored:
            self.keyframes.taken_s[:] = [self._now_s] * len(self.keyframes)
            self._restored = False
        if gap and self._keyframe_looks_closer(frame):
            step = self.reacquire(frame)
        else:
            step = self._follow(frame)
        self._previous = frame
        return step

    def _check_size(self, frame: GreyImage) -> None:
        """LK needs the keyframes' size: another one is a clip or crop that does not belong."""
        if frame.shape != self.reference.shape:
            (h, w), (rh, rw) = frame.shape[:2], self.reference.shape
            raise InputError(
                f"a frame of {w}x{h} px, but the calibration's are {rw}x{rh} px: every clip of "
                "one stream needs the same size (crop them alike)"
            )

    def _keyframe_looks_closer(self, frame: GreyImage) -> bool:
        """After a pause: does some keyframe look more like `frame` than the last frame does?"""
        thumb = _thumbnail(frame)
        best = float(np.max(np.asarray(self.keyframes.thumbs) @ thumb))
        return best > float(_thumbnail(self._previous) @ thumb)

    def reacquire(self, frame: GreyImage) -> TrackStep:
        """Find every point again from the keyframe that looks most like `frame`.

        `frame` becomes the previous frame, so that the next `update` tracks from it: called
        on its own (start-up registration), it must not leave frame-to-frame LK starting from
        an older image with points placed for this one."""
        self._check_size(frame)
        index = self.keyframes.nearest_by_look(frame)
        moved, ok = self._lk_pass(self.keyframes.images[index], frame, self.keyframes.points[index])
        self.lk_residual = self._median_error(ok)
        self.points = moved
        self.healthy = ok & self._inside(moved)
        self._rest_turns[:] = 0
        self._previous = frame
        self._pending = None  # every point was just found from a keyframe: nothing to register
        return TrackStep(self.n_healthy, index, True, self.n_points)

    def _follow(self, frame: GreyImage) -> TrackStep:
        c = self.config
        # A lost point stays lost until the next re-acquisition, so LK runs on the healthy
        # points only: each point is tracked on its own, the others' results are the same.
        alive = np.flatnonzero(self.healthy)
        moved = self.points.copy()
        ok = np.zeros(self.n_points, dtype=bool)
        self.lk_residual = math.nan
        if alive.size:
            start = self.points[alive]
            tracked, ok_alive = self._lk_pass(self._previous, frame, start)
            self.lk_residual = self._median_error(ok_alive)
            if c.fb_check:
                back, ok_back = self._lk_pass(frame, self._previous, tracked)
                ok_alive &= ok_back & (np.abs(back - start).max(axis=1) <= c.fb_max_px)
            moved[alive] = tracked
            ok[alive] = ok_alive
        healthy = self.healthy & ok & self._inside(moved)
        moved[~healthy] = self.points[~healthy]  # lost points keep their last trusted place
        self.points, self.healthy = moved, healthy
        self._pending = frame if self.learning or self._registering else None
        return TrackStep(self.n_healthy, -1, False, 0)

    @property
    def _registering(self) -> bool:
        """Does `register` re-register points now (after calibration, unless configured)?"""
        c = self.config
        return c.register_share > 0 and (c.register_while_learning or not self.learning)

    def register(self) -> TrackStep:
        """The drift control for the frame `track` last followed (nothing after a re-acquisition).

        While learning, a frame whose point configuration is new becomes a keyframe. After
        calibration, a rotating share of the points is re-registered by LK from the nearest
        keyframe, starting from their frame-to-frame positions (the module docstring).
        """
        frame, self._pending = self._pending, None
        if frame is None:
            return TrackStep(self.n_healthy, -1, False, 0)
        c = self.config
        moved, healthy = self.points, self.healthy
        registering = self._registering
        index, distance = self.keyframes.nearest_by_points(moved, healthy, c.shift_free_keyframes)
        registered = 0
        if self.learning and distance > self.keyframe_spacing_px:
            # Full: double the spacing and thin the store to it, so that the rest of the
            # calibration's postures still get keyframes within the same memory. (Thinning
            # always keeps keyframe 0, so a store of one never makes room.)
            while len(self.keyframes) >= c.max_keyframes > 1:
                self.keyframe_spacing_px *= 2
                self.keyframes.thin(self.keyframe_spacing_px, healthy, c.shift_free_keyframes)
                index, distance = self.keyframes.nearest_by_points(
                    moved, healthy, c.shift_free_keyframes
                )
        if (
            self.learning
            and distance > self.keyframe_spacing_px
            and len(self.keyframes) < c.max_keyframes
        ):
            self.keyframes.add(frame, moved, self._now_s)
            index = len(self.keyframes) - 1
        elif registering and 0 < c.max_register_distance_px < distance:
            self.far_frames += 1
        elif registering and self._older_than(index, c.expire_age_s):
            self.keyframes.replace(index, frame, moved, self._now_s)
            self.expiries += 1
        elif registering:
            share = np.arange(self._frame_index % c.register_share, self.n_points, c.register_share)
            share = share[healthy[share]]
            if c.register_rest_turns > 0:  # off by default: no per-frame work for it then
                resting = self._rest_turns[share] > 0
                self._rest_turns[share[resting]] -= 1
                share = share[~resting]
            if len(share):
                registered = len(share)
                target, ok_reg = self._register(index, frame, share, moved[share])
                correction = target - moved[share]
                agree = ok_reg & (np.abs(correction).max(axis=1) <= c.max_disagreement_px)
                if c.max_correction_spread_px > 0 and agree.any():
                    typical = np.median(correction[agree], axis=0)
                    spread = np.abs(correction - typical).max(axis=1)
                    agree &= spread <= c.max_correction_spread_px
                # Disagreement is not a loss: the keyframe may just be too far from this
                # posture for LK to reach. Keep the frame-to-frame position then.
                moved[share[agree]] = target[agree]
                if c.register_rest_turns > 0:
                    self._rest_turns[share[~agree]] = c.register_rest_turns
                n_agree = int(agree.sum())
                self.disagreements += len(share) - n_agree
                agreed = n_agree >= c.refresh_min_agree * len(share)
                if agreed and self._older_than(index, c.refresh_age_s):
                    self.keyframes.replace(index, frame, moved, self._now_s)
                    self.refreshes += 1
        return TrackStep(self.n_healthy, index, False, registered)

    def _register(
        self, index: int, frame: GreyImage, share: npt.NDArray[np.intp], initial: Points
    ) -> tuple[Points, BoolArray]:
        """LK from keyframe `index` for the points `share`, starting at `initial`."""
        return self._lk_pass(
            self.keyframes.images[index],
            frame,
            self.keyframes.points[index][share],
            initial=initial,
            level=self.config.register_level,
        )

    def _older_than(self, index: int, age_limit_s: float) -> bool:
        """Is keyframe `index` older than `age_limit_s` (0 = never; never during calibration)?"""
        return (
            age_limit_s > 0
            and not self.learning
            and self._now_s - self.keyframes.taken_s[index] > age_limit_s
        )

    def _lk_pass(
        self,
        source: GreyImage,
        target: GreyImage,
        points: Points,
        initial: Points | None = None,
        level: int | None = None,
    ) -> tuple[Points, BoolArray]:
        max_level = self.config.max_level if level is None else level
        if initial is None:
            moved, status, error = cv2.calcOpticalFlowPyrLK(
                source, target, points, None, maxLevel=max_level, **self._lk
            )
        else:  # registration: starts from the frame-to-frame estimate
            moved, status, error = cv2.calcOpticalFlowPyrLK(
                source,
                target,
                points,
                initial.copy(),
                winSize=self._lk["winSize"],
                maxLevel=max_level,
                criteria=self._register_criteria,
                flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
            )
        self._lk_error = np.asarray(error, dtype=np.float32).ravel()
        return np.asarray(moved, dtype=np.float32).reshape(-1, 2), status.ravel().astype(bool)

    def _median_error(self, found: BoolArray) -> float:
        """The median of the last LK pass's error over the points it found (NaN: none).

        The upper median for an even count: one partition, a third of np.median's time."""
        errors = self._lk_error[found]
        if not errors.size:
            return math.nan
        half = errors.size // 2
        return float(np.partition(errors, half)[half])

    def _inside(self, points: Points) -> BoolArray:
        height, width = self.reference.shape
        margin = self.config.win_size_px / 2
        x, y = points[:, 0], points[:, 1]
        inside: BoolArray = (
            (x >= margin) & (y >= margin) & (x < width - margin) & (y < height - margin)
        )
        return inside


def detect_corners(image: GreyImage, config: TrackerConfig) -> Points:
    """Shi–Tomasi corners away from the border, as a (n, 2) float32 array."""
    mask = np.zeros(image.shape, dtype=np.uint8)
    b = config.border_px
    mask[b:-b, b:-b] = 255
    corners = cv2.goodFeaturesToTrack(
        image,
        maxCorners=config.max_corners,
        qualityLevel=config.quality_level,
        minDistance=config.min_distance_px,
        mask=mask,
        blockSize=config.block_size,
    )
    if corners is None:
        return np.zeros((0, 2), dtype=np.float32)
    return np.asarray(corners, dtype=np.float32).reshape(-1, 2)
