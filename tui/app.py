"""The calibration wizard: six screens, one after the other, over the devices of one `Rig`.

Threads: device I/O never runs on the UI thread. Opening the devices is a worker thread; from
then on the recorder's worker threads read the probe and the goniometer into bounded live
buffers (`latest_frame()`, `recent_angles(n)`) that the screens' timers read without blocking;
training and the firmware loop run in their own threads. Nothing calls `call_from_thread` per
sample: results come back as worker results, live data through those buffers.

`WizardOptions.live = False` opens no devices and starts no timers: the screens show their
layout with placeholders, for stable snapshot tests.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

from textual.app import App
from textual.binding import Binding, BindingType

from firmware_py.runtime.calibration_heartbeat import CalibrationHeartbeat
from hal.errors import InputError, SonojointError

from .rig import Rig, open_rig
from .screens.base import StepScreen
from .state import WizardOptions, WizardState


def _screens() -> list[type[StepScreen]]:
    from .screens.devices import DevicesScreen
    from .screens.golive import GoLiveScreen
    from .screens.placement import PlacementScreen
    from .screens.record import RecordScreen
    from .screens.train import TrainScreen
    from .screens.zero import ZeroScreen

    return [DevicesScreen, PlacementScreen, ZeroScreen, RecordScreen, TrainScreen, GoLiveScreen]


class CalibrationApp(App[int]):
    """`sonojoint calibrate`. The exit code (0: a model saved and streamed; 1: quit before)."""

    TITLE = "sonojoint calibrate"
    BINDINGS: ClassVar[list[BindingType]] = [Binding("ctrl+c", "quit", "Quit", show=False)]

    def __init__(
        self,
        options: WizardOptions | None = None,
        state: WizardState | None = None,
        start_at: int = 0,
    ) -> None:
        super().__init__()
        self.options = options or WizardOptions()
        self.state = state or WizardState()
        self.feed: Any = None  # the recorder's live buffers (firmware_py.calibration.recorder)
        # The node's CALIBRATING heartbeat on the rig's bus, from the devices to going live.
        self.heartbeat: CalibrationHeartbeat | None = None
        self.step_index = start_at
        self.exit_code = 1

    def on_mount(self) -> None:
        self.push_screen(_screens()[self.step_index]())

    # -- navigation -----------------------------------------------------------------------

    def goto(self, index: int) -> None:
        index = max(0, min(index, len(_screens()) - 1))
        self.step_index = index
        self.switch_screen(_screens()[index]())

    def next_step(self) -> None:
        self.goto(self.step_index + 1)

    def previous_step(self) -> None:
        self.goto(self.step_index - 1)

    # -- devices (called from worker threads) ---------------------------------------------

    def open_rig(self) -> Rig:
        """Open the devices and start the live feed (runs in the devices screen's worker)."""
        from .sim_rig import open_sim_rig

        rig = open_rig(self.options, open_sim_rig)
        try:
            self.feed = self.start_feed(rig)
        except SonojointError:
            rig.close()
            raise
        self.start_heartbeat(rig)
        return rig

    def start_heartbeat(self, rig: Rig) -> None:
        """Say CALIBRATING on the rig's bus until `stop_heartbeat` (going live, or the rig
        closing). A bus that cannot be opened is shown on the devices screen, not raised:
        calibrating needs no bus, going live does (and says so then)."""
        self.stop_heartbeat()
        heartbeat = CalibrationHeartbeat(rig.can_spec, self.options.node)
        heartbeat.start()
        self.heartbeat = heartbeat
        rig.on_close(self.stop_heartbeat)

    def stop_heartbeat(self) -> None:
        """End the calibration on the bus (one READY heartbeat) and close that link."""
        heartbeat, self.heartbeat = self.heartbeat, None
        if heartbeat is not None:
            heartbeat.stop()

    def start_feed(self, rig: Rig) -> Any:
        """The recorder on the rig's devices: live buffers now, a session writer when recording
        (`set_writer`). Its clock is the rig's, the one that stamps the samples."""
        from firmware_py.calibration.recorder import Recorder

        recorder = Recorder(rig.probe, rig.goniometer, None, clock_ns=rig.clock_ns)
        recorder.start()
        return recorder

    def stop_feed(self) -> None:
        feed, self.feed = self.feed, None
        if feed is not None:
            with contextlib.suppress(SonojointError):
                feed.stop()

    # -- session, training, store (called from worker threads) ----------------------------

    def store_root(self) -> Path:
        from firmware_py.calibration.model_store import default_store_root

        return self.options.store or default_store_root()

    def new_session_writer(self, plan: Any) -> Any:
        """A new session folder under the store: `sessions/<participant>/<UTC time>`."""
        from firmware_py.calibration.session_file import (
            SessionWriter,
            goniometer_calibration_dict,
        )

        from .screens.record import session_folder_name

        rig = self.state.rig
        assert rig is not None
        folder = self.store_root() / "sessions" / self.options.participant
        metadata = {
            "participant_id": self.options.participant,
            "goniometer_calibration": goniometer_calibration_dict(rig.goniometer.calibration),
            "plan": plan.as_dict(),
            "simulated": rig.simulated,
        }
        return SessionWriter(folder / session_folder_name(self.options.participant), metadata)

    def complete_trials(self) -> list[Any]:
        """The recorded session's complete trials, in recording order (as `sonojoint train`
        chooses them: `session_training.usable_trials`)."""
        return self.usable_trials()[0]

    def usable_trials(self) -> tuple[list[Any], list[str]]:
        """The trials to train on, and a note for each one skipped (redone, aborted, lossy:
        what it lost and why); raises, naming each, when none is left."""
        from firmware_py.calibration.session_file import open_session
        from firmware_py.calibration.session_training import usable_trials

        if self.state.session_path is None:
            raise InputError("nothing recorded yet")
        return usable_trials([open_session(self.state.session_path)])

    def train(self, recordings: list[Any], progress: Callable[[int], None] | None = None) -> Any:
        from firmware_py.calibration.training import train
        from firmware_py.estimation.estimator import EstimatorConfig

        config = EstimatorConfig.for_session(self.options.max_points, self.options.lam)
        return train(
            recordings,
            lam=config.ridge_lambda,
            config=config,
            thresholds=self.options.thresholds,
            progress=progress,
        )

    def save_model(self) -> tuple[str, Path, Any, float]:
        """Save the accepted model to the store, load it back checked against the live probe.

        Returns the entry id, its path, an estimator from the file as loaded, and its frame
        rate: what streams is what was saved.
        """
        from firmware_py.calibration.model_store import LiveProbe, ModelStore
        from firmware_py.calibration.session_file import open_session
        from firmware_py.calibration.session_training import model_metadata, usable_trials

        report = self.state.report
        if report is None or self.state.session_path is None:
            raise InputError("no trained model to save")
        model = report.accept()
        # The same metadata `sonojoint train` stores: participant, probe, geometry, sessions.
        session = open_session(self.state.session_path)
        trials, _skipped = usable_trials([session])
        metadata = model_metadata([session], trials)
        store = ModelStore(self.store_root())
        entry = store.save(model, metadata)
        frame = self.feed.latest_frame() if self.feed is not None else None
        live = LiveProbe.from_frame(frame) if frame is not None else None
        loaded = store.load(entry.id, live)
        return entry.id, entry.path, loaded.to_estimator(), loaded.fs_hz

    def shutdown(self) -> None:
        """Stop every thread the wizard started and close the devices (idempotent)."""
        for screen in self.screen_stack:
            stop = getattr(screen, "stop_workers", None)
            if stop is not None:
                stop()
        self.stop_feed()
        if self.state.rig is not None:
            self.state.rig.close()
            self.state.rig = None

    async def action_quit(self) -> None:
        self.shutdown()
        self.exit(self.exit_code)

    def on_unmount(self) -> None:
        self.shutdown()
