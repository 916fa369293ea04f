"""`sonojoint run --log-frames`: one CSV row per iteration, and its rows are the bus's frames.

The CLI runs the firmware on the simulated bridge over virtual CAN in this process; a second
python-can bus on the same channel records every angle frame as an integrator's logger would,
decoded with the shipped DBC. Row by row, the log must say what the bus carried.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import can
import pytest

from hal import can_wire as wire
from sonojoint.frame_log import COLUMNS

from .sim_params import CYCLES


def test_log_rows_match_the_angle_frames_on_the_bus(model_file: Path, tmp_path: Path) -> None:
    from sonojoint.cli import main

    channel = f"log-{os.getpid()}"
    logger = can.Bus(interface="virtual", channel=channel)
    db = wire.database(1, 16)
    angle = db.get_message_by_name(wire.ANGLE)
    log, stats_path = tmp_path / "frames.csv", tmp_path / "run.json"
    try:
        code = main(
            ["run", "--model", str(model_file), "--seconds", "2", "--sim-cycles", str(CYCLES),
             "--can", f"virtual:{channel}", "--log-frames", str(log), "--json", str(stats_path)]
        )  # fmt: skip
        assert code == 0
        frames = []
        while (msg := logger.recv(timeout=0)) is not None:
            if msg.arbitration_id == angle.frame_id:
                frames.append(angle.decode(bytes(msg.data), decode_choices=False))
    finally:
        logger.shutdown()
    with log.open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == COLUMNS
    stats = json.loads(stats_path.read_text())
    assert stats["log_frames"]["rows"] == len(rows) == stats["iterations"]
    assert stats["log_frames"]["lost_rows"] == 0 and stats["log_frames"]["error"] is None
    sent = [r for r in rows if r["counter"] != ""]
    # Every angle frame but the last (the STOPPED frame `finish` sends outside an iteration).
    assert len(sent) == len(frames) - 1 >= 120
    for row, frame in zip(sent, frames, strict=False):
        assert int(row["counter"]) == frame["E2E_Counter"]
        assert int(row["valid"]) == frame["Valid"]
        assert row["state"] == wire.State(frame["State"]).name
        assert float(row["angle_deg"]) == pytest.approx(frame["FlexionAngle"], abs=0.006)
        assert float(row["quality"]) == pytest.approx(frame["Quality"], abs=0.003)
    ages = [float(r["image_age_ms"]) for r in sent]
    assert all(age >= 0 for age in ages)
    assert stats["image_age_ms"]["max"] == pytest.approx(max(ages), abs=0.2)


def test_log_frames_refuses_an_unwritable_path(model_file: Path, tmp_path: Path) -> None:
    from sonojoint.cli import main

    folder = tmp_path / "a-folder"
    folder.mkdir()
    assert main(["run", "--model", str(model_file), "--log-frames", str(folder)]) == 2
