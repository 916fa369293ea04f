"""Clip import: formats that work, and every bad input gets one clear typed error."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from hal.errors import InputError
from hal.video import Roi, open_clip

from .synthetic import moving_clip, texture, write_clip


def test_clip_with_frame_column_reads_grey_cropped_frames(tmp_path: Path) -> None:
    path = moving_clip(tmp_path, "a", n=10, size=96)
    clip = open_clip(path, Roi(8, 4, 64, 48))
    frames = list(clip.frames())
    assert clip.n_frames == 10 and len(frames) == 10
    assert frames[0].shape == (48, 64) and frames[0].dtype == np.uint8
    assert clip.frame_size == (64, 48)


def test_goniometer_log_is_resampled_to_frame_times(tmp_path: Path) -> None:
    frames = [texture(64, seed=i) for i in range(20)]
    t_frames = 1.0 + np.arange(20) / 50.0
    write_clip(tmp_path, "b", frames, t_frames, np.zeros(20), fps=50.0)
    # Replace the per-frame CSV by a 1 kHz log with a ramp, and give explicit frame times.
    t_log = np.arange(0.9, 1.6, 0.001)
    with (tmp_path / "b.csv").open("w", newline="") as handle:
        out = csv.writer(handle)
        out.writerow(["time_s", "angle_deg"])
        out.writerows([[f"{t:.4f}", f"{10 * t:.5f}"] for t in t_log])
    with (tmp_path / "b.frames.csv").open("w", newline="") as handle:
        out = csv.writer(handle)
        out.writerow(["frame", "time_s"])
        out.writerows([[i, f"{t:.5f}"] for i, t in enumerate(t_frames)])
    clip = open_clip(tmp_path / "b.avi")
    np.testing.assert_allclose(clip.t_s, t_frames)
    np.testing.assert_allclose(clip.angle_deg, 10 * t_frames, atol=1e-3)


def test_without_frames_csv_the_video_rate_gives_the_times(tmp_path: Path) -> None:
    frames = [texture(64, seed=i) for i in range(10)]
    write_clip(tmp_path, "c", frames, np.arange(10) / 25.0, np.zeros(10), fps=25.0)
    with (tmp_path / "c.csv").open("w", newline="") as handle:
        out = csv.writer(handle)
        out.writerow(["time_s", "angle_deg"])
        out.writerows([[f"{t:.3f}", "1.0"] for t in np.arange(0, 1.0, 0.001)])
    clip = open_clip(tmp_path / "c.avi")
    np.testing.assert_allclose(np.diff(clip.t_s), 1 / 25.0, rtol=1e-6)


def test_missing_video(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such video"):
        open_clip(tmp_path / "nothing.mp4")


def test_unreadable_video(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"this is not a video" * 100)
    with pytest.raises(InputError, match=r"cannot open|no readable frame"):
        open_clip(bad)


def test_missing_csv(tmp_path: Path) -> None:
    path = moving_clip(tmp_path, "d", n=5)
    (tmp_path / "d.csv").unlink()
    with pytest.raises(InputError, match="no angle file"):
        open_clip(path)


def test_csv_without_needed_columns(tmp_path: Path) -> None:
    path = moving_clip(tmp_path, "e", n=5)
    (tmp_path / "e.csv").write_text("frame,time_s,torque\n0,0,1\n")
    with pytest.raises(InputError, match=r"missing column.*angle_deg"):
        open_clip(path)


def test_non_numeric_csv_value(tmp_path: Path) -> None:
    path = moving_clip(tmp_path, "f", n=3)
    (tmp_path / "f.csv").write_text("frame,time_s,angle_deg\n0,0,1\n1,0.1,oops\n2,0.2,3\n")
    with pytest.raises(InputError, match="not a number"):
        open_clip(path)


def test_frame_count_mismatch(tmp_path: Path) -> None:
    path = moving_clip(tmp_path, "g", n=8)
    lines = (tmp_path / "g.csv").read_text().splitlines()
    (tmp_path / "g.csv").write_text("\n".join(lines[:-2]) + "\n")
    with pytest.raises(InputError, match="8 frames but 6"):
        open_clip(path)


def test_roi_outside_the_frame(tmp_path: Path) -> None:
    path = moving_clip(tmp_path, "h", n=3, size=64)
    with pytest.raises(InputError, match="outside"):
        open_clip(path, Roi(10, 10, 64, 64))


@pytest.mark.parametrize("text", ["1,2,3", "a,b,c,d", "0,0,0,5", "-1,0,5,5"])
def test_bad_roi_text(text: str) -> None:
    with pytest.raises(InputError, match=r"X,Y,W,H|W and H > 0"):
        Roi.parse(text)


def test_clips_decode_on_one_ffmpeg_thread(tmp_path: Path) -> None:
    """Decoding runs beside the tracking in a thread of its own: FFmpeg's threads would only
    take cores from LK (hal/video.py `_capture`)."""
    from hal.video import _capture

    capture = _capture(moving_clip(tmp_path, "t", n=3, size=64))
    try:
        assert capture.isOpened() and capture.get(cv2.CAP_PROP_N_THREADS) == 1
    finally:
        capture.release()
