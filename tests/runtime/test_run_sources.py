"""`sonojoint run` on each of its sources, through the CLI: paced sim, the usb path, a video file.

Pacing is judged on the loop's own statistic `device_lead_s` (how far the frames ran ahead of
the device clock: a frame cannot arrive before the bridge imaged it, so a paced source keeps it
near 0 whatever the load, while a fast replay runs ahead by seconds) and on frame counts, never
on how long anything took.

The usb path runs the real `TelemedProbe` driver over pyusb with the simulated bridge plugged
in as the backend (`--usb-backend sim` / $SONOJOINT_USB_BACKEND): found by the IDs given, in
real time, like hardware. The video is written here with cv2.VideoWriter (a screen capture: the
simulated B-mode image inside a coloured border, cropped back out with --roi), with its CSV.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from sonojoint.cli import main
from sonojoint.simulation import simulated_session

from .sim_params import CYCLES, PERIOD, SIZE

SECONDS = 1.5  # of real time, for the paced runs


def run_cli(model: Path, tmp_path: Path, *extra: str) -> dict[str, Any]:
    out = tmp_path / "run.json"
    channel = f"virtual:src-{os.getpid()}-{tmp_path.name}"
    args = ["run", "--model", str(model), "--can", channel, "--json", str(out), *extra]
    assert main(args) == 0
    stats: dict[str, Any] = json.loads(out.read_text())
    return stats


def assert_exoskeleton_clean(stats: dict[str, Any], max_rmse_deg: float = 3.5) -> None:
    """Every valid angle sent was accepted, nothing else was, and it is close to the truth.

    The CLI's loop runs its wall-clock watchdog: on a machine this busy an iteration can stall
    past 5 frame periods, and the angles of the DEGRADED spell that follows are (rightly) not
    valid. Frames older than the age bound when sent (a starved process) are not valid either.
    So "all frames accepted" is asserted only when the loop kept up: no watchdog expiry, no
    late frame."""
    exo = stats["exoskeleton"]
    assert exo["e2e_failures"] == 0 and exo["accepted_not_valid"] == 0
    assert exo["accepted"] == stats["can"]["valid_frames_sent"] == exo["n_compared"]
    if stats["watchdog_expiries"] == 0 and stats["late_frames"] == 0:
        assert exo["accepted"] >= stats["frames"] - 2  # all but the STOPPED frame (and a spare)
    assert exo["accepted"] >= (stats["frames"] - stats["late_frames"]) // 2
    assert exo["rmse_deg"] < max_rmse_deg


def test_realtime_sim_is_paced_by_the_bridge_and_fast_sim_is_not(
    model_file: Path, tmp_path: Path
) -> None:
    paced = run_cli(
        model_file, tmp_path, "--realtime", "--seconds", str(SECONDS),
        "--sim-cycles", str(CYCLES),
    )  # fmt: skip
    assert paced["time_base"] == "wall" and paced["stop_reason"] == "max seconds"
    assert paced["frames"] >= 20 and paced["final_state"] == "STOPPED"
    # No frame came before the bridge imaged it: the lead is at most the first frame's own
    # delivery delay (its render and one wake-up; measured 0.0 s here), bounded with room for
    # one scheduling stall on a busy machine, while a fast run's lead grows by the second.
    assert paced["device_lead_s"] < 6 * PERIOD
    assert_exoskeleton_clean(paced)

    fast = run_cli(model_file, tmp_path, "--seconds", str(SECONDS), "--sim-cycles", str(CYCLES))
    assert fast["time_base"] == "stream"
    # Stream time is the device's: the same seconds hold the same frames at 63 Hz.
    assert abs(fast["frames"] - SECONDS / PERIOD) <= 2
    assert abs(fast["stream_rate_hz"] - 1 / PERIOD) < 1.5
    assert fast["device_lead_s"] > paced["device_lead_s"]
    assert_exoskeleton_clean(fast)


def test_usb_source_runs_the_driver_on_the_simulated_bridge(
    model_file: Path, tmp_path: Path
) -> None:
    stats = run_cli(
        model_file, tmp_path, "--source", "usb", "--vid", "1209", "--pid", "0001",
        "--usb-backend", "sim", "--seconds", str(SECONDS), "--sim-cycles", str(CYCLES),
    )  # fmt: skip
    assert stats["source"] == "usb" and stats["time_base"] == "wall"
    assert stats["frames"] >= 20 and stats["timeouts"] == 0
    assert stats["device_lead_s"] < 6 * PERIOD  # a bridge in real time, like hardware
    # On the wall clock a stalled machine can make frames late (SENSOR_TIMEOUT, or older than
    # the age bound: IMAGE_TOO_OLD) or trip the watchdog (SOFTWARE): the loop is right to leave
    # RUNNING then. Nothing else may take it out of RUNNING, and without such a spell it runs
    # throughout.
    left = [t for t in stats["transitions"] if t[1] == "RUNNING" and t[2] != "STOPPED"]
    assert {cause for *_, cause in left} <= {"SENSOR_TIMEOUT", "SOFTWARE", "IMAGE_TOO_OLD"}
    assert "FAULT" not in {target for _, _, target, _ in stats["transitions"]}
    if not left:
        assert stats["state_iterations"]["RUNNING"] >= stats["frames"] - 1
    assert_exoskeleton_clean(stats)


def test_usb_backend_from_the_environment_and_its_errors(
    model_file: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    usb = ["run", "--model", str(model_file), "--source", "usb", "--seconds", "1"]
    monkeypatch.setenv("SONOJOINT_USB_BACKEND", "sim")
    # The simulated bridge answers at 1209:0001 only: the driver looks for the IDs given.
    assert main([*usb, "--vid", "1209", "--pid", "0002"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no probe bridge at USB 1209:0002" in err
    monkeypatch.setenv("SONOJOINT_USB_BACKEND", "floppy")
    assert main([*usb, "--vid", "1209", "--pid", "0001"]) == 2
    err = capsys.readouterr().err.strip()
    assert "$SONOJOINT_USB_BACKEND 'floppy': expected libusb or sim" in err
    assert main([*usb, "--vid", "1209", "--pid", "0001", "--usb-backend", "usb3"]) == 2
    assert "--usb-backend 'usb3': expected libusb or sim" in capsys.readouterr().err
    monkeypatch.delenv("SONOJOINT_USB_BACKEND")
    assert main([*usb]) == 2
    assert "needs the bridge's --vid and --pid" in capsys.readouterr().err


N_VIDEO_FRAMES = 126  # two seconds of trial 1
ROI = (24, 12, SIZE, SIZE)  # where the B-mode image sits in the capture


def write_capture(folder: Path) -> tuple[Path, np.ndarray]:
    """Trial 1 as a screen capture (colour, a border around the image) with its CSV beside it;
    returns the video's path and the true angles written to the CSV."""
    (_, trial) = simulated_session(2, seed=0, n_cycles=CYCLES, size_px=SIZE)
    x, y, w, h = ROI
    size = (x + w + 16, y + h + 8)  # (width, height)
    path = folder / "capture.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 63.0, size)
    assert writer.isOpened()
    canvas = np.zeros((size[1], size[0], 3), np.uint8)
    canvas[:, :] = (90, 40, 20)  # the ultrasound program's window around the image
    canvas[: y // 2, :] = (20, 160, 230)  # a tool bar
    for k, frame in enumerate(trial.frames()):
        if k == N_VIDEO_FRAMES:
            break
        canvas[y : y + h, x : x + w] = frame[:, :, None]
        writer.write(canvas)
    writer.release()
    truth = trial.true_angle_deg[:N_VIDEO_FRAMES]
    with (folder / "capture.csv").open("w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["frame", "time_s", "angle_deg"])
        for k, (t, angle) in enumerate(zip(trial.t_s, truth, strict=False)):
            out.writerow([k, f"{t - trial.t_s[0]:.6f}", f"{angle:.4f}"])
    return path, truth


def test_video_source_with_roi_reports_rmse_against_its_csv(
    model_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    video, truth = write_capture(tmp_path)
    roi = ",".join(map(str, ROI))
    stats = run_cli(model_file, tmp_path, "--source", f"video:{video}", "--roi", roi)
    assert stats["stop_reason"] == "end of stream" and stats["frames"] == len(truth)
    assert stats["time_base"] == "stream"
    assert stats["registration"]["healthy_share"] > 0.9  # the crop is the model's image
    assert_exoskeleton_clean(stats)
    printed = capsys.readouterr().out
    assert f"RMSE vs truth {stats['exoskeleton']['rmse_deg']:.2f} deg" in printed
    # A crop that is not the model's image size is refused in one line, not a traceback.
    x, y, w, h = ROI
    bad = f"{x},{y},{w - 8},{h}"
    args = ["run", "--model", str(model_file), "--source", f"video:{video}", "--roi", bad]
    assert main([*args, "--can", f"virtual:bad-{os.getpid()}"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "width_px 160 (model) vs 152 (live)" in err
