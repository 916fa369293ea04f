"""Video clips and recordings replayed as live probes."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from hal.errors import InputError
from hal.video import Roi, open_clip
from hal.video_source import EndOfStreamError, FrameReplay, VideoSource
from sim_devices.phantom import Phantom


def write_clip(
    tmp_path: Path, phantom: Phantom, n: int = 12, fps: float = 50.0
) -> tuple[Path, list[float]]:
    """A small clip of the phantom (its top-left 48 x 32 px) with an angle CSV beside it."""
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), fps, (48, 32))
    for k in range(n):
        image = np.ascontiguousarray(phantom.render(3.0 * k, k / fps)[:32, :48])
        writer.write(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
    writer.release()
    times = [0.5 + k * 0.021 for k in range(n)]  # the CSV's clock, not the container's fps
    rows = "".join(f"{k},{t},{3.0 * k}\n" for k, t in enumerate(times))
    (tmp_path / "clip.csv").write_text("frame,time_s,angle_deg\n" + rows)
    return path, times


def test_video_with_csv_and_roi_replays_as_fast_as_possible(
    tmp_path: Path, phantom: Phantom
) -> None:
    path, times = write_clip(tmp_path, phantom)
    with VideoSource(path, roi=(8, 4, 20, 16), pace="fast") as src:
        src.start()
        frames = [src.read(1.0) for _ in range(len(times))]
        with pytest.raises(EndOfStreamError):
            src.read(1.0)
        assert src.nominal_rate_hz == pytest.approx(1 / 0.021)
        assert src.measured_rate_hz > 0
    assert [f.device_time_s for f in frames] == times
    assert {f.pixels.shape for f in frames} == {(16, 20)}
    assert [f.seq for f in frames] == list(range(len(times)))


def test_video_source_takes_a_roi_or_an_opened_clip_alike(tmp_path: Path, phantom: Phantom) -> None:
    path, times = write_clip(tmp_path, phantom, n=4)
    clip = open_clip(path, Roi(8, 4, 20, 16))
    for source in (VideoSource(path, roi=Roi(8, 4, 20, 16), pace="fast"), VideoSource(clip)):
        with source as src:
            src.start()
            got = [src.read(1.0) for _ in range(4)]
        assert [f.device_time_s for f in got] == times
        assert all(f.pixels.shape == (16, 20) for f in got)
    replayed_twice = VideoSource(clip, pace="fast")
    for _ in range(2):  # reopening a replay decodes the clip again from its first frame
        with replayed_twice as src:
            src.start()
            assert src.read(1.0).device_time_s == times[0]


def test_original_pacing_is_never_faster_than_the_recording() -> None:
    recording = [(k * 0.01, np.zeros((4, 4), np.uint8)) for k in range(8)]
    with FrameReplay(recording, pace="original") as src:
        src.start()
        frames = [src.read(1.0) for _ in range(8)]
        assert src.measured_rate_hz <= src.nominal_rate_hz * 1.05
    host = np.array([f.host_time_ns for f in frames]) * 1e-9
    assert host[-1] - host[0] >= 0.07 * 0.99  # 7 intervals of 10 ms, held back to their times


def test_bad_roi_and_missing_files_are_input_errors(tmp_path: Path, phantom: Phantom) -> None:
    path, _ = write_clip(tmp_path, phantom, n=2)
    with pytest.raises(InputError, match="ROI"), VideoSource(path, roi=(40, 0, 20, 16)) as src:
        src.start()
        src.read(1.0)
    with pytest.raises(InputError, match="no such video"):
        VideoSource(tmp_path / "missing.mp4")
    (tmp_path / "clip.csv").unlink()
    with pytest.raises(InputError, match=r"no angle file clip\.csv"):
        VideoSource(path)


@pytest.mark.realdata
def test_baxter_clip_replays_with_its_roi(baxter_dir: Path) -> None:
    from tests.conftest import BAXTER_ROI

    clip = baxter_dir / "p6_passive_ROM_01_push_01.mp4"
    with VideoSource(clip, roi=BAXTER_ROI, pace="fast", mm_per_px=0.0883) as src:
        src.start()
        frames = [src.read(1.0) for _ in range(5)]
    assert frames[0].pixels.shape == (574, 720)
    assert frames[1].device_time_s > frames[0].device_time_s
