"""Step 6: save the model to the store, then stream with it: the firmware loop on CAN.

Saving and loading back (so what streams is the file that was saved) run in a worker thread;
then the recorder lets go of the probe and `tui.golive.LiveRuntime` runs the loop in its own
thread. A UI timer shows the newest iteration (angle, state, healthy points) and the CAN
counters, five times a second.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical
from textual.widgets import Footer, Header, Static
from textual.worker import Worker, WorkerState

from hal.can_wire import State

from ..golive import LiveRuntime
from .base import StepScreen

STATE_COLOURS = {
    State.RUNNING: "green",
    State.DEGRADED: "yellow",
    State.FAULT: "red",
    State.STOPPED: "grey50",
}


class GoLiveScreen(StepScreen):
    step = 5
    BINDINGS: ClassVar[list[BindingType]] = [
        *StepScreen.BINDINGS,
        Binding("s", "stop", "Stop streaming"),
    ]
    DEFAULT_CSS = """
    GoLiveScreen .note { margin: 1 1 0 1; height: auto; }
    GoLiveScreen #angle { width: 1fr; height: 7; border: round $primary-darken-2; padding: 1 2;
                          text-style: bold; }
    GoLiveScreen #can { width: 1fr; height: 7; border: round $primary-darken-2; padding: 0 1; }
    """

    def __init__(self) -> None:
        super().__init__()
        self.runtime: LiveRuntime | None = None

    def compose(self) -> ComposeResult:
        yield Header()
        with Vertical():
            yield Static("Saving the model...", id="saved", classes="note")
            with Horizontal():
                yield Static("angle: -\nstate: -", id="angle")
                yield Static("CAN: -", id="can")
            yield Static("", id="status", classes="note")
        yield Footer()

    def on_mount(self) -> None:
        super().on_mount()
        self.query_one("#angle", Static).border_title = "live angle"
        self.query_one("#can", Static).border_title = "CAN"
        if not self.live:
            self.query_one("#saved", Static).update("Live data off: nothing saved or streamed.")
            return
        self.run_worker(self._save_and_start, thread=True, name="save-and-start",
                        exit_on_error=False)  # fmt: skip
        self.set_interval(1 / 5, self._refresh)

    def _save_and_start(self) -> LiveRuntime:
        """Worker thread: save, load back, release the probe from the recorder, start the loop."""
        wizard = self.wizard
        rig = self.state.rig
        assert rig is not None
        ref, path, estimator, fs_hz = wizard.save_model()
        self.state.model_ref, self.state.model_path = ref, path
        wizard.stop_feed()
        wizard.stop_heartbeat()  # the calibration ends on the bus; the loop boots its own link
        runtime = LiveRuntime(
            rig.probe,
            estimator,
            rig.can_spec,
            node=self.options.node,
            period_s=1 / fs_hz if fs_hz > 0 else 1 / 63,
            time_base="stream" if rig.simulated else "wall",
            truth=rig.truth,
            max_seconds=self.options.live_seconds,
        )
        self.runtime = runtime
        if rig.on_protocol_event is not None:
            # Simulated devices: after the session the simulated wrist rests; have it follow
            # trial 1's target again, so the live angle (and its error) shows something.
            from firmware_py.calibration.guided import ProtocolEvent

            from .record import plan_of

            target = plan_of(self.options).trial(0)
            rig.on_protocol_event(ProtocolEvent("trial_started", 0, rig.now_s(), target))
        runtime.start()
        return runtime

    def on_worker_state_changed(self, event: Worker.StateChanged) -> None:
        if event.worker.name != "save-and-start":
            return
        if event.state is WorkerState.SUCCESS:
            self.query_one("#saved", Static).update(
                f"[green]Saved[/] model {self.state.model_ref} ({self.state.model_path}). "
                f"Streaming on {self.state.rig.can_spec if self.state.rig else '?'}."
            )
            self.wizard.exit_code = 0
        elif event.state is WorkerState.ERROR:
            self.query_one("#saved", Static).update(f"[b red]Failed:[/] {event.worker.error}")

    def _refresh(self) -> None:
        runtime = self.runtime
        if runtime is None:
            return
        it = runtime.latest
        loop = runtime.loop
        if it is not None and loop is not None:
            colour = STATE_COLOURS.get(it.state, "white")
            angle = it.estimate.angle_deg if it.estimate is not None else math.nan
            points = it.estimate.n_healthy if it.estimate is not None else 0
            quality = it.estimate.quality if it.estimate is not None else None
            shown = "-" if quality is None else f"{quality.overall:.2f}"
            self.query_one("#angle", Static).update(
                f"angle: {angle:+7.1f} deg{'' if it.valid else ' (not valid)'}\n"
                f"state: [{colour}]{it.state.name}[/]\n"
                f"points: {points}/{loop.n_kept}   quality: {shown}   frames: {loop.stats.frames}"
            )
            s = loop.stats
            lines = [
                f"angle frames {s.angle_frames_sent} (valid {s.valid_frames_sent})",
                f"fault frames {s.fault_frames_sent}, send errors {s.can_send_errors}",
                f"heartbeats {loop.link.stats.heartbeats}",
            ]
            exo: Any = runtime.exo
            if exo is not None:
                e = exo.node.stats
                lines.append(f"exoskeleton: {e.accepted} accepted, {e.crc_errors} CRC errors")
            self.query_one("#can", Static).update("\n".join(lines))
        if runtime.done.is_set():
            why = runtime.error or (loop.stats.stop_reason if loop is not None else "")
            self.query_one("#status", Static).update(f"Streaming stopped: {why}. q quits.")

    def action_stop(self) -> None:
        if self.runtime is not None:
            self.runtime.stop()

    def stop_workers(self) -> None:
        if self.runtime is not None:
            self.runtime.stop()

    def on_unmount(self) -> None:
        self.stop_workers()
