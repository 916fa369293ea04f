"""Simulated devices for a guided recording: the wiring shared by `sonojoint record --sim` and
the calibration wizard.

The probe is the simulated bridge through the real pyusb driver, the goniometer the simulated
adapter on a pty through the real serial driver, both imaging and sampling one guided simulated
participant (`SimulatedSession(guided=True)`), in real time sped up `speed` times. The drivers
stamp host times with the session's scaled clock (`clock_ns`): drive the guided protocol with
`Recorder(..., clock_ns=rig.clock_ns)` and add `rig.session.on_protocol_event` as a protocol
listener, so that the simulated wrist follows the trials the screen shows.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_py.calibration.delivery import TrialDelivery, suggested_speed
from firmware_py.calibration.recorder import LiveDelivery
from hal import usb_wire
from hal.goniometer import Goniometer, GoniometerConfig
from hal.lifecycle import Closeable
from hal.telemed import TelemedConfig, TelemedProbe
from sim_devices.gonio_sim import PtyGoniometer
from sim_devices.participant import ParticipantConfig
from sim_devices.session import DEFAULT_HEIGHT_PX, SimulatedSession, phantom_config


@dataclass
class SimRig(Closeable):
    session: SimulatedSession
    probe: TelemedProbe
    goniometer: Goniometer
    pty: PtyGoniometer

    def clock_ns(self) -> int:
        return self.session.host_clock_ns()

    def close(self) -> None:
        self.probe.close()
        self.goniometer.close()
        self.pty.close()


def sim_rig(seed: int = 0, speed: float = 1.0, height_px: int = DEFAULT_HEIGHT_PX) -> SimRig:
    """The simulated probe and goniometer of one guided participant (not opened yet).

    The goniometer gets the adapter's exact calibration (what zeroing and calibration moves
    would find), so its angle is the participant's, plus sensor noise.
    """
    session = SimulatedSession(
        seed,
        participant=ParticipantConfig(seed=seed),
        phantom=phantom_config(seed, height_px=height_px),
        guided=True,
        speed=speed,
    )
    # A bridge holds some frames for a host that reads late, as a real one would: at speed X
    # every scheduling hiccup is X times longer in session time, and without the ring buffer
    # the frames after it would all arrive late (their host stamps with them). 64 frames (1 s at
    # 63 Hz): with 16, a full test suite's process stalled long enough to lose 3 % of a trial.
    backend = session.probe_backend(realtime=True, max_backlog_frames=64)
    config = TelemedConfig(usb_wire.SIM_VID, usb_wire.SIM_PID)
    probe = TelemedProbe(config, backend=backend, clock_ns=session.host_clock_ns)
    pty = session.goniometer_pty(max_backlog_samples=256)  # a 4 KiB FIFO: 256 frames of 17 B
    gonio_config = GoniometerConfig(pty.path, calibration=pty.core.exact_calibration())
    goniometer = Goniometer(gonio_config, clock_ns=session.host_clock_ns)
    return SimRig(session, probe, goniometer, pty)


# Causes that a simulated device falling behind produces (the host reads late, or the bridge
# cannot render its frames in time: both leave SEQ gaps or a stream that ends early).
_BEHIND = {"seq_gaps", "missing", "gap"}


def speed_advice(speed: float, deliveries: list[TrialDelivery]) -> str | None:
    """What to change when simulated devices lost data: a lower --speed (from the share they
    delivered at this one), or at real time a smaller image. None when nothing was lost so."""
    worst = 1.0
    for delivery in deliveries:
        for name, stream in delivery.streams().items():
            causes = {c.code for c in delivery.causes() if c.stream == name}
            if stream.lossy() and causes & _BEHIND and stream.expected:
                worst = min(worst, stream.received / stream.expected)
    if worst >= 1.0:
        return None
    kept = f"they delivered {worst:.0%} of what they numbered"
    if speed > 1.0:
        lower = suggested_speed(speed, worst)
        return (
            f"the simulated devices could not keep up at --speed {speed:g} ({kept}): use "
            f"--speed {lower:g} or lower (or a smaller image)"
        )
    return f"the simulated devices could not keep up in real time ({kept}): use a smaller image"


def live_advice(speed: float, live: dict[str, LiveDelivery]) -> str | None:
    """The same, live: a stream that delivers short of the tolerance right now."""
    short = {k: v for k, v in live.items() if v.short}
    if not short:
        return None
    worst = min(v.delivered_fraction for v in short.values())
    what = ", ".join(f"{k} {v.delivered_fraction:.0%}" for k, v in short.items())
    if speed > 1.0:
        return f"delivering {what}: too fast, try --speed {suggested_speed(speed, worst):g}"
    return f"delivering {what}: the simulated devices cannot keep up"
