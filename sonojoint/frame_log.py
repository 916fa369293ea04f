"""Per-frame CSV logs: one row per loop iteration (`run --log-frames`), in bounded memory.

What the device sent for which frame, so that anyone can line a recording of the bus up with
the frames behind it: each row carries the angle frame's E2E alive counter. Rows are written
as they happen and flushed every `FLUSH_ROWS` rows (and at the end), so a log stays readable
after a crash up to its last flush; memory stays one row. The column names are the project's
per-frame vocabulary (`COLUMNS`), the same words `evaluate` uses for its estimates.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import IO

from firmware_py.runtime.loop import Iteration
from hal.can_wire import State
from hal.errors import OutputError
from hal.lifecycle import Closeable

FLUSH_ROWS = 63  # about a second of frames

COLUMNS = (
    "iteration",  # the loop's iteration index
    "t_s",  # on the loop's time base (wall clock from start, or stream time)
    "frame",  # the frame's sequence number from the source ("" when no frame came)
    "device_time_s",  # the frame's time stamp on the probe's clock
    "image_age_ms",  # imaging to just before the angle frame's send (host clock)
    "latency_ms",  # the driver handing the frame over to just after the send
    "skipped",  # late frames passed over before this one
    "angle_deg",  # the angle sent ("" when no angle frame left)
    "velocity_deg_s",
    "quality",
    "valid",  # the flags sent: 1 or 0
    "sensor_timeout",
    "out_of_range",
    "state",  # the state the angle frame said
    "condition",  # the condition this iteration measured ("" for none)
    "cause",  # what holds DEGRADED or FAULT ("" in the other states), e.g. the watchdog's
    "n_healthy",  # healthy tracked points
    "reverified",  # 1/0: this frame re-acquired and verified the points (passed or not)
    "counter",  # the angle frame's E2E alive counter ("" when none was sent)
    "transition",  # "SOURCE>TARGET" when the state changed this iteration
)


def _number(value: float | None, digits: int = 4) -> str:
    if value is None or not math.isfinite(value):
        return ""
    return f"{value:.{digits}f}"


def _flag(value: bool | None) -> str:
    return "" if value is None else str(int(value))


def iteration_row(it: Iteration) -> list[str]:
    """One iteration as the strings of `COLUMNS`."""
    frame, report, estimate = it.frame, it.report, it.estimate
    condition = it.health.condition()
    transition = it.transition
    return [
        str(it.index),
        _number(it.t_s, 6),
        "" if frame is None else str(frame.seq),
        "" if frame is None else _number(frame.device_time_s, 6),
        _number(it.image_age_ms, 3),
        _number(it.latency_ms, 3),
        str(it.skipped),
        "" if report is None else _number(report.angle_deg),
        "" if report is None else _number(report.velocity_deg_s),
        "" if report is None else _number(report.quality),
        "" if report is None else _flag(report.flags.valid),
        "" if report is None else _flag(report.flags.sensor_timeout),
        "" if report is None else _flag(report.flags.out_of_range),
        it.state.name,
        "" if condition is None else condition.name,
        it.cause.name if it.state in (State.DEGRADED, State.FAULT) else "",
        "" if estimate is None else str(estimate.n_healthy),
        _flag(it.reverified),
        "" if it.counter is None else str(it.counter),
        "" if transition is None else f"{transition.source.name}>{transition.target.name}",
    ]


class FrameLog(Closeable):
    """A CSV file of `COLUMNS`, one row per iteration; `with` closes it (hal.lifecycle)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rows = 0
        self.lost_rows = 0
        self.error: str | None = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._file: IO[str] = path.open("w", newline="", encoding="utf-8")
        except OSError as err:
            raise OutputError(f"--log-frames {path}: cannot write ({err.strerror})") from err
        self._csv = csv.writer(self._file)
        if not self._write(list(COLUMNS)):
            raise OutputError(self.error or f"--log-frames {path}: cannot write")

    def __call__(self, it: Iteration) -> None:
        """The loop's `on_iteration` hook. A write that fails (a full disk) ends the log, never
        the firmware: the angle frames matter more than their log. `error` says why, and
        `lost_rows` counts the iterations that were not logged, for the run's report."""
        if self.error is not None:
            self.lost_rows += 1
            return
        if self._write(iteration_row(it)):
            self.rows += 1
            if self.rows % FLUSH_ROWS == 0:
                self._flush()

    def _write(self, row: list[str]) -> bool:
        try:
            self._csv.writerow(row)
        except OSError as err:
            self._failed(err)
            return False
        return True

    def _flush(self) -> None:
        try:
            self._file.flush()
        except OSError as err:
            self._failed(err)

    def _failed(self, err: OSError) -> None:
        if self.error is None:
            self.error = f"--log-frames {self.path}: write failed ({err.strerror})"
        self.lost_rows += 1

    def close(self) -> None:
        if not self._file.closed:
            try:
                self._flush()
                self._file.close()
            except OSError as err:
                self._failed(err)
