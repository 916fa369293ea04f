"""The per-frame loops run BLAS on one thread (firmware_py/cores.py) and give the count back;
the stream protocol's calibration fit, between its loops, runs with the library's threads."""

from __future__ import annotations

from pathlib import Path

from threadpoolctl import threadpool_info, threadpool_limits

from firmware_py.cores import one_blas_thread
from firmware_py.estimation.estimator import EstimatorConfig
from firmware_py.estimation.protocols import stream, within_trial
from firmware_py.estimation.tracking import TrackerConfig
from hal.video import open_clip

from .synthetic import moving_clip


def blas_threads() -> set[int]:
    """The thread counts of every BLAS loaded (numpy's, SciPy's, OpenCV's)."""
    return {int(lib["num_threads"]) for lib in threadpool_info() if lib["user_api"] == "blas"}


def test_one_blas_thread_inside_and_the_count_back_after() -> None:
    with threadpool_limits(limits=2, user_api="blas"):
        assert blas_threads() == {2}
        with one_blas_thread():
            assert blas_threads() == {1}
        assert blas_threads() == {2}


def test_both_protocols_track_every_frame_on_one_blas_thread(tmp_path: Path) -> None:
    clips = [
        open_clip(moving_clip(tmp_path, "c0", n=130, t0_s=0.0)),
        open_clip(moving_clip(tmp_path, "c1", n=60, t0_s=130 / 63)),
    ]
    # "auto" with 0.3 s blocks and gaps: the 130-frame calibration (2.1 s) is long enough for
    # h-block CV, which calls progress with 0 from the fit.
    config = EstimatorConfig(
        tracker=TrackerConfig(max_corners=100), lam="auto", cv_block_s=0.3, cv_gap_s=0.3
    )
    seen: list[set[int]] = []
    in_fit: list[set[int]] = []

    def frames_seen(n: int) -> None:
        (seen if n else in_fit).append(blas_threads())

    with threadpool_limits(limits=2, user_api="blas"):
        stream(clips, 1, config, progress=frames_seen)
        assert blas_threads() == {2}
        n_stream = len(seen)
        within_trial(clips, config, 0.2, progress=lambda n: seen.append(blas_threads()))
        assert blas_threads() == {2}
    assert n_stream > 0 and len(seen) > n_stream
    assert all(counts == {1} for counts in seen)
    # The fit between the stream's two loops is one large job: the library's threads.
    assert in_fit and all(counts == {2} for counts in in_fit)
