"""From recorded sessions to training: which trials to use, and what ties the model to them.

Shared by `sonojoint train` and the calibration wizard, so that both train on the same trials
and store the same metadata (docs/models.md).
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from hal.errors import InputError

from .session_file import SessionData, TrialRecording

# The goniometer's labels are resampled to the frame times; across a longer hole in its samples
# (the driver's read time-out is 0.25 s) they would be guesses, and a model trained on them learns
# the guess. Such a trial is skipped with the reason rather than silently interpolated.
MAX_GONIOMETER_GAP_S = 0.25


def goniometer_gap_s(trial: TrialRecording) -> float:
    """The longest stretch of the trial's frames (first to last) without a goniometer sample."""
    if trial.n_frames == 0:
        return 0.0
    t0, t1 = float(trial.t_s[0]), float(trial.t_s[-1])
    times = np.sort(np.asarray(trial.angles, dtype=np.float64).reshape(-1, 3)[:, 0])
    edges = np.concatenate([[t0], times[(times > t0) & (times < t1)], [t1]])
    return float(np.max(np.diff(edges)))


def skip_reason(trial: TrialRecording) -> str | None:
    """Why training must not use this trial (None: it may): not complete, no frames, lossy
    (what it lost, and why), or a hole in the goniometer's samples."""
    if trial.status != "complete":
        return trial.status if trial.n_frames else f"{trial.status}, no frames"
    if trial.lossy and trial.delivery is not None:
        return trial.delivery.summary()
    if trial.n_frames == 0:
        return "complete, but no frame inside the goniometer's samples"
    gap = goniometer_gap_s(trial)
    if gap > MAX_GONIOMETER_GAP_S:
        return f"no goniometer sample for {gap:.2f} s: its angles would be guessed"
    return None


def usable_trials(sessions: list[SessionData]) -> tuple[list[TrialRecording], list[str]]:
    """The complete trials in recording order, and a note for each one skipped (raises, naming
    each trial and why, when none is left)."""
    trials: list[TrialRecording] = []
    skipped: list[str] = []
    for session in sessions:
        for trial in session.trials:
            why = skip_reason(trial)
            if why is None:
                trials.append(trial)
            else:
                skipped.append(f"{session.path.name}/{trial.name} ({why})")
    if not trials:
        names = ", ".join(str(s.path) for s in sessions)
        found = "; ".join(skipped) if skipped else "it holds no trial"
        raise InputError(f"no trial to train on in {names}: {found}")
    return trials, skipped


def _one(values: dict[str, Any], what: str) -> Any:
    """The single value all sessions or trials share; an error naming them when they differ."""
    distinct = {json.dumps(v, sort_keys=True) for v in values.values()}
    if len(distinct) > 1:
        listing = "; ".join(f"{k}: {v}" for k, v in values.items())
        raise InputError(f"the trials were recorded with different {what}: {listing}")
    return next(iter(values.values()))


def model_metadata(sessions: list[SessionData], trials: list[TrialRecording]) -> dict[str, Any]:
    """What ties the model to the person and the image: from the recordings themselves."""
    participant = _one(
        {str(s.path): s.metadata.get("participant_id") for s in sessions}, "participant ids"
    )
    if not participant:
        raise InputError(f"{sessions[0].path}: the session has no participant_id")
    named = {f"{t.folder.parent.name}/{t.name}": t for t in trials}
    probe = _one({k: t.settings for k, t in named.items()}, "probe settings")
    height, width = _one({k: list(t.shape) for k, t in named.items()}, "image sizes")
    mm_x, mm_y = _one({k: list(t.mm_per_px) for k, t in named.items()}, "pixel scales")
    if not (math.isfinite(mm_x) and math.isfinite(mm_y)):
        raise InputError("the trials do not record their pixel scale (mm per px)")
    return {
        "participant_id": participant,
        "probe": probe,
        "geometry": {
            "height_px": height,
            "width_px": width,
            "mm_per_px_x": mm_x,
            "mm_per_px_y": mm_y,
            "roi": None,
        },
        "sessions": [
            {
                "path": str(s.path.resolve()),
                "created_utc": s.metadata.get("created_utc"),
                "trials": [
                    {"name": t.name, "index": t.index, "recording": t.recording}
                    for t in trials
                    if t.folder.parent == s.path
                ],
            }
            for s in sessions
        ],
        "goniometer_calibration": sessions[-1].metadata.get("goniometer_calibration"),
    }
