"""`sonojoint record OUTDIR`: a headless guided recording session (the wizard's record step).

The guided protocol runs on the host clock that stamps the samples; the recorder writes each
trial into the session folder OUTDIR (docs/formats.md) as it goes, crash-safe: Ctrl-C, SIGTERM
or a kill leave a readable session, marked incomplete.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from types import FrameType
from typing import Any

from firmware_py.calibration.delivery import NOUN
from firmware_py.calibration.guided import GuidedPlan, GuidedProtocol, Listener
from firmware_py.calibration.model_store import check_participant_id
from firmware_py.calibration.recorder import Recorder
from firmware_py.calibration.session_file import (
    SessionWriter,
    goniometer_calibration_dict,
    open_session,
)
from hal.calibration import GoniometerCalibration
from hal.device import AngleSource, ClockNs, ProbeSource
from hal.errors import DeviceError, InputError

from ..arguments import add_usb_id_arguments, non_negative_float, positive_float
from ..progress import StatusLine

# The simulated probe's frames (1.5 times as wide as high) must fit the driver's 1 MiB transfer
# (hal/telemed.py `max_frame_bytes`): 1024 px high overflowed it ("[Errno 75] Overflow").
SIM_MIN_PX, SIM_MAX_PX = 32, 800

HELP = """\
Guides a participant through N trials of the paper's target (a sine about 0 deg, period
--period-s, each cycle's amplitude drawn from 20/40/60 deg, C cycles of which the first 2 and
the last are dropped when training; a countdown before each trial and a rest between them)
and records the probe's frames and the goniometer's samples into the session folder OUTDIR (it
must not exist, or be empty). One status line shows the trial, the cycle and the time left.

Devices: --sim uses the simulated probe bridge (pyusb driver) and goniometer adapter (serial
driver on a pty) with a simulated participant who follows the target; --speed X runs that
session X times faster than real time (sim only). Real devices: the probe bridge's --vid/--pid
(lsusb) and the goniometer adapter's --port, with its calibration (--gonio-calibration).

Ctrl-C (or SIGTERM) aborts: the trial being recorded is kept, marked aborted, and the session
is marked incomplete; a kill -9 loses at most the last second (the trial reads as incomplete).
Read the session with `sonojoint export` or from Python (docs/formats.md).

Every trial counts what each device should have delivered and what it did (the status line
warns while a device delivers short); a trial that lost more than 5 % of its frames or samples,
or went 0.25 s without one, is marked lossy in its files, with the cause (disk queue full,
device drops, SEQ gaps, device timeouts), and `train` skips it. Exit code 3: the session was
recorded, but a trial is lossy (with --sim, the line says which --speed to use instead).
"""

EXIT_LOSSY = 3


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "record",
        help="record guided calibration trials into a session folder",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("outdir", type=Path, metavar="OUTDIR", help="the session folder to create")
    p.add_argument("--sim", action="store_true", help="simulated probe, goniometer, participant")
    p.add_argument("--trials", type=int, default=5, metavar="N", help="trials (default 5)")
    p.add_argument(
        "--cycles", type=int, default=18, metavar="C", help="target cycles per trial (default 18)"
    )
    p.add_argument(
        "--period-s", type=positive_float, default=4.0, help="target period (default 4 s)"
    )
    # Both spellings, so that a `sonojoint calibrate` command line works here too.
    p.add_argument(
        "--rest-s",
        "--rest",
        type=non_negative_float,
        default=10.0,
        help="rest between trials (default 10)",
    )
    p.add_argument(
        "--countdown-s",
        "--countdown",
        type=non_negative_float,
        default=3.0,
        help="before each trial (default 3)",
    )
    p.add_argument(
        "--speed",
        type=positive_float,
        metavar="X",
        help="with --sim: run X times faster than real time",
    )
    p.add_argument(
        "--participant", default="anonymous", metavar="ID", help="participant id (metadata)"
    )
    p.add_argument(
        "--seed", type=int, default=0, metavar="S", help="target amplitudes (and sim) seed"
    )
    p.add_argument(
        "--size",
        type=int,
        default=256,
        help=f"with --sim: frame height in px, {SIM_MIN_PX}..{SIM_MAX_PX} (256)",
    )
    add_usb_id_arguments(p)
    p.add_argument("--port", help="goniometer adapter serial port (e.g. /dev/ttyUSB0)")
    p.add_argument("--baud", type=int, default=460800, help="goniometer baud rate (460800)")
    p.add_argument(
        "--gonio-calibration", type=Path, metavar="FILE", help="goniometer calibration (JSON)"
    )
    p.set_defaults(run=run)


def _plan(args: argparse.Namespace) -> GuidedPlan:
    drop_first, drop_last = (2, 1) if args.cycles >= 4 else (0, 0)
    return GuidedPlan(
        n_trials=args.trials, n_cycles=args.cycles, period_s=args.period_s,
        drop_first=drop_first, drop_last=drop_last, rest_s=args.rest_s,
        countdown_s=args.countdown_s, seed=args.seed,
    )  # fmt: skip


class _Devices:
    """The probe and goniometer to record from, with the clock they stamp samples on."""

    def __init__(
        self,
        probe: ProbeSource,
        goniometer: AngleSource,
        clock_ns: ClockNs,
        calibration: GoniometerCalibration,
        listener: Listener | None = None,
        extra: dict[str, Any] | None = None,
        sim_speed: float | None = None,
    ) -> None:
        self.probe, self.goniometer, self.clock_ns = probe, goniometer, clock_ns
        self.calibration = calibration
        self.listener = listener
        self.extra = extra or {}
        self.sim_speed = sim_speed  # simulated devices: their --speed (for advice on losses)


def _open_devices(args: argparse.Namespace, stack: ExitStack) -> _Devices:
    if args.sim:
        from ..sim_recording import sim_rig

        if not SIM_MIN_PX <= args.size <= SIM_MAX_PX:
            raise InputError(f"--size must be {SIM_MIN_PX}..{SIM_MAX_PX} px, got {args.size}")
        speed = 1.0 if args.speed is None else args.speed
        rig = stack.enter_context(sim_rig(seed=args.seed, speed=speed, height_px=args.size))
        sim = {"simulated": {"seed": args.seed, "speed": speed, "height_px": args.size}}
        return _Devices(
            rig.probe, rig.goniometer, rig.clock_ns, rig.goniometer.calibration,
            rig.session.on_protocol_event, sim, sim_speed=speed,
        )  # fmt: skip
    if args.speed is not None:
        raise InputError("--speed needs --sim: real devices only run in real time")
    if args.vid is None or args.pid is None or args.port is None:
        raise InputError(
            "real devices need the probe bridge's --vid and --pid (see lsusb) and the goniometer "
            "adapter's --port; or use --sim"
        )
    from hal.goniometer import Goniometer, GoniometerConfig
    from hal.telemed import TelemedConfig, TelemedProbe

    calibration = (
        GoniometerCalibration.load(args.gonio_calibration)
        if args.gonio_calibration
        else GoniometerCalibration()
    )
    probe = TelemedProbe(TelemedConfig(args.vid, args.pid))
    goniometer = Goniometer(GoniometerConfig(args.port, args.baud, calibration=calibration))
    return _Devices(probe, goniometer, time.monotonic_ns, calibration)


@contextmanager
def _interrupt_on_sigterm() -> Iterator[None]:
    """SIGTERM stops the session as Ctrl-C does (the handler raises KeyboardInterrupt)."""

    def handler(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _warning(recorder: Recorder, sim_speed: float | None) -> str:
    """A stream delivering short of the tolerance right now, or a device problem ('' if none)."""
    if sim_speed is not None:
        from ..sim_recording import live_advice

        advice = live_advice(sim_speed, recorder.live())
        if advice:
            return advice
    short = [f"{k} delivering {v.delivered_fraction:.0%} of its {NOUN[k]}"
             for k, v in recorder.live().items() if v.short]  # fmt: skip
    return "; ".join(short) or (recorder.last_problem or "")


def _status(
    protocol: GuidedProtocol, recorder: Recorder, sim_speed: float | None = None
) -> tuple[str, object]:
    p = protocol.plan
    left = protocol.time_left_s
    clock = f"{int(left // 60)}:{int(left % 60):02d} left"
    trial = f"trial {protocol.trial_index + 1}/{p.n_trials}"
    phase = protocol.phase
    if phase == "countdown":
        text = f"{trial}: starts in {protocol.phase_time_left_s:.0f} s"
    elif phase == "recording":
        angles = recorder.recent_angles(1)
        measured = f"{angles[-1]:+5.0f}" if len(angles) else "  n/a"
        text = (
            f"{trial} cycle {protocol.cycle_index + 1}/{p.n_cycles}: target "
            f"{protocol.target_now_deg():+5.0f} deg, measured {measured} deg"
        )
    elif phase == "rest":
        text = f"rest {protocol.phase_time_left_s:.0f} s, then trial {protocol.trial_index + 2}"
    else:
        text = str(phase)
    c = recorder.counters()
    warning = _warning(recorder, sim_speed)
    line = f"{text} | {clock} | {c.frames_written} frames, {c.angles_written} angles"
    return line + (f" | {warning}" if warning else ""), (phase, protocol.trial_index, warning)


def _drive(
    protocol: GuidedProtocol, recorder: Recorder, poll_s: float, show: Callable[[], None]
) -> None:
    while protocol.update(recorder.now_s()) != "done":
        if recorder.error is not None:
            raise DeviceError(recorder.error)
        show()
        time.sleep(poll_s)


def run(args: argparse.Namespace) -> int:
    # The id names the model store's folder: refused now, not after the recording (train).
    check_participant_id(args.participant, "--participant")
    plan = _plan(args)
    status = StatusLine()
    with ExitStack() as stack:
        devices = _open_devices(args, stack)
        for device in (devices.probe, devices.goniometer):
            stack.enter_context(device)  # opened now: a missing device fails before OUTDIR exists
        info = {d.kind: _info(d) for d in (devices.probe, devices.goniometer)}
        metadata = {
            "participant_id": args.participant,
            "plan": plan.as_dict(),
            "goniometer_calibration": goniometer_calibration_dict(devices.calibration),
            "devices": info,
            **devices.extra,
        }
        writer = SessionWriter(args.outdir, metadata)
        recorder = Recorder(devices.probe, devices.goniometer, writer, clock_ns=devices.clock_ns)
        protocol = GuidedProtocol(plan)
        if devices.listener is not None:
            protocol.add_listener(devices.listener)
        protocol.add_listener(recorder.handle)
        # Poll often enough that the status line (and a sped-up session) keeps up.
        speed = float(args.speed or 1.0)
        poll_s = min(0.05, 0.5 / speed)
        try:
            with _interrupt_on_sigterm():
                recorder.start()
                show = lambda: status.show(*_status(protocol, recorder, devices.sim_speed))  # noqa: E731
                _drive(protocol, recorder, poll_s, show)
                recorder.flush(timeout_s=10.0)  # the last trial's late samples, then its account
                recorder.stop()
                writer.close(complete=True)
        except (KeyboardInterrupt, DeviceError):
            _abandon(protocol, recorder, writer)
            status.done(f"stopped: the session in {args.outdir} is incomplete (readable)")
            raise
        finally:
            recorder.stop()
    status.done()
    return _summary(args.outdir, devices.sim_speed)


def _info(device: ProbeSource | AngleSource) -> dict[str, Any]:
    i = device.info()
    return {
        "model": i.model, "serial": i.serial, "firmware": i.firmware, "address": i.address,
        "settings": dict(i.settings),
    }  # fmt: skip


def _abandon(protocol: GuidedProtocol, recorder: Recorder, writer: SessionWriter) -> None:
    """Stop as cleanly as an interruption allows: what was recorded stays readable."""
    try:
        if protocol.started:
            protocol.abort()  # a trial being recorded ends "aborted"
        recorder.stop()
    finally:
        writer.close(complete=False)


def _summary(outdir: Path, sim_speed: float | None) -> int:
    """What was written, trial by trial, with what each lost; EXIT_LOSSY if a trial is lossy."""
    session = open_session(outdir)
    state = "complete" if session.complete else "incomplete"
    print(f"wrote {outdir} ({state}): {len(session.trials)} recordings")
    lossy = []
    for t in session.trials:
        account = t.delivery.summary() if t.delivery is not None else ""
        print(f"  {t.name}: {t.status}, {account}")
        if t.lossy and t.status == "complete":
            lossy.append(t)
    code = 0
    if lossy:
        names = ", ".join(t.name for t in lossy)
        print(f"{len(lossy)} of {len(session.trials)} trials lossy ({names}): train skips them")
        if sim_speed is not None:
            from ..sim_recording import speed_advice

            advice = speed_advice(sim_speed, [t.delivery for t in lossy if t.delivery])
            if advice:
                print(advice)
        code = EXIT_LOSSY
    sys.stdout.flush()
    return code
