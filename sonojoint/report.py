"""Results of a protocol as a table, as JSON, and as figures like the paper's."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from firmware_py.estimation.protocols import ProtocolResult
from hal.atomic_file import replaced_atomically, write_text_atomically


def result_table(result: ProtocolResult) -> str:
    """A per-clip table with the summary line, in the paper's style (RMSE deg, R^2)."""
    name_width = max([len(c.name) for c in result.clips] + [12])
    lines = [f"{'clip':<{name_width}}  {'role':<11} {'frames':>6}  {'RMSE deg':>8}  {'R^2':>6}"]
    for clip in result.clips:
        lines.append(
            f"{clip.name:<{name_width}}  {clip.role:<11} {clip.n_frames:>6}  "
            f"{clip.rmse_deg:>8.2f}  {clip.r2:>6.3f}"
        )
    if result.protocol == "within-trial":
        summary = (
            f"mean +/- sd over {len(result.evaluated())} trials: RMSE "
            f"{result.rmse_deg:.2f} +/- {result.rmse_sd_deg:.2f} deg, "
            f"R^2 {result.r2:.3f} +/- {result.r2_sd:.3f}"
        )
    else:
        summary = (
            f"all test frames: RMSE {result.rmse_deg:.2f} deg, R^2 {result.r2:.3f} "
            "(calibration row: fit on its own training frames)"
        )
    lines.append(summary)
    lines.append(
        f"points found {result.points_found}, kept {result.points_kept}, "
        f"{result.features}, lambda {result.lam:g}, {result.filter}, "
        f"{result.frames_per_s:.0f} frames/s"
    )
    choice = result.extra.get("lambda_choice", "fixed")
    if choice != "fixed":  # "auto": how it chose, or why it could not
        lines.append(f"lambda {result.lam:g}: {choice}")
    return "\n".join(lines)


def result_dict(result: ProtocolResult) -> dict[str, Any]:
    return {
        "protocol": result.protocol,
        "clips": [
            {
                "name": c.name,
                "role": c.role,
                "frames": c.n_frames,
                "rmse_deg": c.rmse_deg,
                "r2": c.r2,
                **_quality_summary(c.quality),
            }
            for c in result.clips
        ],
        "rmse_deg": result.rmse_deg,
        "rmse_sd_deg": result.rmse_sd_deg,
        "r2": result.r2,
        "points_found": result.points_found,
        "points_kept": result.points_kept,
        "lambda": result.lam,
        "frames_per_s": result.frames_per_s,
        "filter": result.filter,
        "features": result.features,
        **result.extra,
    }


def _quality_summary(quality: npt.NDArray[np.float64] | None) -> dict[str, float]:
    """A clip's mean and minimum quality, where its frames have one."""
    if quality is None or not np.isfinite(quality).any():
        return {}
    return {"quality_mean": float(np.nanmean(quality)), "quality_min": float(np.nanmin(quality))}


def write_json(result: ProtocolResult, path: Path) -> None:
    write_text_atomically(path, json.dumps(result_dict(result), indent=2) + "\n")


PAUSE_SHOWN_S = 0.5  # a pause in the recording, or between clips, takes this long in a plot


def laid_end_to_end(
    t_s: npt.NDArray[np.float64], series: list[npt.NDArray[np.float64]], start_s: float
) -> tuple[npt.NDArray[np.float64], list[npt.NDArray[np.float64]]]:
    """Plot times from `start_s`, each pause (a step over PAUSE_SHOWN_S and over ten frames)
    shortened to PAUSE_SHOWN_S, with a NaN in every series there: a calibration of several
    pushes separated by rests is drawn as those pushes, not as lines straight across the rests.
    """
    steps = np.diff(t_s)
    if steps.size == 0:
        return t_s - t_s[0] + start_s, series
    pause = steps > max(PAUSE_SHOWN_S, 10.0 * float(np.median(steps)))
    shown = np.concatenate([[start_s], start_s + np.cumsum(np.where(pause, PAUSE_SHOWN_S, steps))])
    breaks = np.flatnonzero(pause) + 1
    return np.insert(shown, breaks, np.nan), [np.insert(s, breaks, np.nan) for s in series]


def write_figures(result: ProtocolResult, folder: Path) -> list[Path]:
    """Angle over time (with the calibration boundary), estimated vs measured, RMSE per clip."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    # 1. Measured and estimated angle over time, clips (and the pauses in them) end to end;
    # below it, where the estimates have one, each frame's quality (docs/can.md "Quality").
    with_quality = any(c.quality is not None and np.isfinite(c.quality).any() for c in result.clips)
    if with_quality:
        fig, (ax, q_ax) = plt.subplots(
            2, 1, figsize=(10, 5.5), sharex=True, gridspec_kw={"height_ratios": [3, 1]}
        )
    else:
        fig, ax = plt.subplots(figsize=(10, 4))
    offset = 0.0
    for clip in result.clips:
        series = [clip.measured_deg, clip.estimated_deg]
        if with_quality:
            series.append(np.full(clip.n_frames, np.nan) if clip.quality is None else clip.quality)
        t, (measured, estimated, *quality) = laid_end_to_end(clip.t_s, series, offset)
        alpha = 0.5 if clip.role == "calibration" else 1.0
        ax.plot(t, measured, color="black", lw=1.0, alpha=alpha)
        ax.plot(t, estimated, color="tab:red", lw=1.0, alpha=alpha)
        if quality:
            q_ax.plot(t, quality[0], color="tab:green", lw=1.0)
        end = float(t[-1])
        if clip.role == "calibration":
            ax.axvline(end, color="tab:blue", ls="--", lw=1)
            ax.text(end, ax.get_ylim()[1], " calibration | test", va="top", color="tab:blue")
        offset = end + PAUSE_SHOWN_S
    ax.plot([], [], color="black", label="measured")
    ax.plot([], [], color="tab:red", label="estimated")
    xlabel = f"time, clips end to end, pauses shown as {PAUSE_SHOWN_S:g} s (s)"
    if with_quality:
        q_ax.set_ylim(0.0, 1.05)
        q_ax.set_ylabel("quality")
        q_ax.set_xlabel(xlabel)
    else:
        ax.set_xlabel(xlabel)
    ax.set_ylabel("angle (deg)")
    ax.set_title(f"{result.protocol}: RMSE {result.rmse_deg:.2f} deg, R^2 {result.r2:.3f}")
    ax.legend(loc="lower right")
    fig.tight_layout()
    written.append(_save(fig, folder / "angle_over_time.png"))

    # 2. Estimated against measured, evaluated frames only, with y = x.
    fig, ax = plt.subplots(figsize=(5, 5))
    evaluated = result.evaluated()
    measured = np.concatenate([c.measured_deg for c in evaluated])
    estimated = np.concatenate([c.estimated_deg for c in evaluated])
    ax.scatter(measured, estimated, s=4, alpha=0.5)
    lo = float(min(measured.min(), estimated.min()))
    hi = float(max(measured.max(), estimated.max()))
    ax.plot([lo, hi], [lo, hi], color="black", lw=1, label="y = x")
    ax.set_xlabel("measured angle (deg)")
    ax.set_ylabel("estimated angle (deg)")
    ax.set_aspect("equal")
    ax.legend()
    ax.set_title("estimated vs measured")
    fig.tight_layout()
    written.append(_save(fig, folder / "estimated_vs_measured.png"))

    # 3. RMSE per evaluated clip.
    fig, ax = plt.subplots(figsize=(max(4, 0.6 * len(evaluated) + 2), 4))
    ax.bar(range(len(evaluated)), [c.rmse_deg for c in evaluated], color="tab:gray")
    ax.set_xticks(range(len(evaluated)), [c.name for c in evaluated], rotation=30, ha="right")
    ax.set_ylabel("RMSE (deg)")
    ax.set_title("RMSE per clip")
    fig.tight_layout()
    written.append(_save(fig, folder / "rmse_per_clip.png"))
    return written


def _save(fig: Any, path: Path) -> Path:
    """`fig` as a PNG at `path`, replacing an earlier one whole or not at all; then closed."""
    import matplotlib.pyplot as plt

    try:
        with replaced_atomically(path) as temporary:
            fig.savefig(temporary, dpi=120)
    finally:
        plt.close(fig)
    return path


def plain_json(value: object) -> object:
    """`value` as strict JSON data: NaN and infinities (an R^2 that is undefined, an RMSE over
    no frames) become null, tuples lists, paths and other objects their text."""
    if isinstance(value, dict):
        return {str(k): plain_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain_json(v) for v in value]
    if isinstance(value, float | np.floating):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if value is None or isinstance(value, bool | int | str):
        return value
    return str(value)
