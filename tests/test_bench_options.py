"""The benches' command lines: `--tracker JSON` (checked field names, applied to every tracker),
and `--help` on the benches without options; the work bound's thread switch; bench_lambda's
leave-one-recording-out score; bench_hblock's routes on one small case."""

from __future__ import annotations

import argparse
from types import ModuleType

import cv2
import numpy as np
import pytest

from bench import bench_can, bench_filters, bench_hal, bench_hblock, bench_lambda, bench_quality
from bench.bench_drift import _configs
from bench.bench_pipeline import opencv_threads, tracker_changes
from firmware_py.estimation.tracking import TrackerConfig


def test_tracker_changes_are_parsed_and_checked_by_name() -> None:
    assert tracker_changes('{"max_level": 2, "refresh_age_s": 30}') == {
        "max_level": 2,
        "refresh_age_s": 30,
    }
    for text, message in (
        ('{"max_levl": 2}', "not TrackerConfig fields: max_levl"),
        ("[2]", "a JSON object"),
        ("{max_level: 2}", "not JSON"),
    ):
        with pytest.raises(argparse.ArgumentTypeError, match=message):
            tracker_changes(text)


def test_bench_drift_applies_the_changes_to_both_trackers() -> None:
    trackers = {config.tracker for config in _configs(400, {"max_level": 2}).values()}
    assert trackers == {
        TrackerConfig(max_corners=400, max_level=2),
        TrackerConfig.long_session(max_corners=400, max_level=2),
    }
    unchanged = {config.tracker for config in _configs(400).values()}
    assert unchanged == {
        TrackerConfig(max_corners=400),
        TrackerConfig.long_session(max_corners=400),
    }


@pytest.mark.parametrize(
    "module", [bench_can, bench_hal, bench_filters, bench_lambda, bench_hblock]
)
def test_help_describes_the_bench_and_does_not_run_it(
    module: ModuleType, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        module.main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage:")  # nothing of the run printed before it
    assert f"python -m bench.{module.__name__.split('.')[-1]}" in out
    assert (module.__doc__ or "").splitlines()[0] in out
    with pytest.raises(SystemExit) as exit_info:
        module.main(["--quick"])  # an option these benches do not have
    assert exit_info.value.code == 2


def test_bench_quality_help_describes_it_and_does_not_run_it(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        bench_quality.main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: python -m bench.bench_quality")
    assert (bench_quality.__doc__ or "").splitlines()[0] in out and "--quick" in out


def test_the_more_splits_swap_calibration_and_test_or_add_run_02() -> None:
    from bench.bench_pipeline import MORE_SPLITS, SPLITS

    assert len(MORE_SPLITS) == 7
    assert len({split.name for split in (*SPLITS, *MORE_SPLITS)}) == 12
    for split, reversed_split in zip(SPLITS, MORE_SPLITS, strict=False):
        assert reversed_split.name == f"{split.name}_reversed"
        assert (reversed_split.calibrate, reversed_split.test) == (split.test, split.calibrate)
    run_02 = MORE_SPLITS[5]
    assert run_02.calibrate == ("p6_isokinetic500_02_push_01", "p6_isokinetic500_02_push_02")
    assert MORE_SPLITS[6].test == run_02.calibrate


def test_the_work_bound_gives_opencv_its_threads_back_even_on_error() -> None:
    """The work bound runs OpenCV on one thread; every timing after it needs all of them."""
    before = cv2.getNumThreads()
    with opencv_threads(1):
        assert cv2.getNumThreads() == 1
    assert cv2.getNumThreads() == before
    with pytest.raises(RuntimeError, match="mid-block"), opencv_threads(1):
        raise RuntimeError("mid-block")
    assert cv2.getNumThreads() == before


def test_the_lk_work_tail_gives_opencv_its_threads_back() -> None:
    """It runs LK on one thread, twice over the pairs; what it reports is a tail (p95 <= p99)."""
    import numpy as np

    from bench.bench_pipeline import lk_work_tail

    rng = np.random.default_rng(0)
    image = (rng.random((64, 64)) * 255).astype(np.uint8)
    moved = np.roll(image, 1, axis=1)
    points = np.array([[20.0, 20.0], [40.0, 30.0]], dtype=np.float32)
    before = cv2.getNumThreads()
    tail = lk_work_tail([(image, moved, points)] * 5, passes=2)
    assert cv2.getNumThreads() == before
    assert set(tail) == {"lk_work_p95_over_median", "lk_work_p99_over_median"}
    assert 0 < tail["lk_work_p95_over_median"] <= tail["lk_work_p99_over_median"] < float("inf")


def test_one_trial_out_predicts_each_recording_from_the_others_only() -> None:
    """Two recordings with opposite relations between features and angle: each predicted from
    the other is wrong by about twice the angle, which a score that saw it would not be."""
    rng = np.random.default_rng(0)
    features = rng.standard_normal((200, 5))
    weights = rng.standard_normal(5)
    angles = np.r_[features[:100] @ weights, -(features[100:] @ weights)]
    lams = np.array([1e-3, 1e5])
    curve = bench_lambda.one_trial_out(features, angles, [0, 100, 200], lams)
    # Small lambda: each half gets the other's (opposite) weights, error (2 y)^2 on average.
    assert curve[0] > 3.0 * np.mean(angles**2)
    # Huge lambda: each model predicts about its training recording's mean angle.
    first, second = angles[:100], angles[100:]
    means = np.r_[(first - second.mean()) ** 2, (second - first.mean()) ** 2].mean()
    assert curve[1] == pytest.approx(means, rel=0.01)


def test_bench_hblock_times_routes_that_give_one_curve() -> None:
    """The routes it times (and the one from before the shared tiles) agree on a small case."""
    case = bench_hblock.time_case(1600, 40, repeats=1, seed=0)
    assert case["curves_max_rel_diff"] < 1e-8
    assert case["auto_route"] in ("woodbury", "refit")
    assert case["lam"] > 0 and case["fit_hblock_s"] > 0
