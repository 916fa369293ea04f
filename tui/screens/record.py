"""Step 4: the guided recording: target and measured angle live, progress, rest, redo, abort.

A UI timer (20 Hz) drives the `GuidedProtocol` with the host clock that stamps the device
samples (the rig's clock: sped up with simulated devices at --speed X), so phase changes land
at their scheduled instants however late the timer runs. The protocol's events open and close
the trials of the `SessionWriter`; the recorder's worker threads write the samples of an open
trial and keep the live buffers the timer reads (newest angle, newest frame). The plot shows
the last 8 s of the measured angle against the target, and the next 4 s of the target ahead.

What each trial lost is shown as it ends (the recorder's account: frames and samples expected
and received, and a lossy trial's causes, with a lower --speed to use when simulated devices
could not keep up), and while recording a device that delivers short is named in red. Widgets
are only updated when their text changes, and without a new layout where their size is fixed:
at 20 Hz the redraws were most of this process's CPU, which the simulated devices need.
"""

from __future__ import annotations

import math
from collections import deque
from datetime import UTC, datetime
from typing import Any, ClassVar

import numpy as np
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical
from textual.widgets import Footer, Header, ProgressBar, Static
from textual.worker import Worker, WorkerState

from firmware_py.calibration.delivery import NOUN
from firmware_py.calibration.guided import GuidedPlan, GuidedProtocol, ProtocolEvent
from hal.errors import SonojointError

from ..widgets.plot import LinePlot, Series
from .base import StepScreen

PAST_S = 8.0  # measured angle shown this far back
AHEAD_S = 4.0  # target shown this far ahead (one cycle: the participant sees what comes)
TRACE_POINTS = 1024  # (trial time, angle) pairs kept for the plot: 10 s at TRACE_PER_TICK
TRACE_PER_TICK = 5  # samples added to the plot per 20 Hz tick (the goniometer gives 50+)
# The plot and the values are redrawn every this many ticks (10 Hz: smooth for a 4 s sine); a
# redraw costs this process far more than driving the protocol, and the simulated devices
# share its CPU.
REDRAW_EVERY = 2


def plan_of(options: Any) -> GuidedPlan:
    """The guided plan the options ask for (trials, cycles, rest, countdown, seed)."""
    given = {"rest_s": options.rest_s, "countdown_s": options.countdown_s}
    timing = {k: v for k, v in given.items() if v is not None}
    return GuidedPlan(n_trials=options.trials, n_cycles=options.cycles, seed=options.seed, **timing)


def _clock(seconds: float) -> str:
    seconds = max(0, math.ceil(seconds))
    return f"{seconds // 60}:{seconds % 60:02d}"


class RecordScreen(StepScreen):
    step = 3
    BINDINGS: ClassVar[list[BindingType]] = [
        *StepScreen.BINDINGS,
        Binding("space", "start", "Start"),
        Binding("r", "redo", "Redo trial"),
        Binding("a", "abort", "Abort"),
        Binding("enter,n", "next", "Train"),
    ]
    DEFAULT_CSS = """
    RecordScreen #status { height: 2; margin: 0 1; }
    RecordScreen #values { width: 20; height: 100%; padding: 0 1; }
    RecordScreen LinePlot { width: 1fr; height: 1fr; min-height: 8; }
    RecordScreen ProgressBar { margin: 0 1; }
    RecordScreen #message { height: auto; margin: 0 1; }
    """

    def __init__(self) -> None:
        super().__init__()
        self.plan = GuidedPlan()
        self.protocol: GuidedProtocol | None = None
        self.writer: Any = None
        self.trace: deque[tuple[float, float]] = deque(maxlen=TRACE_POINTS)
        self._last_sample_s = -math.inf  # host time of the newest sample in `trace`
        self._shown: dict[str, str] = {}  # each Static's text as last shown
        self._progress = -1.0
        self._instructions = ""  # the message's first part; trial accounts follow it
        self.accounts: list[str] = []  # one line per trial ended: what it delivered, or lost
        self._accounted = 0  # trials of the recorder's list shown so far
        self._ticks = 0

    def compose(self) -> ComposeResult:
        yield Header()
        with Vertical():
            yield Static("", id="status")
            yield ProgressBar(total=100, show_eta=False, id="progress")
            with Horizontal():
                yield LinePlot(id="plot")
                yield Static("", id="values")
            yield Static("", id="message")
        yield Footer()

    def on_mount(self) -> None:
        super().on_mount()
        self.plan = plan_of(self.options)
        self._set_message(
            f"{self.plan.n_trials} trials of {self.plan.n_cycles} cycles "
            f"({_clock(self.plan.total_s)} with rests). Follow the yellow line with the wrist. "
            "Space starts."
        )
        self._show_idle()
        if self.live:
            self.set_interval(1 / 20, self._tick)

    # -- showing ----------------------------------------------------------------------------

    def _text(self, selector: str, text: str, layout: bool = False) -> None:
        """Update a Static only if its text changed (a layout only where its size may)."""
        if self._shown.get(selector) != text:
            self._shown[selector] = text
            self.query_one(selector, Static).update(text, layout=layout)

    def _set_message(self, instructions: str) -> None:
        self._instructions = instructions
        self._text("#message", "\n".join([instructions, *self.accounts]), layout=True)

    def _show_idle(self) -> None:
        """Before the start: trial 1's first cycles, as the participant will see them."""
        target = self.plan.trial(0)
        t = np.linspace(0.0, PAST_S + AHEAD_S, 241)
        self.query_one(LinePlot).plot(
            [Series("target", t - PAST_S, target.target_deg(t), "yellow")], (-PAST_S, AHEAD_S)
        )
        self.query_one("#status", Static).update(
            f"trial -/{self.plan.n_trials}   cycle -/{self.plan.n_cycles}   ready   "
            f"time left {_clock(self.plan.total_s)}"
        )
        self.query_one("#values", Static).update("target   -\nmeasured -")

    def _show(self, p: GuidedProtocol, now_angle: float | None, redraw: bool = True) -> None:
        """The status line and progress; with `redraw`, the plot and the values too."""
        phase = p.phase or "ready"
        trial_t = p.trial_time_s
        cycle = f"{p.cycle_index + 1}/{self.plan.n_cycles}" if phase == "recording" else "-"
        what = {
            "countdown": f"[b yellow]get ready: {_clock(p.phase_time_left_s)}[/]",
            "recording": "[b red]● recording[/]",
            "rest": f"[b green]rest {_clock(p.phase_time_left_s)}[/]",
            "done": "[b green]all trials recorded[/]",
            "aborted": "[b red]aborted[/]",
        }.get(phase, phase)
        self._text(
            "#status",
            f"trial {p.trial_index + 1}/{self.plan.n_trials}   cycle {cycle}   {what}   "
            f"time left {_clock(p.time_left_s)}   redos {p.redos}",
        )
        done = self.plan.total_s - p.time_left_s
        progress = float(round(100 * done / max(self.plan.total_s, 1e-9)))
        if progress != self._progress:
            self._progress = progress
            self.query_one(ProgressBar).update(progress=progress)
        if not redraw:
            return
        target = p.target
        t = np.linspace(trial_t - PAST_S, trial_t + AHEAD_S, 241)
        series = [Series("target", t - trial_t, target.target_deg(t), "yellow")]
        if self.trace:
            tr = np.asarray(self.trace)
            recent = tr[tr[:, 0] >= trial_t - PAST_S]
            series.append(Series("measured", recent[:, 0] - trial_t, recent[:, 1], "cyan"))
        self.query_one(LinePlot).plot(series, (-PAST_S, AHEAD_S))
        measured = "-" if now_angle is None else f"{now_angle:+5.1f}"
        lines = [f"target   {p.target_now_deg():+5.1f}", f"measured {measured}", "(deg)", ""]
        feed = self.wizard.feed
        if feed is not None:
            c = feed.counters()
            lines += [f"frames   {c.frames_written}", f"samples  {c.angles_written}"]
            if c.dropped:
                lines.append(f"[red]dropped  {c.dropped}[/]")
            if p.phase == "recording":  # a device delivering short of the tolerance, now
                for kind, live in feed.live().items():
                    if live.short:
                        share = f"{live.delivered_fraction:.0%}"
                        lines.append(f"[b red]{kind} {share} of its {NOUN[kind]}[/]")
            if c.trials_lossy:
                lines.append(f"[b red]lossy trials {c.trials_lossy}[/]")
            if feed.error:  # a device or the disk failed for good: say so, loudly
                lines.append(f"[b red]{feed.error}[/]")
            elif feed.last_problem:
                lines.append(f"[yellow]{feed.last_problem}[/]")
            self._account(feed)
        self._text("#values", "\n".join(lines))

    def _account(self, feed: Any) -> None:
        """A line for each trial the recorder closed since: what it delivered, or what it lost
        and why (with simulated devices that fell behind, the --speed to use instead)."""
        deliveries = feed.deliveries()
        if len(deliveries) <= self._accounted:
            return
        for name, delivery in deliveries[self._accounted :]:
            if delivery.lossy:
                line = f"[b red]{name} is lossy[/] (training skips it): {delivery.summary()}"
                advice = self._speed_advice([delivery])
                self.accounts.append(line + (f". [b]{advice}[/]" if advice else ""))
            else:
                self.accounts.append(f"{name}: {delivery.summary()}")
        self._accounted = len(deliveries)
        self.accounts = self.accounts[-3:]  # the newest, as many as fit under the plot
        self._set_message(self._instructions)

    def _speed_advice(self, deliveries: list[Any]) -> str | None:
        rig = self.state.rig
        if rig is None or not rig.simulated:
            return None
        from sonojoint.sim_recording import speed_advice

        return speed_advice(self.options.speed, deliveries)

    # -- driving ----------------------------------------------------------------------------

    def action_start(self) -> None:
        if self.protocol is not None or not self.live:
            return
        rig, feed = self.state.rig, self.wizard.feed
        if rig is None or feed is None:
            self.notify("No devices.", severity="error")
            return
        self.writer = self.wizard.new_session_writer(self.plan)
        feed.set_writer(self.writer)
        self.protocol = GuidedProtocol(self.plan)
        self.protocol.add_listener(feed.handle)  # trial boundaries to the recorder's disk thread
        if rig.on_protocol_event is not None:
            self.protocol.add_listener(rig.on_protocol_event)  # the simulated wrist follows
        self.protocol.add_listener(self._on_event)
        self.protocol.update(rig.now_s())
        where = self.writer.root.relative_to(self.wizard.store_root())
        self._accounted = len(feed.deliveries())  # an earlier session's trials are not this one's
        self.accounts = []
        self._set_message(
            f"Recording to {where} in the store. r redoes the trial, a aborts the session."
        )

    def _on_event(self, event: ProtocolEvent) -> None:
        """Called inside `protocol.update`: a new trial clears the plot; the end closes up."""
        if event.kind == "trial_started":
            self.trace.clear()
        elif event.kind in ("done", "aborted"):
            self.finish()

    def _tick(self) -> None:
        p, rig, feed = self.protocol, self.state.rig, self.wizard.feed
        if p is None or rig is None or p.phase in ("done", "aborted"):
            return
        now_s = rig.now_s()
        p.update(now_s)
        angle = None
        if feed is not None:
            # The samples since the last tick, placed at their own times (host clock -> trial
            # time), so the plot shows the wrist's real lag behind the target.
            samples = np.asarray(feed.recent_angle_samples(4000), dtype=float).reshape(-1, 2)
            if len(samples):
                angle = float(samples[-1, 1])
                new = samples[samples[:, 0] > self._last_sample_s]
                if p.phase == "recording" and len(new):
                    start_s = now_s - p.trial_time_s  # the trial's start on the host clock
                    step = max(1, len(new) // TRACE_PER_TICK)
                    for host_s, a in new[::-1][::step][::-1]:
                        self.trace.append((host_s - start_s, a))
                self._last_sample_s = float(samples[-1, 0])
        self._ticks += 1
        self._show(p, angle, redraw=self._ticks % REDRAW_EVERY == 0)

    def finish(self) -> None:
        """The session ended (all trials, or aborted): close the file in a worker thread (the
        recorder's disk thread may still be writing the last chunk)."""
        if self.writer is None:
            return
        writer, self.writer = self.writer, None
        complete = self.protocol is not None and self.protocol.phase == "done"
        if self.protocol is not None:
            self._show(self.protocol, None)
        self._set_message("Closing the session...")
        self.run_worker(lambda: self._close(writer, complete), thread=True, name="close-session",
                        exit_on_error=False)  # fmt: skip

    def _close(self, writer: Any, complete: bool) -> Any:
        """Worker thread: let the last trial take in its late samples and its account, detach
        the writer (in stream order), wait for the disk, close."""
        feed = self.wizard.feed
        if feed is not None:
            feed.flush(timeout_s=10.0)
            writer.update_metadata({"clock_alignment": feed.clock_alignment()})
            feed.set_writer(None)
            feed.flush()
        writer.close(complete=complete)
        return writer

    def on_worker_state_changed(self, event: Worker.StateChanged) -> None:
        if event.worker.name != "close-session":
            return
        if event.state is WorkerState.SUCCESS:
            writer: Any = event.worker.result
            self.state.session_path = writer.root
            self.state.report = None
            done = self.protocol is not None and self.protocol.phase == "done"
            feed = self.wizard.feed
            if feed is not None:
                self._account(feed)  # the last trial's account, now that it closed
            self._set_message(
                f"Session saved in {writer.root}. "
                + (
                    "Enter trains on it."
                    if done
                    else "Aborted: Enter trains on the complete trials."
                )
            )
        elif event.state is WorkerState.ERROR:
            self._set_message(f"[b red]Could not close the session:[/] {event.worker.error}")

    def action_redo(self) -> None:
        if self.protocol is None or self.writer is None:
            return  # not started, or the session is already closed: nothing to redo into
        try:
            self.protocol.redo()
        except SonojointError as err:  # nothing to redo yet
            self.notify(str(err), severity="warning")

    def action_abort(self) -> None:
        if self.protocol is not None and self.writer is not None:
            self.protocol.abort()

    def action_next(self) -> None:
        if self.protocol is None or self.protocol.phase not in ("done", "aborted"):
            self.notify("Record first (space starts; a aborts).", severity="warning")
            return
        self.wizard.next_step()

    def stop_workers(self) -> None:
        """Leaving mid-session (quit): abort, so the trial ends "aborted", and close the file
        here and now (the app is going away: no worker to wait for)."""
        if self.writer is None or self.protocol is None:
            return
        writer, self.writer = self.writer, None
        self.protocol.abort()
        self._close(writer, complete=False)

    def on_unmount(self) -> None:
        self.stop_workers()


def session_folder_name(participant: str) -> str:
    return f"{participant}-{datetime.now(UTC).strftime('%Y%m%dT%H%M%SZ')}"
