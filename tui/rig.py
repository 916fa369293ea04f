"""The devices the wizard works with: a probe, a goniometer, a CAN spec, real or simulated.

Real devices are opened from the options (--vid/--pid for the probe bridge, --port for the
goniometer adapter). With `--sim`, or when either real device is missing, the simulated devices
are used instead, through the real drivers (the pyusb probe driver on the simulated bridge
backend, the serial goniometer driver on a pty), and `Rig.fallback` says why. Opening is device
I/O: the devices screen calls `open_rig` from a worker thread, never from the UI thread.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from hal import discovery
from hal.calibration import GoniometerCalibration
from hal.device import AngleSource, ProbeSource
from hal.errors import DeviceError, InputError
from hal.goniometer import Goniometer, GoniometerConfig, GoniometerHealth
from hal.telemed import TelemedConfig, TelemedProbe
from hal.types import Frame

from .state import WizardOptions


@dataclass(frozen=True)
class DeviceStatus:
    """One row of the devices screen."""

    device: str
    ok: bool
    detail: str


@dataclass
class Rig:
    probe: ProbeSource
    goniometer: Goniometer
    can_spec: str
    simulated: bool
    statuses: list[DeviceStatus] = field(default_factory=list)
    fallback: str | None = None  # why simulated devices are used without --sim
    truth: Callable[[Frame], float] | None = None  # simulated: the true angle of a frame
    sim: object | None = None  # the simulated session, kept alive with the devices
    # The host clock that stamps the samples (sped up for simulated devices at --speed X): the
    # guided protocol runs on it, so trials start and end where the samples say they do.
    clock_ns: Callable[[], int] = time.monotonic_ns
    # Simulated devices: the guided protocol's events, so that the simulated wrist follows.
    on_protocol_event: Callable[[Any], None] | None = None
    _closers: list[Callable[[], None]] = field(default_factory=list)

    def on_close(self, close: Callable[[], None]) -> None:
        """Call `close` when the rig closes (in reverse order of registration)."""
        self._closers.append(close)

    def now_s(self) -> float:
        return self.clock_ns() * 1e-9

    def close(self) -> None:
        """Stop and close everything, last opened first; errors of a device gone are ignored."""
        while self._closers:
            with contextlib.suppress(DeviceError, OSError):
                self._closers.pop()()


def _real(options: WizardOptions) -> tuple[Rig | None, list[DeviceStatus], str]:
    """The real devices, or None and why not."""
    statuses: list[DeviceStatus] = []
    missing = []
    probe: TelemedProbe | None = None
    gonio: Goniometer | None = None
    if options.vid is None or options.pid is None:
        bridges = discovery.usb_bridges()
        found = ", ".join(bridges.items) or bridges.note or "none found"
        statuses.append(DeviceStatus("probe (USB)", False, f"no --vid/--pid given ({found})"))
        missing.append("probe")
    else:
        probe = TelemedProbe(TelemedConfig(options.vid, options.pid))
        try:
            probe.open()
            statuses.append(DeviceStatus("probe (USB)", True, discovery.describe(probe.info())))
        except DeviceError as err:
            statuses.append(DeviceStatus("probe (USB)", False, str(err)))
            missing.append("probe")
            probe = None
    if options.port is None:
        ports = ", ".join(discovery.serial_ports().items) or "none"
        statuses.append(DeviceStatus("goniometer (serial)", False, f"no --port given ({ports})"))
        missing.append("goniometer")
    else:
        calibration = GoniometerCalibration()  # nominal gains: the zero step sets channel 0
        if options.gonio_calibration is not None:
            calibration = GoniometerCalibration.load(options.gonio_calibration)
        gonio = Goniometer(GoniometerConfig(options.port, calibration=calibration))
        try:
            gonio.open()
            serial = gonio.info().serial
            if calibration.sensor_serial and calibration.sensor_serial != serial:
                gonio.close()
                raise DeviceError(
                    f"{options.gonio_calibration} is the calibration of sensor "
                    f"{calibration.sensor_serial!r}, the connected one is {serial!r}: recalibrate"
                )
            statuses.append(
                DeviceStatus("goniometer (serial)", True, discovery.describe(gonio.info()))
            )
        except DeviceError as err:
            statuses.append(DeviceStatus("goniometer (serial)", False, str(err)))
            missing.append("goniometer")
            gonio = None
    if probe is None or gonio is None:
        for device in (probe, gonio):
            if device is not None:
                device.close()
        return None, statuses, " and ".join(missing) + " not found"
    can_spec = options.can or "socketcan:can0"
    rig = Rig(probe, gonio, can_spec, simulated=False, statuses=statuses)
    rig.on_close(probe.close)
    rig.on_close(gonio.close)
    return rig, statuses, ""


def _can_status(spec: str) -> DeviceStatus:
    listing = discovery.can_interfaces()
    interface = spec.partition(":")[0]
    seen = any(item.startswith(f"{interface}:") for item in listing.items)
    ok = seen or interface == "virtual"
    return DeviceStatus("CAN", ok, f"{spec} ({'available' if ok else 'not seen'})")


def open_rig(options: WizardOptions, open_sim: Callable[[WizardOptions], Rig]) -> Rig:
    """The real devices, or the simulated ones (with --sim, or when a real one is missing).

    `open_sim` builds the simulated rig (`tui.sim_rig.open_sim_rig`); it is passed in so this
    module does not import the simulators on a device that has the hardware.
    """
    if options.speed != 1.0 and not options.sim:
        raise InputError("--speed runs simulated devices faster than real time: give --sim too")
    fallback = None
    if not options.sim:
        rig, statuses, why = _real(options)
        if rig is not None:
            rig.statuses.append(_can_status(rig.can_spec))
            return rig
        fallback = f"{why}: using simulated devices"
    rig = open_sim(options)
    rig.fallback = fallback
    if fallback:
        rig.statuses = [*statuses, *rig.statuses]
    rig.statuses.append(_can_status(rig.can_spec))
    return rig


def health_line(device: AngleSource | ProbeSource) -> str:
    """The device's counters, for a status line: what arrived and what went wrong."""
    h = device.health
    line = (
        f"{h.samples} samples, {h.drops} dropped, {h.duplicates} duplicates, "
        f"{h.crc_errors} CRC errors, {h.timeouts} timeouts, {h.reconnects} reconnects"
    )
    if isinstance(h, GoniometerHealth):
        # Frames that passed the CRC but were not real (docs/protocols.md, checks beyond it).
        line += f", {h.rejected} implausible frames rejected"
        if h.restarts:
            line += f", {h.restarts} adapter restarts"
    return line
