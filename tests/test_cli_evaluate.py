"""`sonojoint evaluate` end to end: outputs, and one clear line for every bad input."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sonojoint.cli import main

from .synthetic import moving_clip


@pytest.fixture()
def stream_clips(tmp_path: Path) -> list[Path]:
    return [
        moving_clip(tmp_path, "c0", n=130, t0_s=0.0),
        moving_clip(tmp_path, "c1", n=60, t0_s=130 / 63),
    ]


def test_writes_json_figures_and_model(
    stream_clips: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    code = main(
        [
            "evaluate",
            *map(str, stream_clips),
            "--calibrate",
            "1",
            "--max-points",
            "200",
            "--json",
            str(out / "r.json"),
            "--report",
            str(out / "fig"),
            "--save-model",
            str(out / "m.npz"),
        ]
    )
    assert code == 0
    data = json.loads((out / "r.json").read_text())
    assert data["protocol"] == "stream"
    assert [c["name"] for c in data["clips"]] == ["c0", "c1"]
    for key in ("rmse_deg", "r2", "points_found", "points_kept", "lambda", "frames_per_s"):
        assert key in data
    assert data["rmse_deg"] < 1.5
    calibration, test = data["clips"]
    assert "quality_mean" not in calibration  # the fit on its own frames: nothing to judge
    assert 0 <= test["quality_min"] <= test["quality_mean"] <= 1
    assert sorted(p.name for p in (out / "fig").iterdir()) == [
        "angle_over_time.png",
        "estimated_vs_measured.png",
        "rmse_per_clip.png",
    ]
    assert (out / "m.npz").stat().st_size > 0
    assert "RMSE" in capsys.readouterr().out


def _error_line(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0]
    return err[0]


def test_missing_video(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    line = _error_line(
        capsys, ["evaluate", str(tmp_path / "x.mp4"), str(tmp_path / "y.mp4"), "--calibrate", "1"]
    )
    assert "no such video" in line


def test_calibrate_not_smaller_than_clip_count(
    stream_clips: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    line = _error_line(capsys, ["evaluate", *map(str, stream_clips), "--calibrate", "2"])
    assert "--calibrate 2" in line


def test_roi_outside(stream_clips: list[Path], capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["evaluate", *map(str, stream_clips), "--calibrate", "1", "--roi", "0,0,500,500"]
    assert "outside" in _error_line(capsys, argv)


def test_too_few_trackable_points(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import numpy as np

    from .synthetic import write_clip

    flat = [np.full((64, 64), 100, np.uint8)] * 5
    paths = [
        write_clip(tmp_path, f"f{i}", flat, np.arange(5) / 63 + i, np.zeros(5)) for i in range(2)
    ]
    line = _error_line(capsys, ["evaluate", *map(str, paths), "--calibrate", "1"])
    assert "trackable points" in line


def test_zero_phase_filter_refused_for_the_causal_stream(
    stream_clips: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["evaluate", *map(str, stream_clips), "--calibrate", "1", "--filter", "zerophase"]
    assert "causal" in _error_line(capsys, argv)


def test_save_model_needs_calibrate(
    stream_clips: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [
        "evaluate",
        *map(str, stream_clips),
        "--within-trial",
        "--save-model",
        str(tmp_path / "m"),
    ]
    assert "--calibrate" in _error_line(capsys, argv)


@pytest.mark.parametrize(
    ("flags", "features"),
    [
        (["--no-relative-features", "--no-clean"], "points"),  # the paper's features
        (["--features", "field"], "field"),
    ],
)
def test_feature_options_reach_the_saved_model(
    stream_clips: list[Path], tmp_path: Path, flags: list[str], features: str
) -> None:
    from firmware_py.estimation.model_file import load_model

    path = tmp_path / "m.npz"
    argv = ["evaluate", *map(str, stream_clips), "--calibrate", "1", "--max-points", "200"]
    assert main([*argv, *flags, "--save-model", str(path), "--json", str(tmp_path / "r.json")]) == 0
    model = load_model(path)
    assert model.features == features
    assert model.relative_features == (features == "field")
    assert (model.field is None) == (features == "points")
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["rmse_deg"] < 5.0
    assert report["features"] == (
        "absolute points, common scale"
        if features == "points"
        else "field features (relative, 8x8 nodes), common scale"
    )


def test_the_feature_scale_and_its_lambda_reach_the_saved_model_and_the_report(
    stream_clips: list[Path], tmp_path: Path
) -> None:
    from firmware_py.estimation.estimator import COMMON_SCALE_LAMBDA, PAPER_LAMBDA
    from firmware_py.estimation.model_file import load_model

    path, report_path = tmp_path / "m.npz", tmp_path / "r.json"
    argv = ["evaluate", *map(str, stream_clips), "--calibrate", "1", "--max-points", "200"]
    for flags, lam, common in (
        ([], COMMON_SCALE_LAMBDA, True),
        (["--no-common-scale"], PAPER_LAMBDA, False),
    ):
        assert main([*argv, *flags, "--save-model", str(path), "--json", str(report_path)]) == 0
        model = load_model(path)
        assert model.ridge.lam == lam
        scales = set(model.ridge.feature_std[~model.ridge.constant])
        assert (len(scales) == 1) == common  # one scale for all, or one per feature
        report = json.loads(report_path.read_text())
        assert report["features"].endswith(", common scale" if common else ", per-feature scale")
        assert report["lambda"] == lam
        assert report["rmse_deg"] < 5.0
    # An explicit --lam wins over the scale's own lambda.
    assert main([*argv, "--no-common-scale", "--lam", "3", "--json", str(report_path)]) == 0
    assert json.loads(report_path.read_text())["lambda"] == 3.0


def test_a_pause_inside_a_clip_is_drawn_as_a_break_not_a_line() -> None:
    from sonojoint.report import PAUSE_SHOWN_S, laid_end_to_end

    frames = np.arange(4) / 63
    t = np.concatenate([frames, 9.0 + frames])  # two pushes 9 s apart in one calibration row
    angle = np.arange(8, dtype=np.float64)
    shown, (series,) = laid_end_to_end(t, [angle], 2.0)
    assert shown.shape == series.shape == (9,)
    assert np.isnan(shown[4]) and np.isnan(series[4])  # matplotlib breaks the line there
    kept = ~np.isnan(shown)
    assert np.array_equal(series[kept], angle)
    steps = np.diff(shown[kept])
    assert steps[3] == pytest.approx(PAUSE_SHOWN_S)  # the 9 s rest, shortened
    assert np.allclose(np.delete(steps, 3), 1 / 63) and shown[0] == 2.0


def test_the_same_clip_twice_is_refused(
    stream_clips: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    """It would test the model on its own calibration: given twice, under any spelling."""
    first = stream_clips[0]
    again = first.parent / ".." / first.parent.name / first.name
    line = _error_line(capsys, ["evaluate", str(first), str(again), "--calibrate", "1"])
    assert "given twice" in line


def test_clips_of_two_sizes_are_refused_for_one_stream(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    clips = [moving_clip(tmp_path, "small", n=70), moving_clip(tmp_path, "big", n=70, size=160)]
    line = _error_line(capsys, ["evaluate", *map(str, clips), "--calibrate", "1"])
    assert "big has 160x160 px frames, small 128x128 px" in line


def test_a_cap_under_the_calibration_minimum_is_refused_as_the_cap(
    stream_clips: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["evaluate", *map(str, stream_clips), "--calibrate", "1", "--max-points", "49"]
    assert "--max-points 49: a calibration needs at least 50 points" in _error_line(capsys, argv)


def test_outputs_never_overwrite_an_input_or_each_other(
    stream_clips: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["evaluate", *map(str, stream_clips), "--calibrate", "1"]
    angle_csv = stream_clips[1].with_suffix(".csv")
    before = angle_csv.read_bytes()
    assert "would overwrite the input" in _error_line(capsys, [*base, "--json", str(angle_csv)])
    assert angle_csv.read_bytes() == before
    same = str(tmp_path / "out" / "x")
    line = _error_line(capsys, [*base, "--json", same, "--save-model", same])
    assert "--save-model" in line and "would overwrite --json" in line


def test_an_output_that_is_not_a_regular_file_is_refused(
    stream_clips: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)  # writing a JSON into it would wait forever for a reader
    argv = ["evaluate", *map(str, stream_clips), "--calibrate", "1", "--json", str(fifo)]
    assert "is not a regular file" in _error_line(capsys, argv)
    assert stat.S_ISFIFO(fifo.stat().st_mode)


def test_a_failed_write_keeps_the_earlier_result_whole(
    stream_clips: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Over a file size limit the JSON cannot be written: one line, and the old one stays."""
    earlier = tmp_path / "r.json"
    earlier.write_text('{"earlier": true}\n')
    argv = [
        "evaluate", *map(str, stream_clips), "--calibrate", "1", "--max-points", "200",
        "--json", str(earlier),
    ]  # fmt: skip
    script = (
        "import resource, signal, sys\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"  # EFBIG instead of being killed
        "resource.setrlimit(resource.RLIMIT_FSIZE, (4, 4))\n"  # 4 bytes: no JSON fits
        "from sonojoint.cli import main\n"
        f"sys.exit(main({argv!r}))\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 2, done.stderr
    err = done.stderr.strip().splitlines()
    assert "Traceback" not in done.stderr and len(err) <= 2  # the progress line, then the error
    assert (
        err[-1].startswith("sonojoint evaluate: error: --json")
        and "could not be written" in err[-1]
    )
    assert earlier.read_text() == '{"earlier": true}\n'
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".r.json")] == []


def test_a_test_clip_hardly_tracked_gets_a_warning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Noise after a textured calibration: a result, but one line says not to trust it."""
    from .synthetic import write_clip

    calibration = moving_clip(tmp_path, "cal", n=130)
    rng = np.random.default_rng(0)
    noise = [rng.integers(0, 256, (128, 128), dtype=np.uint8) for _ in range(40)]
    t_s = 130 / 63 + np.arange(40) / 63
    test = write_clip(tmp_path, "noise", noise, t_s, 30 * np.sin(np.pi * t_s))
    assert main(["evaluate", str(calibration), str(test), "--calibrate", "1"]) == 0
    warning = capsys.readouterr().err.strip().splitlines()[-1]
    assert warning.startswith("sonojoint evaluate: warning: noise: mean quality")


def test_a_video_ffmpeg_cannot_read_is_one_line_without_ffmpegs_own_log(tmp_path: Path) -> None:
    """FFmpeg writes to the process's stderr itself; the command keeps it quiet."""
    fake = tmp_path / "fake.mp4"
    fake.write_text("not a video\n")
    fake.with_suffix(".csv").write_text("frame,time_s,angle_deg\n0,0.0,1.0\n")
    other = moving_clip(tmp_path, "c1", n=20)
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_FFMPEG_LOGLEVEL"}
    done = subprocess.run(
        [sys.executable, "-m", "sonojoint", "evaluate", str(fake), str(other), "--calibrate", "1"],
        capture_output=True,
        text=True,
        env=env,
    )
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "OpenCV cannot open" in done.stderr, done.stderr
