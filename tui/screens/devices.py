"""Step 1: which devices are there and are they healthy; simulated ones when there is no hardware.

Opening the devices is I/O (USB enumeration, a serial handshake): it runs in a worker thread and
the table fills in when it is done. The counters under the table are plain integers the drivers
bump, read by a UI timer twice a second, with the rates they imply (what `sonojoint
probe-check` measures at length).
"""

from __future__ import annotations

import time
from typing import ClassVar

from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Vertical
from textual.widgets import DataTable, Footer, Header, Static
from textual.worker import Worker, WorkerState

from ..rig import DeviceStatus, Rig, health_line
from .base import StepScreen


class DevicesScreen(StepScreen):
    step = 0
    BINDINGS: ClassVar[list[BindingType]] = [
        *StepScreen.BINDINGS,
        Binding("enter,n", "next", "Continue"),
        Binding("r", "rescan", "Rescan"),
    ]
    DEFAULT_CSS = """
    DevicesScreen #devices { height: auto; max-height: 10; }
    DevicesScreen .note { margin: 1 1 0 1; }
    """

    def __init__(self) -> None:
        super().__init__()
        self._last: tuple[float, tuple[int, int]] | None = None  # (time, sample counts)

    def compose(self) -> ComposeResult:
        yield Header()
        with Vertical():
            yield Static(
                "Looking for the probe, the goniometer and CAN...", id="mode", classes="note"
            )
            table: DataTable[str] = DataTable(id="devices", cursor_type="row", zebra_stripes=True)
            table.can_focus = False  # display only: Enter and the keys belong to the screen
            yield table
            yield Static("", id="health", classes="note")
            yield Static(
                "Enter continues to probe placement once both devices answer.", classes="note"
            )
        yield Footer()

    def on_mount(self) -> None:
        super().on_mount()
        table = self.query_one(DataTable)
        table.add_columns("device", "status", "detail")
        if self.state.rig is not None:
            self._show(self.state.rig)
        elif self.live:
            self.action_rescan()
        else:
            self.query_one("#mode", Static).update("Live data off: no devices opened.")
        self.set_interval(0.5, self._refresh_health)

    def action_rescan(self) -> None:
        if not self.live:
            return
        if self.state.rig is not None:
            self.wizard.stop_feed()  # its threads read these devices: stop them first
            self.state.rig.close()
            self.state.rig = None
        self.query_one("#mode", Static).update("Looking for the probe, the goniometer and CAN...")
        self.query_one(DataTable).clear()
        self.run_worker(self.wizard.open_rig, thread=True, name="open-rig", exclusive=True,
                        exit_on_error=False)  # fmt: skip

    def on_worker_state_changed(self, event: Worker.StateChanged) -> None:
        if event.worker.name != "open-rig":
            return
        if event.state is WorkerState.SUCCESS and isinstance(event.worker.result, Rig):
            self.state.rig = event.worker.result
            self._show(event.worker.result)
        elif event.state is WorkerState.ERROR:
            self.query_one("#mode", Static).update(
                f"[b red]Devices failed:[/] {event.worker.error}. Press r to rescan."
            )

    def show_statuses(self, statuses: list[DeviceStatus], mode: str) -> None:
        """Fill the table (also used by snapshot tests with live data off)."""
        self.query_one("#mode", Static).update(mode)
        table = self.query_one(DataTable)
        table.clear()
        for s in statuses:
            table.add_row(s.device, "[green]ok[/]" if s.ok else "[red]missing[/]", s.detail)

    def _show(self, rig: Rig) -> None:
        if rig.fallback:
            mode = f"[b yellow]No hardware ({rig.fallback}).[/] Simulated devices."
        elif rig.simulated:
            mode = "[b yellow]Simulated devices (--sim)[/], through the real drivers."
            if self.options.speed != 1:
                mode += f" Time runs {self.options.speed:g}x faster than real time."
        else:
            mode = "[b green]Hardware found.[/]"
        self.show_statuses(rig.statuses, mode)

    def _refresh_health(self) -> None:
        rig = self.state.rig
        if rig is None:
            return
        # Rates over the last half second, on the wall clock (what the clinician sees happen).
        now = time.monotonic()
        counts = (rig.probe.health.samples, rig.goniometer.health.samples)
        rates = ["-", "-"]
        if self._last is not None and now > self._last[0]:
            dt = now - self._last[0]
            rates = [f"{(c - c0) / dt:.0f}/s" for c, c0 in zip(counts, self._last[1], strict=True)]
        self._last = (now, counts)
        heartbeat = self.wizard.heartbeat
        self.query_one("#health", Static).update(
            f"probe {rates[0]}: {health_line(rig.probe)}\n"
            f"goniometer {rates[1]}: {health_line(rig.goniometer)}\n"
            f"CAN: {heartbeat.status if heartbeat is not None else 'no heartbeat'}"
        )

    def action_next(self) -> None:
        if self.state.rig is None:
            self.notify(
                "No devices yet: wait for the scan, or press r to rescan.", severity="warning"
            )
            return
        self.wizard.next_step()
