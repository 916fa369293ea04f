"""Fault-matrix rows on the simulator: the real pyusb driver on the simulated bridge.

The model is calibrated on the simulated participant's trial 0 (as `sonojoint demo` and the
runtime tests calibrate it) and runs on trial 1 through `sonojoint.runtime_sim`'s wiring: the
real `TelemedProbe` on the simulated bridge's pyusb backend, images from the phantom through
`ImageFaults` (the simulator's frozen, blank and shadow images), angle frames over virtual CAN
read back by a tap. The simulator knows which moment each frame's image shows (`_Tagged`) and
the participant's true angle at any time.

Every row's angles are compared with the true angle at the frame's bridge time, and with the
clean run's angle for the same bridge frame (the clean run: trial 1 through the same wiring,
fast, no fault); "added" wrong Valid frames are the faulted run's minus the clean run's on the
same bridge frames.

Fast rows (stream time base, as fast as the loop goes, no watchdog): each of the bridge's
faults (`sim_devices.usb_probe.FAULTS`, every `fault_every`-th frame while on) and each
`ImageFaults` mode, switched on for `WINDOW_S` from `ONSET_S`; and the exoskeleton's heartbeat
stopping for `EXO_SILENT_S` on a quiet bus. A frame's age there is its bridge time minus the
time its image shows (the fast bridge's only clock). They are deterministic but for the
driver's read deadline, which is on the wall clock: on a loaded machine a read that resyncs
after a corrupt frame can time out (seen once in two runs: one frame fewer in the corrupt row,
the same detection, recovery, wrong and stale counts).

Real-time rows (wall time base, the bridge paced at 63 Hz, the loop's default watchdog, as
`sonojoint run --realtime` runs):

- cpu_load: `HOGS` CPU hog processes (each ends by itself after `HOG_S`) start at `HOG_START_S`;
  each frame's true age is the host time of its angle frame's send (the frame's host time plus
  the loop's own latency) minus the host time the bridge imaged it (the bridge's epoch plus its
  time);
- busy_bus: foreign frames at 1 kHz from a thread on another bus of the same channel, all run
  long, and the exoskeleton's heartbeat stopping for `EXO_SILENT_S` in the middle.

In the two exoskeleton rows, wrong is a Valid frame sent when the exoskeleton had been silent
for longer than its heartbeat timeout and one frame period (the loop's promise,
docs/state_machine.md); silence is counted from the last heartbeat the tap saw.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from firmware_py.estimation.estimator import Calibrator, Estimator, EstimatorConfig
from firmware_py.estimation.tracking import TrackerConfig
from firmware_py.runtime.loop import Iteration, LoopConfig, RuntimeLoop
from hal.can_link import CanConfig, CanLink
from hal.telemed import TelemedProbe
from hal.types import GreyImage
from sim_devices.participant import ParticipantConfig
from sim_devices.usb_probe import FAULTS as BRIDGE_FAULTS
from sim_devices.usb_probe import SimProbeBackend, SimProbeConfig
from sonojoint.runtime_sim import ExoHarness, ImageFaults, SimBridge, probe_on, sim_session
from sonojoint.simulation import simulated_session

from .faults_count import THRESHOLD_DEG, Sent, count
from .faults_wire import AngleTap

SIZE_PX = 256  # `sonojoint demo`'s quick size
POINTS = 400  # and its points
CYCLES = 2  # 8 s trials: calibrate on trial 0, run on trial 1
RATE_HZ = 63.0
SEED = 0
IMAGE_FAULTS = ("frozen", "blank", "shadow")
ONSET_S = 1.5
WINDOW_S = 1.0
RUN_S = 4.5
EXO_SILENT_ONSET_S = 1.5
EXO_SILENT_S = 3.0
HOGS = 3
HOG_START_S = 2.0
HOG_S = 3.0
REALTIME_RUN_S = 7.0
FOREIGN_HZ = 1000.0
FOREIGN_ID = 0x2A5  # none of ours nor the exoskeleton's (a TPDO2 of node 0x25)

_channels = itertools.count()


def sim_model(size_px: int = SIZE_PX, points: int = POINTS) -> Estimator:
    """Calibrated on trial 0 of the simulated session, as the runtime tests' model is."""
    (trial,) = simulated_session(1, seed=SEED, n_cycles=CYCLES, size_px=size_px)
    tracker = dataclasses.replace(TrackerConfig(), max_corners=points)
    calibrator = Calibrator(EstimatorConfig(tracker=tracker))
    for frame, t, angle in zip(trial.frames(), trial.t_s, trial.angle_deg, strict=True):
        calibrator.add(frame, float(t), float(angle))
    return calibrator.fit(RATE_HZ)


class _Imaged:
    """The phantom's `frame_at`, noting the true time of the last image it rendered."""

    def __init__(self, frame_at: Callable[[float], GreyImage]) -> None:
        self.frame_at = frame_at
        self.last_s = math.nan

    def __call__(self, t_s: float) -> GreyImage:
        self.last_s = t_s
        return self.frame_at(t_s)


class _Tagged:
    """Between `ImageFaults` and the bridge: which true moment each bridge frame's image shows
    (a frozen image: the last one rendered before it, whatever the bridge time)."""

    def __init__(self, images: ImageFaults, imaged: _Imaged) -> None:
        self.images, self.imaged = images, imaged
        self.shows: dict[int, float] = {}  # bridge time in whole us (as in its headers) -> s

    def __call__(self, t_s: float) -> GreyImage:
        image = self.images(t_s)
        self.shows[round(t_s * 1e6)] = self.imaged.last_s
        return image


@dataclass
class Window:
    """The iterations a fault was on for: switched after iteration i, it holds from i + 1."""

    start: int | None = None
    end: int | None = None

    def switch(self, index: int, on: bool) -> None:
        if on and self.start is None:
            self.start = index + 1
        elif not on and self.start is not None and self.end is None:
            self.end = index + 1

    def __contains__(self, index: int) -> bool:
        end = math.inf if self.end is None else self.end
        return self.start is not None and self.start <= index < end


@dataclass
class Rig:
    """One run's simulated devices, and what its fault switch needs."""

    bridge: SimBridge
    tag: _Tagged
    backend: SimProbeBackend
    window: Window = field(default_factory=Window)
    harness: ExoHarness | None = None


def _rig(size_px: int, realtime: bool) -> Rig:
    participant = ParticipantConfig(seed=SEED, n_cycles=CYCLES)
    session = sim_session((size_px, size_px), participant, trial=1, prepare=realtime)
    imaged = _Imaged(session.frame_at)
    images = ImageFaults(imaged)
    tag = _Tagged(images, imaged)
    config = SimProbeConfig(frame_rate_hz=session.frame_rate_hz, realtime=realtime)
    backend = session.probe_backend(config, image_at=tag)
    return Rig(SimBridge(session, backend, images), tag, backend)


@dataclass(frozen=True, slots=True)
class SimStep:
    index: int
    t_s: float  # on the loop's time base
    device_s: float  # the frame's bridge time (nan: no frame)
    shows_s: float  # the true time its image shows
    send_ns: int | None  # host time just after its angle frame was sent (the loop's latency)
    valid: bool
    angle_deg: float
    exo_silent_s: float  # since the exoskeleton's last heartbeat, when the angle frame left


class SimRecorder:
    """The `on_iteration` hook: the tap's angle frame per iteration, the exo's heartbeats, then
    the row's fault switch."""

    def __init__(self, tap: AngleTap, rig: Rig, action: Callable[[Rig, Iteration], None]) -> None:
        self.tap, self.rig, self.action = tap, rig, action
        self.steps: list[SimStep] = []
        self.last_exo_s = 0.0  # silence is counted from the loop's start at the latest

    def __call__(self, it: Iteration) -> None:
        angle, valid, silent = math.nan, False, math.nan
        for msg in self.tap.drain():  # in the order sent: the angle frame, then the hook's
            if msg.arbitration_id == self.tap.exo_heartbeat_id:
                self.last_exo_s = it.t_s
            for report in self.tap.angles([msg]):
                angle, valid = report.angle_deg, report.flags.valid
                silent = it.t_s - self.last_exo_s
        device = shows = math.nan
        send_ns = None
        if it.frame is not None:
            device = it.frame.device_time_s
            shows = self.rig.tag.shows.get(round(device * 1e6), math.nan)
            if it.latency_ms is not None:
                send_ns = it.frame.host_time_ns + round(it.latency_ms * 1e6)
        self.steps.append(SimStep(it.index, it.t_s, device, shows, send_ns, valid, angle, silent))
        self.action(self.rig, it)


@dataclass
class SimRun:
    rig: Rig
    probe: TelemedProbe
    steps: list[SimStep]
    loop: RuntimeLoop
    wall_s: float


def _run(
    estimator: Estimator,
    size_px: int,
    action: Callable[[Rig, Iteration], None],
    *,
    realtime: bool = False,
    seconds: float = RUN_S,
    exo: bool = False,
    busy: bool = False,
) -> SimRun:
    """Trial 1 on a fresh rig; `action(rig, it)` after every iteration switches the fault."""
    rig = _rig(size_px, realtime)
    sim = probe_on(rig.bridge)
    can_config = CanConfig(channel=f"bench-faults-sim-{os.getpid()}-{next(_channels)}")
    loop_config = LoopConfig(
        period_s=1 / RATE_HZ,
        time_base="wall" if realtime else "stream",
        max_seconds=seconds,
        exo_heartbeat=exo,
        # As `sonojoint run` runs: the default watchdog in real time; none when replaying
        # faster than real time, where the wall clock says nothing about the stream.
        watchdog_periods=LoopConfig().watchdog_periods if realtime else None,
    )
    tap = AngleTap(can_config)
    recorder = SimRecorder(tap, rig, action)
    hook: Callable[[Iteration], None] = recorder
    if exo:
        rig.harness = ExoHarness(can_config.channel, 1, 16, rig.bridge.truth, 1 / RATE_HZ)
        rig.harness.after = recorder
        hook = rig.harness
    foreign = _Foreign(can_config.channel) if busy else None
    link = CanLink(can_config)
    t0 = time.perf_counter()
    try:
        link.open()
        loop = RuntimeLoop(sim.probe, copy.deepcopy(estimator), link, loop_config, hook)
        if foreign is not None:
            foreign.start()
        with sim.probe:
            sim.probe.start()
            loop.run()
    finally:
        if foreign is not None:
            foreign.stop()
        link.close()
        tap.close()
        if rig.harness is not None:
            rig.harness.close()
    return SimRun(rig, sim.probe, recorder.steps, loop, time.perf_counter() - t0)


class _Foreign:
    """Another node's frames at `FOREIGN_HZ` on the channel, from a thread, on a deadline
    schedule (a late send is not made up by a burst)."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._send, name="foreign-can", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _send(self) -> None:
        period = 1 / FOREIGN_HZ
        due = time.monotonic()
        msg = can.Message(arbitration_id=FOREIGN_ID, data=bytes(8), is_extended_id=False)
        while not self._stop.is_set():
            self.bus.send(msg)
            self.sent += 1
            due = max(due + period, time.monotonic())
            self._stop.wait(max(0.0, due - time.monotonic()))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.bus.shutdown()


def _k(device_s: float) -> int:
    return round(device_s * RATE_HZ)


@dataclass(frozen=True)
class Clean:
    """The clean run's angle and whether it was a wrong Valid one, per bridge frame."""

    angle: dict[int, float]
    wrong: dict[int, bool]


def _resolve(run: SimRun, clean: Clean | None, realtime: bool) -> list[Sent]:
    out = []
    for s in run.steps:
        frame = math.isfinite(s.device_s)
        truth = clean_deg = age = math.nan
        if frame:
            truth = float(run.rig.bridge.session.true_angle_deg(s.device_s))
            if clean is not None:
                clean_deg = clean.angle.get(_k(s.device_s), math.nan)
            if realtime:
                if s.send_ns is not None:
                    age = s.send_ns * 1e-9 - (run.rig.bridge.session.epoch_s + s.shows_s)
            else:
                age = s.device_s - s.shows_s
        out.append(
            Sent(frame, s.index in run.rig.window, s.valid, s.angle_deg, clean_deg, truth, age)
        )
    return out


def _row(
    name: str,
    what: str,
    run: SimRun,
    clean: Clean | None,
    bound_s: float,
    realtime: bool = False,
) -> dict[str, Any]:
    sent = _resolve(run, clean, realtime)
    row: dict[str, Any] = {"source": "simulator", "fault": name, "what": what}
    row.update(count(sent, bound_s))
    ks = {_k(s.device_s) for s in run.steps if math.isfinite(s.device_s)}
    own = sum(clean.wrong.get(k, False) for k in ks) if clean is not None else 0
    row["wrong_vs_truth_clean"] = own
    row["wrong_vs_truth_added"] = row["wrong_vs_truth"] - own
    row["wrong"] = row["wrong_vs_truth_added"]
    stats = run.loop.stats
    row.update(
        realtime=realtime,
        wall_s=round(run.wall_s, 2),
        timeouts=stats.timeouts,
        disconnects=stats.disconnects,
        overruns=stats.overruns,
        watchdog_expiries=stats.watchdog_expiries,
        driver={k: v for k, v in run.probe.health.as_dict().items() if v},
        bridge_overwritten=run.rig.backend.overwritten,
        bridge_injected={k: v for k, v in run.rig.backend.injected.items() if v},
    )
    return row


def _exo_wrong(run: SimRun, timeout_s: float) -> int:
    limit = timeout_s + 1 / RATE_HZ
    return sum(s.valid and s.exo_silent_s > limit + 1e-9 for s in run.steps)


def run_sim(
    bound_s: float,
    quick: bool = False,
    size_px: int = SIZE_PX,
    points: int = POINTS,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Every simulator row (see the module's docstring). `quick`: the real-time rows shorter."""
    say = progress or (lambda text: None)
    t0 = time.perf_counter()
    estimator = sim_model(size_px, points)
    say(f"simulator: model calibrated, {int(estimator.kept.sum())} points "
        f"({time.perf_counter() - t0:.1f} s)")  # fmt: skip

    def nothing(rig: Rig, it: Iteration) -> None:
        return None

    # The whole trial clean: the reference of every row, the real-time ones included.
    duration_s = CYCLES * ParticipantConfig().period_s
    base = _run(estimator, size_px, nothing, seconds=duration_s)
    sent = _resolve(base, None, False)
    clean = Clean(
        {_k(s.device_s): s.angle_deg for s in base.steps if math.isfinite(s.device_s)},
        {
            _k(st.device_s): se.valid and abs(se.angle_deg - se.truth_deg) > THRESHOLD_DEG
            for st, se in zip(base.steps, sent, strict=True)
            if se.frame
        },
    )
    clean_row = count(sent, bound_s)
    errors = [s.angle_deg - s.truth_deg for s in sent if s.frame]
    clean_row.update(
        valid_share=clean_row["valid"] / max(1, clean_row["frames"]),
        rmse_deg=float(np.sqrt(np.mean(np.square(errors)))),
        wall_s=round(base.wall_s, 2),
    )
    say(f"simulator: clean trial, {clean_row['frames']} frames, "
        f"Valid {100 * clean_row['valid_share']:.1f} %")  # fmt: skip

    rows = []
    onset = round(ONSET_S * RATE_HZ)
    length = round(WINDOW_S * RATE_HZ)
    for fault in (*sorted(BRIDGE_FAULTS), *IMAGE_FAULTS):

        def switch(rig: Rig, it: Iteration, fault: str = fault) -> None:
            on = onset <= it.index + 1 < onset + length
            rig.window.switch(it.index, on)
            if fault in IMAGE_FAULTS:
                rig.bridge.images.mode = fault if on else None
            else:
                faults = frozenset({fault}) if on else frozenset()
                rig.backend.config = dataclasses.replace(rig.backend.config, faults=faults)

        kind = "image" if fault in IMAGE_FAULTS else "bridge"
        what = f"{kind} fault {WINDOW_S:g} s from {ONSET_S:g} s"
        rows.append(_row(fault, what, _run(estimator, size_px, switch), clean, bound_s))
        say(progress_line(rows[-1]))

    timeout_s = CanConfig().exo_heartbeat_timeout_s
    exo_on = round(EXO_SILENT_ONSET_S * RATE_HZ)
    exo_length = round(EXO_SILENT_S * RATE_HZ)

    def silence(rig: Rig, it: Iteration) -> None:
        on = exo_on <= it.index + 1 < exo_on + exo_length
        rig.window.switch(it.index, on)
        assert rig.harness is not None
        rig.harness.node.silent = on

    run = _run(estimator, size_px, silence, exo=True, seconds=EXO_SILENT_ONSET_S + 6.0)
    what = f"exo heartbeat off {EXO_SILENT_S:g} s from {EXO_SILENT_ONSET_S:g} s, quiet bus"
    rows.append(_exo_row(_row("exo_silent", what, run, clean, bound_s), run, timeout_s))
    say(progress_line(rows[-1]))

    rows.append(_cpu_load_row(estimator, size_px, clean, bound_s, quick))
    say(progress_line(rows[-1]))
    rows.append(_busy_bus_row(estimator, size_px, clean, bound_s, timeout_s, quick))
    say(progress_line(rows[-1]))
    return {
        "size_px": size_px,
        "points_kept": int(estimator.kept.sum()),
        "clean": clean_row,
        "rows": rows,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def _exo_row(row: dict[str, Any], run: SimRun, timeout_s: float) -> dict[str, Any]:
    row["wrong_exo_silent"] = _exo_wrong(run, timeout_s)
    row["wrong"] = row["wrong_exo_silent"]
    assert run.rig.harness is not None
    row["exo_heartbeats_seen_by_link"] = run.loop.link.stats.exo_heartbeats
    row["exo_accepted_not_valid"] = run.rig.harness.accepted_bad
    return row


HOG = "import time\nend = time.monotonic() + {s}\nwhile time.monotonic() < end:\n    pass\n"


def _cpu_load_row(
    estimator: Estimator, size_px: int, clean: Clean, bound_s: float, quick: bool
) -> dict[str, Any]:
    hog_s = HOG_S * (2 / 3 if quick else 1)
    hogs: list[subprocess.Popen[bytes]] = []
    until = [math.inf]

    def load(rig: Rig, it: Iteration) -> None:
        if not hogs and it.t_s >= HOG_START_S:
            code = HOG.format(s=hog_s)
            hogs.extend(subprocess.Popen([sys.executable, "-c", code]) for _ in range(HOGS))
            until[0] = time.monotonic() + hog_s
            rig.window.switch(it.index, True)
        elif hogs and time.monotonic() >= until[0]:
            rig.window.switch(it.index, False)

    seconds = REALTIME_RUN_S * (2 / 3 if quick else 1)
    try:
        run = _run(estimator, size_px, load, realtime=True, seconds=seconds)
    finally:
        for hog in hogs:
            hog.wait(timeout=hog_s + 30)  # they end by themselves
    what = f"{HOGS} CPU hog processes {hog_s:.3g} s from {HOG_START_S:g} s, real time"
    row = _row("cpu_load", what, run, clean, bound_s, realtime=True)
    ages = [s.age_s for s in _resolve(run, None, True) if s.valid and math.isfinite(s.age_s)]
    row["valid_age_ms"] = {
        "p50": 1e3 * float(np.median(ages)) if ages else math.nan,
        "p99": 1e3 * float(np.percentile(ages, 99)) if ages else math.nan,
        "max": 1e3 * max(ages, default=math.nan),
    }
    row["wrong"] = row["wrong_vs_truth_added"]
    return row


def _busy_bus_row(
    estimator: Estimator,
    size_px: int,
    clean: Clean,
    bound_s: float,
    timeout_s: float,
    quick: bool,
) -> dict[str, Any]:
    onset_s = 2.0
    silent_s = EXO_SILENT_S

    def silence(rig: Rig, it: Iteration) -> None:
        on = onset_s <= it.t_s < onset_s + silent_s
        rig.window.switch(it.index, on)
        assert rig.harness is not None
        rig.harness.node.silent = on

    seconds = onset_s + silent_s + (1.5 if quick else 3.0)
    run = _run(estimator, size_px, silence, realtime=True, seconds=seconds, exo=True, busy=True)
    what = (
        f"{FOREIGN_HZ:g} foreign frames/s all along, exo heartbeat off {silent_s:g} s from "
        f"{onset_s:g} s, real time"
    )
    row = _row("busy_bus", what, run, clean, bound_s, realtime=True)
    return _exo_row(row, run, timeout_s)


def progress_line(row: dict[str, Any]) -> str:
    def shown(v: object) -> str:
        return "never" if v is None else str(v)

    return (
        f"{row['source']} {row['fault']}: detect {shown(row['detect_iterations'])}, recover "
        f"{shown(row['recover_iterations'])}, wrong Valid {row['wrong']}, stale Valid "
        f"{row['stale_valid']}"
    )
