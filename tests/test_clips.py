"""Clip import: formats that work, and every bad input gets one clear typed error."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from hal.errors import InputError
from hal.video import Roi, open_clip, opencv_name

from .synthetic import moving_clip, texture, write_clip

REPO = Path(__file__).resolve().parents[1]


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


def _log_clip(folder: Path, name: str, n: int = 20) -> Path:
    """A clip whose CSV is a 1 kHz goniometer log (a ramp), with its `<stem>.frames.csv`."""
    t_frames = 1.0 + np.arange(n) / 50.0
    path = write_clip(folder, name, [texture(64, seed=i) for i in range(n)], t_frames, np.zeros(n))
    with (folder / f"{name}.csv").open("w", newline="") as handle:
        out = csv.writer(handle)
        out.writerow(["time_s", "angle_deg"])
        out.writerows([[f"{t:.4f}", f"{10 * t:.5f}"] for t in np.arange(0.9, 1.6, 0.001)])
    with (folder / f"{name}.frames.csv").open("w", newline="") as handle:
        out = csv.writer(handle)
        out.writerow(["frame", "time_s"])
        out.writerows([[i, f"{t:.5f}"] for i, t in enumerate(t_frames)])
    return path


@pytest.mark.parametrize("suffix", [".csv", ".frames.csv"])
@pytest.mark.parametrize(
    "content",
    [
        "frame,time_s,angle_deg,note\n0,0,1,genou fl\xe9chi\n".encode("latin-1"),
        np.random.default_rng(0).bytes(4000),
    ],
    ids=["latin-1", "binary"],
)
def test_csv_that_is_not_utf8_is_refused_naming_it(
    tmp_path: Path, suffix: str, content: bytes
) -> None:
    path = _log_clip(tmp_path, "u")
    (tmp_path / f"u{suffix}").write_bytes(content)
    with pytest.raises(InputError, match=rf"u{suffix} is not a UTF-8 text CSV"):
        open_clip(path)


def test_csv_the_csv_module_cannot_parse_is_refused(tmp_path: Path) -> None:
    path = moving_clip(tmp_path, "p", n=3)
    huge = "x" * 200_000  # beyond csv's field size limit
    (tmp_path / "p.csv").write_text(f"frame,time_s,angle_deg,note\n0,0,1,{huge}\n")
    with pytest.raises(InputError, match=r"p\.csv: not a readable CSV"):
        open_clip(path)


def _add_bom(path: Path) -> None:
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())  # as Excel saves "CSV UTF-8"


def test_per_frame_csv_with_byte_order_mark_keeps_its_frame_column(tmp_path: Path) -> None:
    path = moving_clip(tmp_path, "m", n=10)
    expected = open_clip(path)
    _add_bom(tmp_path / "m.csv")
    clip = open_clip(path)  # not taken for a goniometer log and resampled
    np.testing.assert_array_equal(clip.t_s, expected.t_s)
    np.testing.assert_array_equal(clip.angle_deg, expected.angle_deg)


@pytest.mark.parametrize("suffix", [".csv", ".frames.csv"])
def test_goniometer_files_with_byte_order_mark(tmp_path: Path, suffix: str) -> None:
    path = _log_clip(tmp_path, "k")
    _add_bom(tmp_path / f"k{suffix}")
    clip = open_clip(path)
    np.testing.assert_allclose(clip.angle_deg, 10 * clip.t_s, atol=1e-3)


def test_columns_that_are_not_used_may_hold_anything(tmp_path: Path) -> None:
    path = moving_clip(tmp_path, "n", n=5)
    expected = open_clip(path)
    rows = (tmp_path / "n.csv").read_text().splitlines()
    notes = ["note,torque"] + [f"knee bent {i},n/a" for i in range(len(rows) - 1)]
    (tmp_path / "n.csv").write_text("".join(f"{r},{x}\n" for r, x in zip(rows, notes, strict=True)))
    clip = open_clip(path)
    np.testing.assert_array_equal(clip.angle_deg, expected.angle_deg)


def test_goniometer_files_may_have_text_columns(tmp_path: Path) -> None:
    path = _log_clip(tmp_path, "q")
    for suffix in (".csv", ".frames.csv"):
        rows = (tmp_path / f"q{suffix}").read_text().splitlines()
        lines = [f"{rows[0]},note"] + [f"{r},ok" for r in rows[1:]]
        (tmp_path / f"q{suffix}").write_text("\n".join(lines) + "\n")
    clip = open_clip(path)
    np.testing.assert_allclose(clip.angle_deg, 10 * clip.t_s, atol=1e-3)


@pytest.mark.parametrize(
    ("suffix", "column"), [(".csv", "frame"), (".csv", "time_s"), (".frames.csv", "time_s")]
)
def test_text_in_a_used_column_is_still_refused(tmp_path: Path, suffix: str, column: str) -> None:
    path = moving_clip(tmp_path, "r", n=5) if suffix == ".csv" else _log_clip(tmp_path, "r")
    target = tmp_path / f"r{suffix}"
    rows = list(csv.DictReader(target.open(newline="")))
    rows[1][column] = "n/a"
    with target.open("w", newline="") as handle:
        out = csv.DictWriter(handle, fieldnames=list(rows[0]))
        out.writeheader()
        out.writerows(rows)
    with pytest.raises(InputError, match=rf"r{suffix}:3: {column}='n/a' is not a number"):
        open_clip(path)


def test_frames_csv_with_too_few_rows_is_named(tmp_path: Path) -> None:
    path = _log_clip(tmp_path, "s", n=10)
    lines = (tmp_path / "s.frames.csv").read_text().splitlines()
    (tmp_path / "s.frames.csv").write_text("\n".join(lines[:-2]) + "\n")
    with pytest.raises(InputError, match=r"10 frames but 8 frame times \(s\.frames\.csv\)"):
        open_clip(path)


@pytest.mark.parametrize(
    "name", [os.fsdecode(b"/clips/lat\xe9n1.avi"), "/clips/\ud800.avi"], ids=["byte", "surrogate"]
)
def test_a_name_opencv_cannot_take_is_refused_before_opencv_sees_it(name: str) -> None:
    """OpenCV segfaults on such a name, so the check runs here without OpenCV."""
    with pytest.raises(InputError, match=r"its name is not valid UTF-8.*rename the file") as err:
        opencv_name(Path(name))
    str(err.value).encode("utf-8")  # the message itself can be printed


def test_opencv_gets_the_name_as_utf8_whatever_the_locale() -> None:
    # What a C locale makes of the UTF-8 name "café.avi": the bytes as surrogate escapes.
    assert opencv_name(Path("/clips/caf\udcc3\udca9.avi")) == "/clips/caf\xe9.avi"


_OPEN_CLIP = """
import sys
from hal.errors import InputError
from hal.video import open_clip
try:
    print(len(list(open_clip(sys.argv[1]).frames())))
except InputError as err:
    sys.exit(f"InputError: {err}")
"""


def _open_in_subprocess(
    video: Path, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """`open_clip` in a process of its own, so that a segfault cannot take the tests down."""
    return subprocess.run(
        [sys.executable, "-c", _OPEN_CLIP, os.fsencode(video)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        errors="backslashreplace",
        timeout=60,
    )


def _renamed_clip(folder: Path, name: bytes) -> Path:
    """A 5-frame clip under a file name given as raw bytes."""
    path = moving_clip(folder, "v", n=5, size=64)
    renamed = folder / os.fsdecode(name + b".avi")
    path.rename(renamed)
    (folder / "v.csv").rename(folder / os.fsdecode(name + b".csv"))
    return renamed


def test_clip_whose_name_is_not_utf8_gives_one_line_not_a_segfault(tmp_path: Path) -> None:
    result = _open_in_subprocess(_renamed_clip(tmp_path, b"lat\xe9n1"))
    assert result.returncode == 1, (result.returncode, result.stderr)
    assert result.stderr.strip().splitlines() == [
        f"InputError: {tmp_path}/lat\\udce9n1.avi: its name is not valid UTF-8; OpenCV cannot "
        "open it: rename the file"
    ]


def test_clip_with_a_utf8_name_opens_under_the_c_locale(tmp_path: Path) -> None:
    env = {**os.environ, "LC_ALL": "C", "PYTHONUTF8": "0"}
    result = _open_in_subprocess(_renamed_clip(tmp_path, "café".encode()), env)
    assert result.returncode == 0, (result.returncode, result.stderr)
    assert result.stdout.strip() == "5"
