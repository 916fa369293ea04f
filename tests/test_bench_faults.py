"""The fault matrix's harness (bench/bench_faults.py) counts right, and can fail.

On a simulated clip (no real data needed): a short simulated trial stands in for a real test
clip, through the same `run_clip` as the real splits, the real `RuntimeLoop` and virtual CAN.
What is checked is the instrument, not the loop: the clean stream compared with itself counts
nothing; frames whose image is older than the time they stand for (a stream the loop cannot
tell from a clean one) are all counted stale and, where the angle moved, wrong; a run from the
clean loop's copy at the onset gives the same figures as a run from the start.
"""

from __future__ import annotations

import dataclasses
import math
from functools import cache
from typing import Any

import numpy as np
import pytest

from bench import bench_faults
from bench.bench_faults import loop_config
from bench.bench_pipeline import calibrate
from bench.faults_clips import Case, Shown, clean_stream, run_clip
from bench.faults_count import FALLBACK_AGE_BOUND_S, Sent, age_bound_s, count
from firmware_py.estimation.estimator import Estimator, EstimatorConfig
from firmware_py.estimation.recording import ArrayRecording
from firmware_py.estimation.tracking import TrackerConfig
from firmware_py.runtime.loop import LoopConfig
from sonojoint.simulation import simulated_session

FS = 63.0
ONSET, LENGTH, LAG = 40, 30, 40  # frames


@cache
def _sim() -> tuple[Estimator, ArrayRecording]:
    """Calibrated on simulated trial 0 (128 px, 2 cycles), and 150 frames of trial 1."""
    trials = []
    for trial in simulated_session(2, seed=0, n_cycles=2, size_px=128):
        images = np.stack(list(trial.frames()))
        trials.append(ArrayRecording(trial.name, trial.t_s, trial.angle_deg, images))
    config = EstimatorConfig(tracker=dataclasses.replace(TrackerConfig(), max_corners=120))
    estimator = calibrate(trials[:1], config)
    test = trials[1]
    clip = ArrayRecording("sim-trial2", test.t_s[:150], test.angle_deg[:150], test.images[:150])
    return estimator, clip


def _case(fault: str = "frozen", frames: int = LENGTH) -> Case:
    return Case(fault, "peak", ONSET, f"{frames} frames", frames, 0.0)


def _marked(rec: ArrayRecording, case: Case) -> list[Shown]:
    """The clean stream, its window marked: nothing is wrong with these frames."""
    return [
        dataclasses.replace(s, in_window=case.onset <= i < case.onset + case.frames)
        for i, s in enumerate(clean_stream(rec))
    ]


def _late(rec: ArrayRecording, case: Case) -> list[Shown]:
    """In the window each frame shows the clean image LAG frames before the time it stands
    for: a bridge delivering every frame late with clean-looking times. The loop sees a clean
    stream, so it cannot flag these; the harness must count them."""
    out = _marked(rec, case)
    for p in range(case.onset, case.onset + case.frames):
        out[p] = dataclasses.replace(out[p], ref=p + LAG, shows=p)
    return out


def _one(case: Case, **kw: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    estimator, clip = _sim()
    bound_s, _ = age_bound_s(LoopConfig())
    result = run_clip(estimator, clip, [case], loop_config(FS), bound_s, **kw)
    (row,) = result["rows"]
    return row, result["clean"]


def test_the_clean_stream_compared_with_itself_counts_nothing() -> None:
    row, clean = _one(_case(), stream_for=_marked)
    assert clean["valid_share"] == 1.0  # the clean run itself: every frame Valid
    assert row["window_iterations"] == LENGTH and row["valid_in_window"] == LENGTH
    assert row["wrong_vs_clean"] == 0 and row["max_valid_error_vs_clean_deg"] == 0.0
    assert row["wrong_vs_truth_added"] == 0 and row["stale_valid"] == 0
    assert row["detect_iterations"] is None and row["recover_iterations"] == 0
    assert row["valid_share_outside"] == 1.0 and row["cloned"] is True


def test_late_frames_the_loop_cannot_see_are_counted_stale_and_wrong() -> None:
    row, _ = _one(_case(), stream_for=_late)
    _, clip = _sim()
    assert row["valid_in_window"] == LENGTH  # nothing in the stream says they are late
    assert row["stale_valid"] == LENGTH  # each LAG frames old, far over the bound
    angle = clip.angle_deg
    moved = np.abs(angle[ONSET + LAG :][:LENGTH] - angle[ONSET:][:LENGTH])
    assert moved.max() > 10  # the simulated wrist moves that much in LAG frames
    assert 0 < row["wrong_vs_clean"] <= LENGTH
    assert row["wrong"] == row["wrong_vs_clean"]
    assert row["max_valid_error_vs_clean_deg"] > 5.0


@pytest.mark.parametrize("fault", ["mirrored", "frozen", "blank", "jump_renumbered"])
def test_a_run_from_the_loops_copy_counts_as_a_run_from_the_start(fault: str) -> None:
    copied, _ = _one(_case(fault))
    scratch, _ = _one(_case(fault), clone=False)
    assert copied.pop("cloned") is True and scratch.pop("cloned") is False
    copied.pop("seconds"), scratch.pop("seconds")
    assert copied == scratch


def test_a_clip_the_loop_refuses_to_start_on_is_reported_not_counted() -> None:
    estimator, clip = _sim()
    # No echo on any frame: start-up tries the next frames, and refuses at the last.
    images = np.random.default_rng(0).integers(0, 4, clip.images.shape, dtype=np.uint8)
    blind = dataclasses.replace(clip, images=images)
    result = run_clip(estimator, blind, [_case()], loop_config(FS), FALLBACK_AGE_BOUND_S)
    assert "start-up registration too poor" in result["refused"]
    assert result["rows"] == [] and "clean" not in result


def test_count_detects_recovers_and_skips_iterations_that_sent_nothing() -> None:
    ok = Sent(True, False, True, 1.0, clean_deg=1.0, truth_deg=1.0, age_s=0.0)
    fault = dataclasses.replace(ok, in_window=True)
    sent = [
        ok,
        dataclasses.replace(fault, angle_deg=9.0, age_s=0.1),  # Valid, 8 deg off, stale
        dataclasses.replace(fault, valid=False, angle_deg=math.nan),  # nothing sent
        dataclasses.replace(fault, valid=False),  # flagged: detected here, 2 iterations in
        dataclasses.replace(ok, valid=False),  # after the fault, still not Valid
        dataclasses.replace(ok, angle_deg=7.0, truth_deg=0.5),  # recovered, 6.5 from truth
    ]
    c = count(sent, bound_s=0.05)
    assert (c["detect_iterations"], c["recover_iterations"]) == (2, 1)
    assert (c["wrong_vs_clean"], c["wrong_vs_truth"], c["stale_valid"]) == (2, 2, 1)
    assert c["valid_in_window"] == 1 and c["window_iterations"] == 3
    assert c["valid_share_outside"] == pytest.approx(2 / 3)
    assert count([ok, fault], bound_s=0.05)["detect_iterations"] is None  # never flagged


def test_the_age_bound_comes_from_the_loop() -> None:
    config = LoopConfig(period_s=1 / 50, max_age_periods=3.0)
    bound_s, source = age_bound_s(config)
    assert bound_s == pytest.approx(3 / 50) and source == "LoopConfig.max_age_s"
    assert age_bound_s(object()) == (FALLBACK_AGE_BOUND_S, age_bound_s(object())[1])
    assert age_bound_s(object())[1].startswith("2/63 s")


def test_help_describes_the_bench_and_does_not_run_it(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        bench_faults.main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: python -m bench.bench_faults")
    assert (bench_faults.__doc__ or "").splitlines()[0] in out
    for option in ("--quick", "--json", "--markdown", "--no-sim", "--no-clone"):
        assert option in out
