"""The fault matrix: after common faults, does any wrong or stale angle leave flagged Valid?

The project's rule (../shared/DESIGN.md, "The trust rule"): no frame is sent Valid whose angle
may be wrong or whose image is older than the loop's age bound. This bench counts the frames
that break it, through the real `RuntimeLoop`, its state machine and virtual CAN, read back
from the wire:

- Real clips (bench/faults_clips.py): per real split (the 12 of bench_quality; `--quick`: the
  passive split's test clip), the model calibrated on the split's calibration clips as the
  benches calibrate it, each test clip replayed clean and then with each fault cut in (frozen,
  blank, shadow, mirrored, replayed 1.5 s late, D frames missing with the gap in the times or
  renumbered away) at the slowest and the fastest moment of the measured angle (isokinetic
  splits: the fastest only) for 1 frame, 0.5 s and 1 s where the clip has room.
- The simulator (bench/faults_sim.py): each of the simulated bridge's faults and its image
  faults through the real pyusb driver; the exoskeleton's heartbeat stopping; in real time,
  CPU hog processes beside the loop, and a busy bus (1 kHz of foreign frames) with the
  heartbeat stopping in the middle.

Per row: iterations to detection (from the fault's first frame to the first angle frame
flagged not Valid) and to recovery (from the first frame after it to the first Valid one);
**wrong Valid**: Valid frames more than 5 deg from the clean run's angle for the same time
(real clips; the measured angle is reported too, as the faulted run's count minus the clean
run's over the same frames), or from the simulated participant's true angle minus the clean
run's such frames (simulator), or sent while the exoskeleton had been silent for longer than
its timeout and one frame period (its two rows); **stale Valid**: Valid frames whose image was
older than the age bound (`LoopConfig.max_age_s`, 2 frame periods);
the share of frames Valid outside the fault's window. The target is 0 wrong and 0 stale Valid
frames on every row, and at least 95 % Valid on every clean clip.

Deterministic apart from the two real-time rows (and, on a loaded machine, a rare read time-out
in the simulator's fast rows: the driver's read deadline is on the wall clock). Prints a
markdown table (`--markdown FILE` writes it, with the command and the date, for
docs/state_machine.md); `--json FILE` keeps every row. The whole matrix took 367 s of CPU
(11 minutes with the load at 9 from other processes, 2 cores); `--quick` well under 2 minutes
of CPU.

Run: ``python -m bench.bench_faults [--quick] [--json FILE] [--markdown FILE] [--no-sim]``.
Real clips: Drazan, Hullfish & Baxter (2019), PeerJ 7:e7120.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.bench_pipeline import (
    MORE_SPLITS,
    PASSIVE,
    SPLITS,
    Split,
    calibrate,
    commit,
    load_split,
    machine,
    note,
)
from firmware_py.estimation.estimator import EstimatorConfig
from firmware_py.estimation.protocols import frame_rate_hz
from firmware_py.runtime.loop import LoopConfig
from hal.errors import InputError

from .faults_clips import FAULTS, plan, run_clip
from .faults_count import THRESHOLD_DEG, age_bound_s
from .faults_sim import run_sim

DURATIONS: tuple[tuple[str, float | None], ...] = (("1 frame", None), ("0.5 s", 0.5), ("1 s", 1.0))
QUICK_DURATIONS = DURATIONS[:2]
POST_S = 1.5  # each faulted run goes on this long after its fault (or to the clip's end)
CLEAN_TARGET = 0.95


def loop_config(fs_hz: float) -> LoopConfig:
    """As `sonojoint run --source video:` replays a clip (fast, stream time), without the
    exoskeleton's heartbeat (none here) and the wall-clock watchdog (meaningless faster than
    real time)."""
    return LoopConfig(
        period_s=1 / fs_hz, time_base="stream", exo_heartbeat=False, watchdog_periods=None
    )


def onsets_for(split: Split) -> tuple[str, ...]:
    """Both onsets on the passive splits; the fastest only on the isokinetic ones, whose clips
    (1-2.5 s) rest only before the push begins and after it ends."""
    return ("rest", "peak") if split.name.startswith("passive") else ("peak",)


def run_real(
    splits: Sequence[Split],
    quick: bool = False,
    clone: bool = True,
    post_s: float = POST_S,
    say: Callable[[str], None] = note,
) -> dict[str, Any]:
    durations = QUICK_DURATIONS if quick else DURATIONS
    out: dict[str, Any] = {"splits": {}, "rows": [], "skipped": []}
    for split in splits:
        t0 = time.perf_counter()
        recordings = load_split(split, None)
        n_cal = len(split.calibrate)
        try:
            estimator = calibrate(recordings[:n_cal], EstimatorConfig())
        except InputError as err:  # e.g. too few points survive the calibration
            out["splits"][split.name] = {"error": str(err)}
            say(f"{split.name}: calibration failed ({err})")
            continue
        fs = frame_rate_hz(np.concatenate([r.t_s for r in recordings[:n_cal]]))
        config = loop_config(fs)
        bound_s, _ = age_bound_s(config)
        say(f"{split.name}: calibrated, {int(estimator.kept.sum())} points "
            f"({time.perf_counter() - t0:.1f} s)")  # fmt: skip
        clips = []
        for rec in recordings[n_cal:][: 1 if quick else None]:
            onsets = ("peak",) if quick else onsets_for(split)
            cases, skipped = plan(rec, durations, onsets, FAULTS)
            for s in skipped:
                out["skipped"].append({"split": split.name, "clip": rec.name, **s})

            def progress(text: str, split_name: str = split.name) -> None:
                say(f"{split_name} {text}")

            clip = run_clip(estimator, rec, cases, config, bound_s, post_s, clone, progress)
            for row in clip.pop("rows"):
                out["rows"].append({"split": split.name, **row})
            clips.append(clip)
            if "refused" in clip:
                say(f"{split.name} {rec.name}: the loop refused to start ({clip['refused']})")
                continue
            c = clip["clean"]
            say(f"{split.name} {rec.name} clean: Valid {100 * c['valid_share']:.1f} %, "
                f"RMSE {c['rmse_deg']:.2f} deg")  # fmt: skip
        out["splits"][split.name] = {
            "points_kept": int(estimator.kept.sum()),
            "fs_hz": fs,
            "clips": clips,
            "seconds": round(time.perf_counter() - t0, 1),
        }
    return out


def run(
    splits: Sequence[Split] | None = None,
    quick: bool = False,
    sim: bool = True,
    clone: bool = True,
    post_s: float = POST_S,
    command: str = "python -m bench.bench_faults",
) -> dict[str, Any]:
    """The whole matrix; `splits` None: all 12 (`quick`: the passive one, one test clip)."""
    if splits is None:
        splits = (PASSIVE,) if quick else (*SPLITS, *MORE_SPLITS)
    before = machine()
    t0 = time.perf_counter()
    bound_s, bound_from = age_bound_s(LoopConfig())
    result: dict[str, Any] = {
        "command": command,
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "commit": commit(),
        "quick": quick,
        "threshold_deg": THRESHOLD_DEG,
        "age_bound_s": bound_s,
        "age_bound_from": bound_from,
        "post_s": post_s,
        "machine_before": before,
        "real": run_real(splits, quick, clone, post_s),
    }
    if sim:
        result["simulator"] = run_sim(bound_s, quick=quick, progress=note)
    result["machine_after"] = machine()
    result["elapsed_s"] = round(time.perf_counter() - t0, 1)
    return result


# --- the table -------------------------------------------------------------------------------


def _n(value: object) -> str:
    if value is None:
        return "never"
    if isinstance(value, float):
        return "-" if math.isnan(value) else f"{value:.1f}"
    return str(value)


def _worst_iterations(rows: Sequence[dict[str, Any]], key: str) -> str:
    values = [r[key] for r in rows]
    never = sum(v is None for v in values)
    known = [v for v in values if v is not None]
    text = str(max(known)) if known else "never"
    if never and known:
        text += f" (never: {never})"
    return text


def _pct(share: float) -> str:
    return "-" if share is None or math.isnan(share) else f"{100 * share:.0f} %"


def _worst(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    return max(
        rows,
        key=lambda r: (r["wrong"], r["stale_valid"], r["max_valid_error_vs_clean_deg"]),
    )


def real_table(rows: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        "| fault | duration | rows | detect (worst) | recover (worst) | wrong Valid vs clean "
        "(sum / worst row) | vs measured, added (rows > 0 summed) | stale Valid (sum) | "
        "largest Valid error vs clean, deg | Valid outside the fault (least) | worst row |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    order = {label: i for i, (label, _) in enumerate(DURATIONS)}
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["fault"], row["duration_label"]), []).append(row)
    for (fault, duration), group in sorted(
        groups.items(), key=lambda kv: (FAULTS.index(kv[0][0]), order[kv[0][1]])
    ):
        worst = _worst(group)
        where = "-"
        if worst["wrong"] > 0 or worst["stale_valid"] > 0:
            clip = worst["clip"].rsplit("_", 1)[-1]
            where = f"{worst['split']} push {clip}, {worst['onset_label']} (frame {worst['onset']})"
        lines.append(
            f"| {fault} | {duration} | {len(group)} | "
            f"{_worst_iterations(group, 'detect_iterations')} | "
            f"{_worst_iterations(group, 'recover_iterations')} | "
            f"{sum(r['wrong'] for r in group)} / {worst['wrong']} | "
            f"{sum(max(0, r['wrong_vs_truth_added']) for r in group)} | "
            f"{sum(r['stale_valid'] for r in group)} | "
            f"{max(r['max_valid_error_vs_clean_deg'] for r in group):.1f} | "
            f"{_pct(min(r['valid_share_outside'] for r in group))} | {where} |"
        )
    return lines


def sim_table(rows: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        "| fault | what | detect | recover | wrong Valid | stale Valid | largest Valid age, ms "
        "| Valid outside the fault | notes |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        notes = []
        if r.get("bridge_injected"):
            notes.append(
                "injected " + ", ".join(f"{k} {v}" for k, v in r["bridge_injected"].items())
            )
        if "exo_heartbeats_seen_by_link" in r:
            notes.append(f"the link read {r['exo_heartbeats_seen_by_link']} exo heartbeats")
        if r.get("watchdog_expiries"):
            notes.append(f"watchdog {r['watchdog_expiries']}")
        if "valid_age_ms" in r:
            a = r["valid_age_ms"]
            notes.append(f"Valid age p50 {_n(a['p50'])} ms, p99 {_n(a['p99'])} ms")
        lines.append(
            f"| {r['fault']} | {r['what']} | {_n(r['detect_iterations'])} | "
            f"{_n(r['recover_iterations'])} | {r['wrong']} | {r['stale_valid']} | "
            f"{1e3 * r['max_valid_age_s']:.0f} | {_pct(r['valid_share_outside'])} | "
            f"{'; '.join(notes)} |"
        )
    return lines


def clean_table(real: dict[str, Any]) -> list[str]:
    lines = [
        "| split | test clip | frames | Valid | RMSE vs measured, deg |",
        "|---|---|---|---|---|",
    ]
    for name, split in real["splits"].items():
        if "error" in split:
            lines.append(f"| {name} | (calibration failed: {split['error']}) | | | |")
            continue
        for clip in split["clips"]:
            if "refused" in clip:
                why = clip["refused"].split(":")[0]  # the message's first clause
                lines.append(f"| {name} | {clip['clip']} | {clip['frames']} | 0 % ({why}) | - |")
                continue
            c = clip["clean"]
            lines.append(
                f"| {name} | {clip['clip']} | {clip['frames']} | {_pct(c['valid_share'])} | "
                f"{c['rmse_deg']:.2f} |"
            )
    return lines


def markdown(result: dict[str, Any]) -> str:
    real: dict[str, Any] = result["real"]
    sim: dict[str, Any] = result.get("simulator") or {}
    rows = real["rows"]
    sim_rows = sim.get("rows", [])
    m0, m1 = result["machine_before"], result["machine_after"]
    out = [
        f"Fault matrix: `{result['command']}`, {result['date']}, commit {result['commit']} "
        f"({result['elapsed_s']:.0f} s; load {m0['load_avg_1min']} -> {m1['load_avg_1min']} on "
        f"{m0['cpus']} CPUs).",
        "",
        f"Wrong Valid: a Valid angle more than {result['threshold_deg']:g} deg from the clean "
        "run's angle for the same time (real clips), from the simulated participant's true angle "
        "less the clean run's own such frames (simulator), or sent while the exoskeleton had "
        "been silent for longer than its timeout + one frame period (exo rows). Stale Valid: "
        f"a Valid frame whose image was older than {1e3 * result['age_bound_s']:.1f} ms "
        f"({result['age_bound_from']}). Detect, recover: loop iterations. Each faulted run "
        f"goes on {result['post_s']:g} s after its fault, or to the clip's end. Target: 0 "
        'wrong and 0 stale Valid frames on every row. "vs measured, added": the faulted '
        "run's Valid frames more than the threshold from the measured angle, less the clean "
        "run's over the same frames (negative where the fault kept frames from being Valid; "
        "noisy where the clean run itself is near the threshold).",
        "",
    ]
    if rows:
        out += [
            f"Real clips ({len(rows)} rows; the worst of each group shown, every row in the JSON):",
            "",
            *real_table(rows),
            "",
        ]
    if sim_rows:
        out += [
            f"Simulator ({sim['size_px']} px, {sim['points_kept']} points, clean trial "
            f"{_pct(sim['clean']['valid_share'])} Valid, RMSE {sim['clean']['rmse_deg']:.2f} "
            "deg vs truth):",
            "",
            *sim_table(sim_rows),
            "",
        ]
    over = [r for r in (*rows, *sim_rows) if r["wrong"] > 0 or r["stale_valid"] > 0]
    clean_shares = [
        c["clean"]["valid_share"] if "clean" in c else 0.0  # refused to start: none Valid
        for s in real["splits"].values()
        for c in s.get("clips", [])
    ]
    out += [
        f"- Real clips: {sum(max(0, r['wrong']) for r in rows)} wrong Valid frames added, "
        f"{sum(r['stale_valid'] for r in rows)} stale Valid, over {len(rows)} rows.",
        f"- Simulator: {sum(max(0, r['wrong']) for r in sim_rows)} wrong Valid frames added, "
        f"{sum(r['stale_valid'] for r in sim_rows)} stale Valid, over {len(sim_rows)} rows.",
        f"- Rows over the target (any wrong or stale Valid frame): {len(over)} of "
        f"{len(rows) + len(sim_rows)}.",
        f"- Clean Valid share per test clip: {sum(s >= CLEAN_TARGET for s in clean_shares)} of "
        f"{len(clean_shares)} clips at >= {100 * CLEAN_TARGET:.0f} % (least "
        f"{_pct(min(clean_shares, default=math.nan))}):",
        "",
        *clean_table(real),
    ]
    scratch = sum(not r["cloned"] for r in rows)
    if scratch:
        out += ["", f"{scratch} faulted runs ran from the clip's start (the loop could not be "
                "copied at the onset, or --no-clone)."]  # fmt: skip
    if real["skipped"]:
        out += ["", f"{len(real['skipped'])} cases did not fit their clip (listed in the JSON)."]
    return "\n".join(out) + "\n"


def report(result: dict[str, Any]) -> None:
    print()
    print(markdown(result), end="")


def _plain(value: Any) -> Any:
    """JSON values: NaN and infinities as null, numpy scalars as numbers."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if hasattr(value, "item"):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m bench.bench_faults",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="the passive split's test clip, the fastest onset, 1 frame and 0.5 s; the "
        "simulator's real-time rows shorter (under 2 minutes)",
    )
    parser.add_argument("--json", type=Path, metavar="FILE", help="write every row here")
    parser.add_argument("--markdown", type=Path, metavar="FILE", help="write the table here")
    parser.add_argument("--no-sim", action="store_true", help="the real clips only")
    parser.add_argument(
        "--no-clone",
        action="store_true",
        help="run every faulted run from the clip's start instead of from the clean run's "
        "copy at the fault's onset (the same figures, several times slower)",
    )
    parser.add_argument(
        "--post",
        type=float,
        default=POST_S,
        metavar="S",
        help=f"seconds each faulted run goes on after its fault ({POST_S:g})",
    )
    args = parser.parse_args(argv)
    if not args.post >= 0:
        parser.error("--post must be >= 0")
    given = sys.argv[1:] if argv is None else list(argv)
    command = shlex.join(["python", "-m", "bench.bench_faults", *given])
    result = run(
        quick=args.quick,
        sim=not args.no_sim,
        clone=not args.no_clone,
        post_s=args.post,
        command=command,
    )
    report(result)
    text = markdown(result)
    if args.markdown is not None:
        args.markdown.write_text(text)
        print(f"wrote {args.markdown}", file=sys.stderr)
    if args.json is not None:
        args.json.write_text(json.dumps(_plain(result), indent=1, allow_nan=False) + "\n")
        print(f"wrote {args.json}", file=sys.stderr)


if __name__ == "__main__":
    main()
