"""`sonojoint devices [--sim]`: what is connected: probe bridges, serial ports, CAN interfaces."""

from __future__ import annotations

import argparse
from typing import Any

from hal import discovery, usb_wire
from hal.errors import DeviceError

from ..arguments import add_usb_id_arguments


def add_parser(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "devices", help="list probes, goniometers, serial ports and CAN interfaces"
    )
    parser.add_argument("--sim", action="store_true", help="include the simulated devices")
    add_usb_id_arguments(parser)
    parser.set_defaults(run=run)


def _simulated() -> list[str]:
    from hal.goniometer import Goniometer, GoniometerConfig
    from hal.telemed import TelemedConfig, TelemedProbe
    from sim_devices.session import SimulatedSession

    lines = []
    session = SimulatedSession(prepare=False)  # nothing streams: no textures needed up front
    backend = session.probe_backend(realtime=True)
    with TelemedProbe(TelemedConfig(usb_wire.SIM_VID, usb_wire.SIM_PID), backend=backend) as p:
        lines.append(f"  {discovery.describe(p.info())}")
    with session.goniometer_pty() as pty, Goniometer(GoniometerConfig(pty.path)) as g:
        lines.append(f"  {discovery.describe(g.info())}")
    return lines


def run(args: argparse.Namespace) -> int:
    print("probe bridges (USB):")
    print("\n".join(discovery.usb_bridges(args.vid, args.pid).lines()))
    print("serial ports (goniometer adapters):")
    print("\n".join(discovery.serial_ports().lines("(none)")))
    print("CAN interfaces:")
    print("\n".join(discovery.can_interfaces().lines("(none)")))
    if args.sim:
        print("simulated devices (through the real drivers):")
        try:
            print("\n".join(_simulated()))
        except DeviceError as err:
            raise DeviceError(f"simulated devices failed: {err}") from err
    return 0
