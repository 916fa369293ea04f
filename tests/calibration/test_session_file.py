"""The session recording: what is written reads back, and what a crash leaves is readable."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from firmware_py.calibration.guided import GuidedPlan, TrialTarget
from firmware_py.calibration.session_file import (
    SessionFileError,
    SessionWriter,
    goniometer_calibration_dict,
    open_session,
)
from hal.calibration import GoniometerCalibration
from hal.types import AngleSample, Frame

from ..killed_writer import ATOMIC_WRITE, Writer, killed_mid_write

H, W = 6, 8
FPS = 50.0
OFFSET_NS = 5_000_000_000  # host clock = device clock + 5 s (+ transport delay)


def frame(k: int) -> Frame:
    pixels = np.full((H, W), k % 256, dtype=np.uint8)
    pixels[0, 0] = 255 - k % 256
    t = k / FPS
    return Frame(k, t, OFFSET_NS + round((t + 0.002) * 1e9), pixels, 0.2, 0.25, {"depth_mm": 40.0})


def angle(n: int) -> AngleSample:
    t = n / 1000
    deg = 30.0 * math.sin(2 * math.pi * t / 2.0)
    return AngleSample(n, t, OFFSET_NS + round((t + 0.001) * 1e9), (deg, 0.5), 0, (n, -n))


def target() -> TrialTarget:
    return GuidedPlan(n_trials=2, n_cycles=4, period_s=2.0, drop_first=1).trial(0)


def metadata() -> dict[str, object]:
    return {
        "participant_id": "P01",
        "goniometer_calibration": goniometer_calibration_dict(GoniometerCalibration("S1")),
        "plan": GuidedPlan().as_dict(),
    }


def write(writer: SessionWriter, seconds: float, start_s: float = 0.0) -> None:
    """Frames and goniometer samples interleaved as two device threads would deliver them."""
    for k in range(round(start_s * FPS), round((start_s + seconds) * FPS)):
        writer.add_frame(frame(k))
        for n in range(round(k / FPS * 1000), round((k + 1) / FPS * 1000)):
            writer.add_angle(angle(n))


def test_a_closed_session_reads_back_as_recordings(tmp_path: Path) -> None:
    root = tmp_path / "s"
    with SessionWriter(root, metadata()) as writer:
        writer.begin_trial(0, target(), start_host_ns=OFFSET_NS)
        write(writer, 3.0)
        writer.end_trial("complete")
    session = open_session(root)
    assert session.complete
    m = session.metadata
    assert m["participant_id"] == "P01" and m["plan"]["n_cycles"] == 18
    assert m["geometry"] == {"height_px": H, "width_px": W, "mm_per_px_x": 0.2, "mm_per_px_y": 0.25}
    assert m["probe"] == {"depth_mm": 40.0} and m["created_utc"] and m["software_version"]
    assert m["goniometer_calibration"]["sensor_serial"] == "S1"
    (trial,) = session.trials
    assert (trial.name, trial.index, trial.status) == ("trial1", 0, "complete")
    assert trial.n_frames == 150 and trial.period_s == 2.0
    frames = list(trial.frames())
    assert all(f[1, 1] == k % 256 and f[0, 0] == 255 - k % 256 for k, f in enumerate(frames))
    # Frame times since the trial start after clock alignment: within the 2 ms transport delay.
    np.testing.assert_allclose(trial.t_s, np.arange(150) / FPS, atol=0.0025)
    truth = 30.0 * np.sin(2 * np.pi * (np.arange(150) / FPS) / 2.0)
    np.testing.assert_allclose(trial.angle_deg, truth, atol=0.3)  # resampled to frame times
    np.testing.assert_allclose(trial.target_deg, trial.target.target_deg(trial.t_s))


def test_a_session_cut_mid_trial_is_incomplete_up_to_the_last_chunk(tmp_path: Path) -> None:
    root = tmp_path / "s"
    writer = SessionWriter(root, metadata(), chunk_s=1.0)
    writer.begin_trial(0, target(), start_host_ns=OFFSET_NS)
    write(writer, 2.5)  # chunks of 1 s flushed; the last half second only in memory
    # The process dies here: nothing closes the writer. Tear the last line of each CSV too,
    # as a crash in the middle of a write would.
    folder = root / "trial-000"
    for name in ("frames.csv", "goniometer.csv"):
        with (folder / name).open("a") as handle:
            handle.write("99999,12")
    with (folder / "frames.bin").open("ab") as handle:
        handle.write(b"\x07" * (H * W // 2))  # half a frame of pixels with no row
    (root / "trial-001").mkdir()  # a crash as the next trial began: no trial.json yet
    session = open_session(root)
    assert not session.complete
    (trial,) = session.trials
    assert trial.status == "incomplete"
    assert 50 <= trial.n_frames <= 101  # whole chunks: 2 s, give or take the chunk edge
    frames = list(trial.frames())
    assert len(frames) == trial.n_frames and frames[-1][1, 1] == (trial.n_frames - 1) % 256
    assert trial.angles[-1, 0] >= trial.t_s[-1]  # the goniometer covers every frame kept


def test_redo_and_abort_statuses_and_takes(tmp_path: Path) -> None:
    root = tmp_path / "s"
    writer = SessionWriter(root, metadata())
    first = writer.begin_trial(0, target(), start_host_ns=OFFSET_NS)
    write(writer, 0.5)
    writer.end_trial("complete")
    writer.set_trial_status(first, "redone")  # the user chose to repeat it
    writer.begin_trial(0, target())
    write(writer, 0.5, start_s=1.0)
    writer.end_trial("complete")
    writer.begin_trial(1, target())
    write(writer, 0.3, start_s=2.0)
    writer.close()  # trial 2 still open: ends aborted, session incomplete
    session = open_session(root)
    assert [(t.name, t.status) for t in session.trials] == [
        ("trial1", "redone"), ("trial1-take2", "complete"), ("trial2", "aborted"),
    ]  # fmt: skip
    assert not session.complete
    assert [t.name for t in session.complete_trials()] == ["trial1-take2"]
    assert session.trials[1].t_s[0] == pytest.approx(0.0, abs=0.003)  # start = first frame


def test_refuses_what_would_lose_or_mix_data(tmp_path: Path) -> None:
    root = tmp_path / "s"
    root.mkdir()
    (root / "x").write_text("keep me")
    with pytest.raises(SessionFileError, match="never overwritten"):
        SessionWriter(root, {})
    writer = SessionWriter(tmp_path / "t", {})
    with pytest.raises(SessionFileError, match="no trial is open"):
        writer.add_frame(frame(0))
    writer.begin_trial(0, target())
    writer.add_frame(frame(0))
    big = Frame(1, 0.02, OFFSET_NS, np.zeros((H + 1, W), np.uint8))
    with pytest.raises(SessionFileError, match="one image size"):
        writer.add_frame(big)
    with pytest.raises(SessionFileError, match="must be plain JSON"):
        writer.update_metadata({"bad": object()})
    writer.close()  # the refused value is not kept
    assert "bad" not in open_session(tmp_path / "t").metadata


def test_reading_bad_folders_fails_with_a_reason(tmp_path: Path) -> None:
    with pytest.raises(SessionFileError, match="not a session folder"):
        open_session(tmp_path)
    root = tmp_path / "s"
    SessionWriter(root, {}).close()
    doc = json.loads((root / "session.json").read_text())
    doc["version"] = 99
    (root / "session.json").write_text(json.dumps(doc))
    with pytest.raises(SessionFileError, match="update sonojoint"):
        open_session(root)


def test_damaged_metadata_or_pixels_are_a_reason_or_an_empty_trial(tmp_path: Path) -> None:
    root = tmp_path / "s"
    with SessionWriter(root, metadata()) as writer:
        writer.begin_trial(0, target(), start_host_ns=OFFSET_NS)
        write(writer, 1.0)
        writer.end_trial("complete")
    (trial_folder,) = root.glob("trial-*")
    (trial_folder / "frames.bin").unlink()  # its pixels lost: the trial holds no frame
    (trial,) = open_session(root).trials
    assert trial.n_frames == 0 and list(trial.frames()) == []
    doc = json.loads((root / "session.json").read_text())
    doc["metadata"] = "x"
    (root / "session.json").write_text(json.dumps(doc))
    with pytest.raises(SessionFileError, match="metadata is not a JSON object"):
        open_session(root)
    (root / "session.json").write_text("[" * 100_000)  # nested past Python's stack
    with pytest.raises(SessionFileError, match="cannot read"):
        open_session(root)


def test_reading_a_session_removes_the_temporaries_of_a_killed_writer(tmp_path: Path) -> None:
    """A kill -9 while session.json or a trial.json was being replaced leaves a hidden
    temporary beside it; the next reader removes it (its writer is certainly gone)."""
    root = tmp_path / "s"
    with SessionWriter(root, metadata()) as writer:
        writer.begin_trial(0, target(), start_host_ns=OFFSET_NS)
        write(writer, 1.0)
        writer.end_trial("complete")
    before = open_session(root)
    left = [
        Path(killed_mid_write(ATOMIC_WRITE, str(path))[1])
        for path in (root / "session.json", root / "trial-000" / "trial.json")
    ]
    assert all(path.exists() for path in left)
    with Writer(ATOMIC_WRITE, str(root / "trial-000" / "trial.json")) as live:
        session = open_session(root)
        assert not any(path.exists() for path in left)
        assert Path(live.line).exists()  # a writer still at work keeps its temporary
    assert session.complete and [t.n_frames for t in session.trials] == [before.trials[0].n_frames]
    open_session(root)
    assert sorted(p.name for p in (root / "trial-000").iterdir()) == [
        "frames.bin", "frames.csv", "goniometer.csv", "trial.json"
    ]  # fmt: skip


def _target(**changes: object) -> dict[str, object]:
    return {"cycle_amplitudes_deg": [20.0], "period_s": 2.0, "drop_first": 1, "drop_last": 1,
            **changes}  # fmt: skip


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("recording", None, "recording is None"),
        ("start_host_ns", "x", "start_host_ns is 'x'"),
        ("height_px", -6, "height_px is -6"),
        ("mm_per_px_x", "0.2", "mm_per_px_x is '0.2'"),
        ("settings", [1], "settings is not an object"),
        ("name", 7, "name is 7"),
        ("target", _target(cycle_amplitudes_deg=[]), "cycle_amplitudes_deg"),
        ("target", _target(period_s=0), "period_s is 0"),
        ("index", 1e308, "index is 1e+308"),
    ],
)
def test_a_damaged_trial_json_is_a_reason(
    key: str, value: object, expected: str, tmp_path: Path
) -> None:
    root = tmp_path / "s"
    with SessionWriter(root, metadata()) as writer:
        writer.begin_trial(0, target(), start_host_ns=OFFSET_NS)
        write(writer, 0.5)
        writer.end_trial("complete")
    path = root / "trial-000" / "trial.json"
    doc = json.loads(path.read_text())
    doc[key] = value
    path.write_text(json.dumps(doc))
    with pytest.raises(SessionFileError, match=re.escape(expected)):
        open_session(root)


def test_rows_with_numbers_that_are_not_finite_end_the_complete_rows(tmp_path: Path) -> None:
    root = tmp_path / "s"
    with SessionWriter(root, metadata()) as writer:
        writer.begin_trial(0, target(), start_host_ns=OFFSET_NS)
        write(writer, 1.0)
        writer.end_trial("complete")
    frames_csv = root / "trial-000" / "frames.csv"
    lines = frames_csv.read_text().splitlines()
    lines[11] = ",".join([*lines[11].split(",")[:2], "nan", lines[11].split(",")[3]])
    frames_csv.write_text("\n".join(lines) + "\n")
    (trial,) = open_session(root).trials
    assert trial.frame_rows.max() < 10 and np.isfinite(trial.t_s).all()


def _plan_of(seconds: float) -> TrialTarget:
    """A trial target as long as `seconds` (1 s cycles)."""
    return GuidedPlan(n_trials=1, n_cycles=round(seconds), period_s=1.0, drop_first=0,
                      drop_last=0).trial(0)  # fmt: skip


def test_a_trial_that_lost_frames_reads_back_lossy_with_its_files_counting_them(
    tmp_path: Path,
) -> None:
    """A session written without a recorder's account (an older one): what it lost is counted
    from its files when read, so it is not taken for a complete trial."""
    root = tmp_path / "s"
    with SessionWriter(root, metadata()) as writer:
        writer.begin_trial(0, _plan_of(4.0), start_host_ns=OFFSET_NS)
        for k in range(round(4 * FPS)):
            if k % 3 != 2:  # every third frame lost on the way (its SEQ number skipped)
                writer.add_frame(frame(k))
            for n in range(round(k / FPS * 1000), round((k + 1) / FPS * 1000)):
                writer.add_angle(angle(n))
        writer.end_trial("complete")
    (trial,) = open_session(root).trials
    assert trial.status == "complete" and trial.lossy
    d = trial.delivery
    assert d is not None and d.source == "files"
    assert d.probe.rate_hz == pytest.approx(FPS) and d.probe.expected == 200
    assert d.probe.received == 134 and d.probe.seq_gaps == 66
    assert not d.goniometer.lossy() and d.goniometer.received == 4000
    assert [c.code for c in d.causes()] == ["seq_gaps"]
    assert "134 of 200 frames" in d.summary() and "SEQ gaps: 66 probe frames" in d.summary()


def test_the_recorders_account_and_clock_map_are_written_and_read_back(tmp_path: Path) -> None:
    from firmware_py.calibration.delivery import StreamDelivery, TrialDelivery

    probe = StreamDelivery(50.0, "measured", 150, 100, seq_gaps=20, queue_dropped=30)
    gonio = StreamDelivery(1000.0, "measured", 3000, 3000, longest_gap_s=0.001)
    account = TrialDelivery(3.0, probe, gonio)
    # The map that cut the trial: the device clock 5 s behind the host, 10 ppm slow.
    clock = {"device_ref_s": 0.0, "offset_s": 5.0, "drift_ppm": 10.0}
    root = tmp_path / "s"
    with SessionWriter(root, metadata()) as writer:
        writer.begin_trial(0, target(), start_host_ns=OFFSET_NS)
        write(writer, 3.0)
        writer.end_trial("complete", account, {"probe": clock, "goniometer": clock})
    doc = json.loads((root / "trial-000" / "trial.json").read_text())
    assert doc["lossy"] is True and doc["delivery"]["source"] == "recorder"
    assert doc["delivery"]["probe"]["expected"] == 150 and doc["delivery"]["probe"]["lost"] == 50
    codes = [c["code"] for c in doc["delivery"]["causes"]]
    assert codes == ["disk_queue_full", "missing"]  # 30 in the queue, 20 more at the edges
    summary = json.loads((root / "session.json").read_text())["metadata"]["delivery"]
    assert summary["lossy_trials"] == ["trial1"]
    assert summary["trials"][0]["frames"] == [100, 150]
    (trial,) = open_session(root).trials
    assert trial.lossy and trial.delivery is not None and trial.delivery.source == "recorder"
    assert trial.delivery.probe.queue_dropped == 30
    # The stored map places the samples: device time + 5 s + 10 ppm, never after arrival.
    k = np.arange(150)
    np.testing.assert_allclose(trial.t_s, k / FPS + 10e-6 * k / FPS, atol=1e-9)


def test_a_malformed_account_is_refused_with_the_file_named(tmp_path: Path) -> None:
    root = tmp_path / "s"
    with SessionWriter(root, metadata()) as writer:
        writer.begin_trial(0, target(), start_host_ns=OFFSET_NS)
        write(writer, 1.0)
        writer.end_trial("complete")
    path = root / "trial-000" / "trial.json"
    doc = json.loads(path.read_text())
    path.write_text(json.dumps({**doc, "delivery": {"duration_s": 1.0}}))
    with pytest.raises(SessionFileError, match=r"trial-000/trial.json: malformed delivery"):
        open_session(root)
    path.write_text(json.dumps({**doc, "clock_map": {"probe": {}}}))
    with pytest.raises(SessionFileError, match=r"trial.json: malformed clock_map"):
        open_session(root)
