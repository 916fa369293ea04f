"""Per-frame checks of what the frame shows, that can withhold Valid on the very frame.

The health checks in health.py need no model (blank, frozen); these judge a frame against the
model's calibration and the frames just before it:

- **unexpected image** (`ImageContent`): the view is not the tissue the model was calibrated
  on. Two measures, both on small images so that they cost well under a millisecond:
  - *look*: the normalised correlation of the frame's thumbnail with the keyframe it
    resembles most. Each thumbnail has its row means removed first, because a B-mode image's
    brightness falls with depth alike in every column: without that, a mirrored image or another
    muscle correlates as well as the right one. Under `min_look`, and under it against the last
    frame that looked right too, the image is unexpected (over a long session the view drifts
    away from the calibration's keyframes, a frame at a time).
  - *replay*: a frame that repeats one of the last `replay_window_s` seconds almost exactly
    while it differs from the frame just before it, as a bridge replaying its buffer with fresh
    timestamps does. A live image always carries fresh speckle and electronic noise, so at
    best an older frame is as close as the previous one (a still wrist), never far closer.
    The measure is the mean absolute grey-level difference on a strided grid of pixels (no
    averaging, so that noise is kept): replay when the closest older frame is under
    `replay_ratio` times the previous frame's difference. An exact re-send, or one re-encoded
    frame by frame (MJPG), measures 0; re-encoded with inter-frame prediction (mp4v) the
    replayed frames are no closer to their originals than to each other, and only the jump at
    the replay's start shows it (loop.py, the hold after a jump).
- **low quality**: the estimate's `Quality` (quality.py) under `min_quality`: an acoustic
  shadow, lost contact, points far outside what calibration saw.
- **implausible angle**: a change of the estimate faster than `max_rate_deg_s` from the last
  estimate, or more than `max_jump_deg` off the line through the last two (only between
  consecutive tracked frames: after an interruption the angle may have moved while nothing was
  measured, and the re-verification judges that frame instead); Valid then stays off for
  `jump_hold_s` (runtime/loop.py `_implausible` says why).

Any of them withholds Valid on its frame and counts as an interruption, after which the loop
re-acquires and verifies the points before Valid returns (loop.py). The thresholds were chosen
on the real clips in ../shared/data and the simulator (docs/state_machine.md, "Thresholds").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from hal.types import GreyImage

THUMB_SIZE = 32  # side of the look thumbnails
GRID_SAMPLES = 256  # the replay check samples about this many pixels, on a strided grid


@dataclass(frozen=True, slots=True)
class PlausibilityConfig:
    min_quality: float = 0.05  # Quality.overall under this: not valid
    max_rate_deg_s: float = 1000.0  # an estimate moving faster than this between two frames
    # An estimate this far off the line through the last two (deg): on the real clips' test
    # frames the largest such departure was 2.3 deg (the 500 deg/s pushes), and 5 deg is what
    # the fault matrix calls a wrong angle.
    max_jump_deg: float = 5.0
    jump_hold_s: float = 2.0  # Valid stays off this long after a jump (loop.py, `_implausible`)
    min_look: float = 0.5  # correlation with the closest keyframe (row means removed)
    replay_window_s: float = 3.0  # how far back a replay is looked for
    replay_ratio: float = 0.05  # closest older frame / previous frame difference under this
    replay_min_gap_frames: int = 3  # older frames start this many frames back


def look_thumbnail(image: GreyImage) -> npt.NDArray[np.float32]:
    """A unit-norm thumbnail with each row's mean removed (so depth brightness cancels)."""
    small = cv2.resize(image, (THUMB_SIZE, THUMB_SIZE), interpolation=cv2.INTER_AREA)
    thumb = small.astype(np.float32)
    thumb -= thumb.mean(axis=1, keepdims=True)
    vec = thumb.ravel()
    norm = float(np.linalg.norm(vec))
    return vec / norm if norm > 0 else vec


class ImageContent:
    """Does the frame show the calibrated tissue, live? (`look` and `replay`, above.)

    Memory is fixed at start: the keyframes' thumbnails and a ring of `replay_window_s` of
    grids of about `GRID_SAMPLES` pixels each (190 x 0.5 kB at 63 Hz)."""

    def __init__(
        self, keyframes: list[GreyImage], period_s: float, config: PlausibilityConfig
    ) -> None:
        self.config = config
        self._thumbs = np.stack([look_thumbnail(k) for k in keyframes])
        height, width = keyframes[0].shape
        self._step = max(1, round(math.sqrt(height * width / GRID_SAMPLES)))
        grid_shape = keyframes[0][:: self._step, :: self._step].shape
        n = max(round(config.replay_window_s / period_s), config.replay_min_gap_frames + 1)
        self._ring = np.zeros((n, *grid_shape), dtype=np.int16)
        self._count = 0  # grids stored (the ring holds min(count, n) of them)
        self._match_age: int | None = None  # how far back the last frame's near copy was
        self._recent: npt.NDArray[np.float32] | None = None  # the last expected frame's thumb
        self._scratch = np.zeros_like(self._ring)
        self.look = math.nan  # the last frame's measures behind its verdicts (for diagnosis)
        self.replay_ratio = math.nan
        self.replayed = False  # the last frame's verdicts: a replay, unlike every keyframe
        self.unlike = False

    def judge(self, image: GreyImage) -> bool:
        """True if the frame is unexpected (unlike every keyframe, or a replay)."""
        c = self.config
        thumb = look_thumbnail(image)
        self.look = float(np.max(self._thumbs @ thumb))
        grid = image[:: self._step, :: self._step].astype(np.int16)
        self.replayed = self._replayed(grid)
        # Unlike the keyframes *and* unlike the last frame that looked right: over minutes the
        # view drifts from the calibration's (the probe slips over the skin, the speckle
        # renews) while each frame stays like the one before; a mirrored or foreign image is
        # unlike both at once.
        like_recent = self._recent is not None and float(self._recent @ thumb) >= c.min_look
        self.unlike = self.look < c.min_look and not like_recent
        if not self.unlike:
            self._recent = thumb
        n = len(self._ring)
        self._ring[self._count % n] = grid
        self._count += 1
        return self.replayed or self.unlike

    def _replayed(self, grid: npt.NDArray[np.int16]) -> bool:
        """Is `grid` far closer to a frame of the last seconds than to the previous frame?"""
        c = self.config
        self.replay_ratio = math.nan
        n = len(self._ring)
        stored = min(self._count, n)
        if stored <= c.replay_min_gap_frames or self._ring.shape[1:] != grid.shape:
            self._match_age = None
            return False
        previous = self._ring[(self._count - 1) % n]
        previous_diff = float(np.mean(np.abs(grid - previous)))
        if previous_diff <= 0:
            self._match_age = None
            return False  # the same image twice: the frozen check's case, not a replay
        # Every stored slot at once (no gather), then the recent ones masked out: the frames
        # less than `replay_min_gap_frames` back are the previous frame's neighbours.
        diff = np.subtract(self._ring[:stored], grid, out=self._scratch[:stored])
        np.abs(diff, out=diff)
        per_frame = diff.reshape(stored, -1).mean(axis=1)
        recent = (self._count - np.arange(1, c.replay_min_gap_frames)) % n
        per_frame[recent[recent < stored]] = np.inf
        slot = int(np.argmin(per_frame))
        self.replay_ratio = float(per_frame[slot]) / previous_diff
        if self.replay_ratio >= c.replay_ratio:
            self._match_age = None
            return False
        # A replay is a run: this frame and the one before it both near copies, of frames the
        # same distance back (a frame later now). One frame alone can be a coincidence (the
        # simulator's noise comes from a bank, and a posture seen seconds before can repeat
        # nearly exactly); the jump test covers a replay's first frame.
        age = (self._count - slot - 1) % n + 1
        run = self._match_age is not None and abs(age - self._match_age) <= 1
        self._match_age = age
        return run

    def forget(self) -> None:
        """After a gap or a bad frame: the frames before it are no reference for "previous"."""
        self._count = 0
        self._match_age = None
