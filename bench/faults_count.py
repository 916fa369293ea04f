"""What a fault-matrix row counts, from what each loop iteration put on the wire.

Shared by the real-clip rows (bench/faults_clips.py) and the simulator rows
(bench/faults_sim.py): each resolves every iteration of its run against its references (the
clean run's angle for the same time, the measured or true angle, the image's age) into a
`Sent`, and `count` turns a run of them into the row's figures. Pure functions, so that the
harness's own arithmetic is tested apart from the loop (tests/test_bench_faults.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

THRESHOLD_DEG = 5.0  # a Valid angle further than this from its reference is wrong
FALLBACK_AGE_BOUND_S = 2 / 63  # when LoopConfig has no image age bound (about 2 frame periods)


@dataclass(frozen=True, slots=True)
class Sent:
    """One loop iteration, resolved against the references of its time."""

    frame: bool  # a frame arrived (False: a read timeout)
    in_window: bool  # the iteration is one of the fault's
    valid: bool  # the angle frame on the wire was flagged Valid (False: none was sent)
    angle_deg: float  # what that angle frame carried (nan: none was sent)
    clean_deg: float = math.nan  # the clean run's angle for the same time (nan: none)
    truth_deg: float = math.nan  # the measured (real clips) or true (simulator) angle
    age_s: float = math.nan  # how old the image was when its angle was sent (nan: unknown)


def age_bound_s(config: object) -> tuple[float, str]:
    """The loop's image age bound (`LoopConfig.max_age_s`, 2 frame periods), and where it came
    from; 2 / 63 s, said so, for a configuration without one."""
    for name in ("max_age_s",):
        value = getattr(config, name, None)
        if isinstance(value, int | float) and math.isfinite(value) and value > 0:
            return float(value), f"LoopConfig.{name}"
    return FALLBACK_AGE_BOUND_S, "2/63 s (LoopConfig has no image age bound)"


def _flagged_not_valid(s: Sent) -> bool:
    return not s.valid and math.isfinite(s.angle_deg)  # on the wire the angle is always finite


def _far(a: float, b: float, threshold_deg: float) -> bool:
    return math.isfinite(a) and math.isfinite(b) and abs(a - b) > threshold_deg


def count(
    sent: Sequence[Sent],
    bound_s: float,
    threshold_deg: float = THRESHOLD_DEG,
) -> dict[str, Any]:
    """The row's figures. Detection and recovery are counted in loop iterations (a frame or a
    read timeout each): from the fault's first iteration to the first angle frame flagged not
    Valid, and from the first iteration after the fault to the first Valid one (None: it never
    happened). An iteration that sent no angle frame (a read timeout, not yet stale) is
    counted, but neither detects nor recovers."""
    onset = next((i for i, s in enumerate(sent) if s.in_window), None)
    end = None
    if onset is not None:
        end = next((i for i in range(onset, len(sent)) if not sent[i].in_window), None)
    detect = recover = None
    if onset is not None:
        detect = next(
            (i - onset for i in range(onset, len(sent)) if _flagged_not_valid(sent[i])), None
        )
    if end is not None:
        recover = next((i - end for i in range(end, len(sent)) if sent[i].valid), None)
    valid = [s for s in sent if s.valid]
    off_clean = [abs(s.angle_deg - s.clean_deg) for s in valid if math.isfinite(s.clean_deg)]
    outside = [s for s in sent if s.frame and not s.in_window]
    inside = [s for s in sent if s.in_window]
    return {
        "iterations": len(sent),
        "frames": sum(s.frame for s in sent),
        "window_iterations": len(inside),
        "detect_iterations": detect,
        "recover_iterations": recover,
        "valid": len(valid),
        "valid_in_window": sum(s.valid for s in inside),
        "wrong_vs_clean": sum(_far(s.angle_deg, s.clean_deg, threshold_deg) for s in valid),
        "wrong_vs_truth": sum(_far(s.angle_deg, s.truth_deg, threshold_deg) for s in valid),
        "stale_valid": sum(s.age_s > bound_s + 1e-9 for s in valid),
        "max_valid_error_vs_clean_deg": max(off_clean, default=0.0),
        "max_valid_age_s": max((s.age_s for s in valid if math.isfinite(s.age_s)), default=0.0),
        "valid_share_outside": (
            sum(s.valid for s in outside) / len(outside) if outside else math.nan
        ),
    }
