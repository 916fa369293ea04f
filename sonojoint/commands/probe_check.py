"""`sonojoint probe-check [--sim] [--seconds S]`: stream from the probe and report its health.

Frame rate (wall clock and device clock), drops, duplicates, CRC errors, and latency: the
transport delay of each frame above the smallest one seen (clock offset and drift removed by
the same aligner the runtime uses). A probe that connects but sends nothing fails within
`--timeout` with a message that says so.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from hal import usb_wire
from hal.clock import ClockAligner
from hal.telemed import TelemedConfig, TelemedProbe
from sim_devices.usb_probe import FAULTS  # the fault names alone: the simulation loads lazily

from ..arguments import add_usb_id_arguments, positive_float


def add_parser(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "probe-check", help="stream from the probe; report rate, drops, duplicates, latency"
    )
    parser.add_argument("--sim", action="store_true", help="use the simulated probe bridge")
    parser.add_argument(
        "--seconds", type=positive_float, default=5.0, help="how long to stream (5)"
    )
    parser.add_argument("--timeout", type=positive_float, default=2.0, help="give up after (2 s)")
    add_usb_id_arguments(parser)
    parser.add_argument("--sim-fault", action="append", default=[], metavar="NAME",
                        choices=sorted(FAULTS), help="with --sim: inject a fault, once per "
                        f"--sim-fault ({', '.join(sorted(FAULTS))})")  # fmt: skip
    parser.set_defaults(run=run)


def _probe(args: argparse.Namespace) -> TelemedProbe:
    if args.sim:
        from sim_devices.session import SimulatedSession

        session = SimulatedSession()  # the simulated participant on the realistic phantom
        backend = session.probe_backend(realtime=True, faults=frozenset(args.sim_fault))
        ids = (usb_wire.SIM_VID, usb_wire.SIM_PID)
        return TelemedProbe(TelemedConfig(*ids, first_frame_timeout_s=args.timeout), backend)
    if args.vid is None or args.pid is None:
        from hal.errors import InputError

        raise InputError("give the bridge's --vid and --pid (read them with lsusb), or use --sim")
    config = TelemedConfig(args.vid, args.pid, first_frame_timeout_s=args.timeout)
    return TelemedProbe(config)


def run(args: argparse.Namespace) -> int:
    probe = _probe(args)
    aligner = ClockAligner(block_s=0.25)
    pairs: list[tuple[float, float]] = []
    with probe:
        info = probe.info()
        w, h = int(info.settings["width_px"]), int(info.settings["height_px"])
        print(f"probe {info.address}: {info.model}, serial {info.serial}, {w}x{h} px")
        probe.start()
        t0 = time.monotonic()
        while time.monotonic() - t0 < args.seconds:
            frame = probe.read(timeout_s=args.timeout)
            host_s = frame.host_time_ns * 1e-9
            aligner.add(frame.device_time_s, host_s)
            pairs.append((frame.device_time_s, host_s))
        elapsed = time.monotonic() - t0
    hc = probe.health
    dev = np.array([p[0] for p in pairs])
    host = np.array([p[1] for p in pairs])
    device_rate = (len(dev) - 1) / (dev[-1] - dev[0]) if len(dev) > 1 and dev[-1] > dev[0] else 0
    print(
        f"streamed {elapsed:.1f} s: {len(pairs)} frames, {len(pairs) / elapsed:.1f} frames/s "
        f"(device clock: {device_rate:.1f} frames/s)"
    )
    print(
        f"drops {hc.drops}, duplicates {hc.duplicates}, CRC errors {hc.crc_errors}, truncated "
        f"{hc.truncated}, stalls {hc.stalls}, reconnects {hc.reconnects}, timeouts {hc.timeouts}"
    )
    if len(pairs) > 2:
        delay_ms = (host - aligner.to_host(dev)) * 1e3
        delay_ms -= delay_ms.min()
        gaps_ms = np.diff(host) * 1e3
        print(
            f"latency above the minimum: median {np.median(delay_ms):.2f} ms, "
            f"p95 {np.percentile(delay_ms, 95):.2f} ms, max {delay_ms.max():.2f} ms; "
            f"frame interval {gaps_ms.mean():.1f} +/- {gaps_ms.std():.1f} ms"
        )
    return 0
