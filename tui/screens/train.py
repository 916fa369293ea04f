"""Step 5: train on the recorded trials: the paper's table, estimated against measured, verdict.

Training tracks every frame twice (both protocols) and takes seconds to minutes: it runs in a
worker thread. Its progress callback only adds to a counter that a UI timer turns into the
progress bar, so the UI never waits on it and is never called per frame.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Vertical
from textual.timer import Timer
from textual.widgets import DataTable, Footer, Header, ProgressBar, Static
from textual.worker import Worker, WorkerState

from ..widgets.plot import LinePlot, Series
from .base import StepScreen


class TrainingCancelledError(Exception):
    """Raised from the progress callback to end training early (the screen went away)."""


def _fmt(value: float, spec: str) -> str:
    return "-" if not math.isfinite(value) else format(value, spec)


class TrainScreen(StepScreen):
    step = 4
    BINDINGS: ClassVar[list[BindingType]] = [
        *StepScreen.BINDINGS,
        Binding("s", "save", "Save and go live"),
        Binding("r", "rerecord", "Record again"),
    ]
    DEFAULT_CSS = """
    TrainScreen #results { height: auto; max-height: 9; }
    TrainScreen .note { margin: 0 1; height: auto; }
    TrainScreen LinePlot { height: 1fr; min-height: 6; }
    """

    def __init__(self) -> None:
        super().__init__()
        self.frames_done = 0  # written by the training thread, read by the UI timer
        self.frames_total = 1
        # Set by the training thread when the fit calls back with no frames: the bar waits
        # while cross-validation chooses lambda (seconds, on a long calibration).
        self.choosing_lambda = False
        self._cancelled = False  # set by the UI thread; the training thread stops at the next frame
        self._ticker: Timer | None = None  # the progress bar's timer while training runs
        self._training = False
        self.skipped: list[str] = []  # the trials not trained on, and why

    def compose(self) -> ComposeResult:
        yield Header()
        with Vertical():
            yield Static("Training...", id="verdict", classes="note")
            yield ProgressBar(total=100, show_eta=False, id="progress")
            table: DataTable[str] = DataTable(id="results", zebra_stripes=True)
            table.can_focus = False  # display only: Enter and the keys belong to the screen
            yield table
            yield LinePlot(id="plot")
        yield Footer()

    def on_mount(self) -> None:
        super().on_mount()
        table = self.query_one(DataTable)
        table.add_columns("trial", "frames", "RMSE (deg)", "R^2")
        self.query_one(LinePlot).border_title = "estimated vs measured (stream validation)"
        if self.state.report is not None:
            self.show_report(self.state.report)
        elif self.live:
            self.run_worker(self._train, thread=True, name="train", exit_on_error=False)
            self._training = True
            self._ticker = self.set_interval(0.25, self._progress)
        else:
            self.query_one("#verdict", Static).update("Live data off: nothing trained.")

    def _on_frames(self, n: int) -> None:
        if self._cancelled:
            raise TrainingCancelledError  # quitting must not wait minutes for training to end
        self.choosing_lambda = n == 0
        self.frames_done += n

    def _train(self) -> Any:
        """Worker thread: read the session's usable trials and train on them."""
        recordings, self.skipped = self.wizard.usable_trials()
        self.frames_total = max(1, 2 * sum(r.n_frames for r in recordings))
        return self.wizard.train(recordings, progress=self._on_frames)

    def _progress(self) -> None:
        if not self._training:  # a tick already queued when training ended
            return
        bar = self.query_one(ProgressBar)
        bar.update(progress=min(100.0, 100.0 * self.frames_done / self.frames_total))
        doing = "choosing lambda by cross-validation" if self.choosing_lambda else "tracking"
        self.query_one("#verdict", Static).update(f"Training: {doing}...")

    def on_worker_state_changed(self, event: Worker.StateChanged) -> None:
        if event.worker.name != "train":
            return
        if event.state in (WorkerState.SUCCESS, WorkerState.ERROR, WorkerState.CANCELLED):
            self._training = False  # the verdict below replaces the training status
            if self._ticker is not None:
                self._ticker.stop()
        if event.state is WorkerState.SUCCESS:
            self.state.report = event.worker.result
            self.show_report(event.worker.result)
        elif event.state is WorkerState.ERROR and not self._cancelled:
            self.query_one("#verdict", Static).update(
                f"[b red]Training failed:[/] {event.worker.error}. r records again."
            )

    def show_report(self, report: Any) -> None:
        """The table, the plot and the verdict of a `TrainingReport`."""
        self.query_one(ProgressBar).update(progress=100)
        table = self.query_one(DataTable)
        table.clear()
        for row in report.rows:
            table.add_row(row.name, str(row.frames), _fmt(row.rmse_deg, ".2f"), _fmt(row.r2, ".3f"))
        w = report.within_trial
        table.add_row(
            "mean +/- sd",
            "",
            f"{_fmt(w.rmse_deg, '.2f')} +/- {_fmt(w.rmse_sd_deg, '.2f')}",
            f"{_fmt(w.r2, '.3f')} +/- {_fmt(w.r2_sd, '.3f')}",
        )
        clips = report.stream.evaluated()
        if clips:
            measured = np.concatenate([c.measured_deg for c in clips])
            estimated = np.concatenate([c.estimated_deg for c in clips])
            t = np.arange(len(measured)) / max(report.model.fs_hz, 1.0)
            self.query_one(LinePlot).plot(
                [
                    Series("measured", t, measured, "cyan"),
                    Series("estimated", t, estimated, "yellow"),
                ],
                (0.0, float(t[-1]) if len(t) else 1.0),
            )
        stream = (
            f"stream validation {_fmt(report.validation_rmse_deg, '.2f')} deg, "
            f"R^2 {_fmt(report.validation_r2, '.3f')}, {report.points_kept} points, "
            f"lambda {report.model.ridge.lam:.3g}"
        )
        choice = report.stream.extra.get("lambda_choice", "fixed")
        if choice != "fixed":  # "auto": how it chose, or why it used the default
            stream += f" ({choice})"

        if report.refusal is None:
            verdict = f"[b green]Model accepted[/]: {stream}. s saves it and goes live."
        else:
            verdict = f"[b red]Model refused[/]: {report.refusal}. ({stream}) r records again."
        if self.skipped:  # trained without them: say which, and why
            verdict += "\n[yellow]Not trained on:[/] " + "; ".join(self.skipped)
        self.query_one("#verdict", Static).update(verdict)

    def stop_workers(self) -> None:
        self._cancelled = True

    def on_unmount(self) -> None:
        self.stop_workers()

    def action_save(self) -> None:
        report = self.state.report
        if report is None:
            self.notify("Training has not finished.", severity="warning")
            return
        if report.refusal is not None:
            self.notify(f"Refused: {report.refusal}", severity="error")
            return
        self.wizard.next_step()

    def action_rerecord(self) -> None:
        self.state.report = None
        self.wizard.goto(3)
