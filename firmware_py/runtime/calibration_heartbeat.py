"""The node's heartbeat while the calibration wizard runs: state CALIBRATING on the bus.

During a calibration nothing streams angles, and an exoskeleton that hears nothing from the
node cannot tell a node being calibrated from one that is dead. This thread says which: from
the moment the wizard has its devices until it goes live, the node's 10 Hz heartbeat (0x700 +
node) carries CALIBRATING, through the same `StateMachine` transitions as the firmware
(BOOT -> READY -> CALIBRATING, and CALIBRATING -> READY when the wizard ends, with one last
heartbeat saying READY). Then the wizard's `LiveRuntime` opens its own link and boots the loop.

The bus is a convenience here, not a safety path: no angle is sent, so a bus that cannot be
opened or a send that fails is counted and shown (`status`), never raised into the wizard.
"""

from __future__ import annotations

import threading

from hal.can_link import CanConfig, CanLink
from hal.can_wire import State
from hal.errors import SonojointError

from .state import StateMachine

# How often the thread wakes to let `CanLink.poll` send a heartbeat when one is due (10 Hz):
# a heartbeat is at most this late.
POLL_PERIOD_S = 0.02


class CalibrationHeartbeat:
    """`start()` when the wizard has its devices, `stop()` before going live (idempotent)."""

    def __init__(self, can_spec: str, node_id: int = 1) -> None:
        self.where = f"{can_spec}, node {node_id}"
        self.machine = StateMachine()
        self.link: CanLink | None = None  # open between `start` and `stop`
        self._config = (can_spec, node_id)
        self.error: str | None = None  # why the bus could not be opened, or the last send error
        self.send_errors = 0
        self.heartbeats = 0  # sent, the last READY one included
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def state(self) -> State:
        return self.machine.state

    def start(self) -> None:
        if self._thread is not None:
            return
        spec, node_id = self._config
        try:  # a spec that does not parse, an interface that is not there: shown, not raised
            link = CanLink(CanConfig.from_spec(spec, node_id=node_id))
            link.open()
        except SonojointError as err:
            self.error = str(err)
            return
        self.link = link
        self.machine.boot_done()
        self.machine.begin_calibration()
        self._thread = threading.Thread(
            target=self._run, args=(link,), name="calibration-heartbeat", daemon=True
        )
        self._thread.start()

    def _run(self, link: CanLink) -> None:
        while not self._stop.is_set():
            self._poll(link)
            self._stop.wait(POLL_PERIOD_S)

    def _poll(self, link: CanLink) -> None:
        link.state = self.machine.state
        try:
            link.poll()
        except SonojointError as err:  # CanSendError, CanBusOffError
            self.send_errors += 1
            self.error = str(err)
        self.heartbeats = link.stats.heartbeats

    def stop(self) -> None:
        """End the calibration: one heartbeat saying READY, then the bus is closed."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stop.set()
        thread.join(timeout=1.0)
        link, self.link = self.link, None
        assert link is not None  # opened by `start`, which started the thread
        self.machine.end_calibration()
        try:
            link.send_heartbeat(self.machine.state)
        except SonojointError as err:
            self.send_errors += 1
            self.error = str(err)
        self.heartbeats = link.stats.heartbeats
        link.close()

    @property
    def status(self) -> str:
        """One line for the wizard: what the bus hears from the node, or why it hears nothing."""
        if self.heartbeats == 0 and self.error:
            return f"no heartbeat on {self.where}: {self.error}"
        failed = f", {self.send_errors} failed ({self.error})" if self.send_errors else ""
        return f"heartbeat {self.state.name} on {self.where}: {self.heartbeats} sent{failed}"
