"""`sonojoint record` and `sonojoint export` end to end on the sped-up simulated devices.

The crash-safety test kills a real `sonojoint record` process with SIGKILL in the middle of a
trial and reads back what it left; the round trip records, exports and runs `sonojoint evaluate`
on the exported clips. Small frames, short trials and `--speed` keep each under ~15 s.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from firmware_py.calibration.session_file import TrialRecording, open_session
from firmware_py.estimation.estimator import EstimatorConfig
from firmware_py.estimation.protocols import stream
from firmware_py.estimation.tracking import TrackerConfig
from hal.types import GreyImage
from sonojoint.cli import main


@dataclasses.dataclass
class OnSessionClock:
    """A trial read back, with its times moved onto the session's clock (as export does)."""

    trial: TrialRecording
    offset_s: float

    @property
    def name(self) -> str:
        return self.trial.name

    @property
    def t_s(self) -> npt.NDArray[np.float64]:
        return self.trial.t_s + self.offset_s

    @property
    def angle_deg(self) -> npt.NDArray[np.float64]:
        return self.trial.angle_deg

    @property
    def n_frames(self) -> int:
        return self.trial.n_frames

    def frames(self) -> Iterator[GreyImage]:
        return self.trial.frames()


# 3x real time: what the simulated devices hold on a loaded 2-core machine with small frames
# (at 5x, a load of 10-12 made the bridge lose frames and the round trip's trials lossy).
FAST = ["--sim", "--speed", "3", "--countdown-s", "0.5", "--rest-s", "1"]


def _rows(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n") - 1  # minus the header
    except FileNotFoundError:
        return 0


def _start(out: Path, extra: list[str]) -> subprocess.Popen[bytes]:
    argv = [sys.executable, "-m", "sonojoint", "record", str(out), *FAST, "--size", "48", *extra]
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _wait_rows(proc: subprocess.Popen[bytes], out: Path, rows: int) -> None:
    """Return once trial 1 of the recording into `out` has `rows` flushed frame rows."""
    deadline = time.monotonic() + 60.0
    while _rows(out / "trial-000" / "frames.csv") < rows:
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            _, err = proc.communicate()
            pytest.fail(f"record ended or stalled before the first chunks: {err.decode()}")
        time.sleep(0.05)


def test_kill_9_or_sigterm_mid_trial_leave_readable_incomplete_sessions(tmp_path: Path) -> None:
    # Both processes start together: most of each one's time is start-up.
    killed, stopped = tmp_path / "killed", tmp_path / "stopped"
    proc_kill = _start(killed, ["--trials", "2", "--cycles", "4"])
    proc_term = _start(stopped, ["--trials", "1", "--cycles", "4"])
    _wait_rows(proc_term, stopped, 1)
    proc_term.send_signal(signal.SIGTERM)
    _wait_rows(proc_kill, killed, 130)
    proc_kill.send_signal(signal.SIGKILL)
    proc_kill.communicate()
    assert proc_kill.returncode == -signal.SIGKILL

    session = open_session(killed)
    assert not session.complete
    assert session.metadata["participant_id"] == "anonymous"
    assert session.metadata["plan"]["n_trials"] == 2
    (trial,) = session.trials
    assert trial.status == "incomplete"
    # Everything up to the last flushed chunk: at least the rows seen before the kill (two
    # chunks of a second), and every frame the index lists has its pixels. A frame the bridge
    # lost on a loaded machine was never a row: it shows as a SEQ gap.
    gaps = int(np.sum(np.diff(trial.frame_seq) - 1))
    assert trial.n_frames + gaps >= 120
    frames = list(trial.frames())
    assert len(frames) == trial.n_frames and frames[0].shape == (48, 72)
    assert int(np.ptp(frames[-1])) > 0  # an image, not zeros
    assert len(trial.angles) >= 15 * trial.n_frames  # 1 kHz against 63 Hz, same chunks
    assert trial.angles[0, 0] <= trial.t_s[0] and trial.angles[-1, 0] >= trial.t_s[-1]
    assert np.all(np.diff(trial.t_s) > 0)

    # SIGTERM (like Ctrl-C) aborts the trial being recorded and closes the session.
    _, err = proc_term.communicate(timeout=30)
    assert proc_term.returncode == 130, err.decode()
    assert "incomplete" in err.decode()
    session = open_session(stopped)
    doc = json.loads((stopped / "session.json").read_text())
    assert doc["state"] == "closed" and not session.complete
    assert [t.status for t in session.trials] == ["aborted"]


def test_record_export_evaluate_round_trip(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    session_dir, clips, result = tmp_path / "s", tmp_path / "clips", tmp_path / "r.json"
    argv = ["record", str(session_dir), *FAST, "--size", "96", "--trials", "2", "--cycles", "3"]
    argv += ["--period-s", "2"]
    assert main([*argv, "--participant", "P42", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert "(complete)" in out and "LOSSY" not in out
    # Each trial's account: 6 s at the 63 Hz and 1000 Hz the devices were measured at.
    assert re.search(r"trial1: complete, 37\d of 378 frames, \d+ of 6000 samples", out), out
    session = open_session(session_dir)
    assert session.complete and session.metadata["participant_id"] == "P42"
    assert session.metadata["simulated"]["speed"] == 3.0
    assert not any(t.lossy for t in session.trials)
    assert main(["export", str(session_dir), str(clips)]) == 0
    assert sorted(p.name for p in clips.iterdir()) == [
        "trial1.csv", "trial1.mkv", "trial2.csv", "trial2.mkv",
    ]  # fmt: skip
    # Exported again into the same folder, or into the session itself: refused, nothing changed.
    before = {p.name: p.read_bytes() for p in clips.iterdir()}
    assert "holds clip files" in _error(capsys, ["export", str(session_dir), str(clips)])
    assert {p.name: p.read_bytes() for p in clips.iterdir()} == before
    inside = session_dir / "clips"
    assert "inside the session" in _error(capsys, ["export", str(session_dir), str(inside)])
    assert not inside.exists()
    videos = [str(clips / "trial1.mkv"), str(clips / "trial2.mkv")]
    code = main(
        ["evaluate", *videos, "--calibrate", "1", "--max-points", "150", "--json", str(result)]
    )
    assert code == 0
    data = json.loads(result.read_text())
    assert [c["frames"] for c in data["clips"]] == [t.n_frames for t in session.trials]
    # Calibrated on trial 1, estimated causally on trial 2: the simulated participant moves
    # +/-20..60 deg, so a few degrees means the frames, angles and times all line up.
    assert data["rmse_deg"] < 6.0
    # The exported times are on one session clock: trial 2 starts after trial 1 and the rest.
    t1, t2 = (np.loadtxt(clips / f"trial{k}.csv", delimiter=",", skiprows=1) for k in (1, 2))
    assert t2[0, 1] - t1[-1, 1] == pytest.approx(1.0 + 0.5, abs=0.1)  # rest + countdown
    np.testing.assert_allclose(t1[:, 4], session.trials[0].t_s, atol=1e-6)  # trial_time_s
    # The trials read back are Recordings the protocols take as they are (what `train` does):
    # on the same clock, the same result as through the exported clips (lossless video, CSV
    # rounded to 1e-4 deg).
    config = EstimatorConfig(tracker=dataclasses.replace(TrackerConfig(), max_corners=150))
    first = session.trials[0].start_host_s
    shifted = [OnSessionClock(t, t.start_host_s - first) for t in session.complete_trials()]
    direct, _ = stream(shifted, 1, config)
    assert direct.rmse_deg == pytest.approx(data["rmse_deg"], abs=0.05)


def _error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in lines[0]
    return lines[0]


def test_bad_input_ends_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "s")
    assert "--sim" in _error(capsys, ["record", out, "--speed", "10"])
    assert "--vid" in _error(capsys, ["record", out])
    assert "cycles" in _error(capsys, ["record", out, "--sim", "--cycles", "0"])
    # The id names the store's folder: refused before recording, not by train afterwards.
    assert "use 1-64 letters" in _error(capsys, ["record", out, "--sim", "--participant", "../x"])
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep").write_text("x")
    line = _error(capsys, ["record", str(tmp_path / "full"), "--sim", "--size", "48"])
    assert "never overwritten" in line
    assert "not a session folder" in _error(capsys, ["export", str(tmp_path), out])
    assert not os.path.exists(out)  # nothing was created by the refused commands


def test_help_explains_the_options(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["record", "--help"])
    text = capsys.readouterr().out
    assert "--speed" in text and "incomplete" in text and "docs/formats.md" in text
    assert "lossy" in text and "Exit code 3" in text


def test_a_speed_the_simulated_devices_cannot_hold_ends_lossy_with_a_lower_one_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """At 20x with 256 px frames the bridge would render 1260 frames a second (seconds of CPU
    for each one of wall time): it cannot, its ring buffer overwrites what was not read, and
    the trial is lossy with that cause. The session is written, `record` says which --speed to
    use and exits 3, and `train` names the trial and what it lost."""
    out_dir = tmp_path / "s"
    argv = ["record", str(out_dir), "--sim", "--speed", "20", "--size", "256", "--trials", "1"]
    argv += ["--cycles", "4", "--countdown-s", "1", "--participant", "P7"]
    assert main(argv) == 3
    out = capsys.readouterr().out
    assert "trial1: complete, LOSSY:" in out and "SEQ gaps:" in out
    assert "1 of 1 trials lossy (trial1): train skips them" in out
    advice = re.search(r"not keep up at --speed 20 \(.*\): use --speed ([\d.]+) or lower", out)
    assert advice is not None and 1.0 <= float(advice.group(1)) < 20.0, out
    (trial,) = open_session(out_dir).trials
    assert trial.status == "complete" and trial.lossy
    doc = json.loads((trial.folder / "trial.json").read_text())
    probe = doc["delivery"]["probe"]
    assert probe["expected"] == 16 * 63 and probe["received"] < 0.95 * probe["expected"]
    assert probe["received"] + probe["seq_gaps"] >= probe["expected"] - 1  # all counted
    causes = doc["delivery"]["causes"]
    assert any(c["code"] == "seq_gaps" and c["stream"] == "probe" for c in causes)
    store = tmp_path / "store"
    line = _error(capsys, ["train", str(out_dir), "--store", str(store), "--max-points", "50"])
    assert "no trial to train on" in line and "s/trial1 (LOSSY:" in line and "SEQ gaps" in line
