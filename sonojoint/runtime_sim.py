"""Wiring of the runtime to the simulated devices: the probe, the exoskeleton, the truth.

Used by `sonojoint run --source sim` (and `--source usb` with the simulated bridge) and by the
HIL tests, so both run the same wiring: the real pyusb driver (`hal.telemed.TelemedProbe`)
against the simulated bridge backend, whose images come from the simulated participant through
the phantom, wired by `sim_devices.session.SimulatedSession` (the one wiring of participant and
phantom into the devices; the HAL commands use it too); the simulated exoskeleton on the same
python-can `virtual` channel, in-process, polled after each loop iteration at the loop's time,
so that each angle frame it accepts pairs with the frame that produced it and that frame's true
angle.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from firmware_py.runtime.loop import Iteration
from hal import usb_wire
from hal.can_wire import State
from hal.telemed import TelemedConfig, TelemedProbe
from hal.types import Frame, GreyImage
from sim_devices.exoskeleton import ExoConfig, ExoskeletonNode
from sim_devices.participant import ParticipantConfig
from sim_devices.session import SimulatedSession
from sim_devices.usb_probe import SimProbeBackend, SimProbeConfig

from .simulation import phantom_config

Truth = Callable[[Frame], float]


class ImageFaults:
    """Between the phantom and the simulated bridge: frames can be made wrong in several ways.

    `mode` None passes the phantom through; "blank" sends a black image with a little noise
    (probe lifted: no echo); "frozen" repeats the last image byte for byte (a hung bridge);
    "shadow" keeps the top `SHADOW_KEEP` of the rows and blanks the rest (gel gone from under
    most of the probe face): the image is not blank, but most tracked points lose their texture;
    "mirrored" flips the image left-right (a probe turned round, a wrong scan direction);
    "replay" sends again, byte for byte, the image it sent `REPLAY_LATE_S` earlier (a bridge
    replaying its buffer with fresh time stamps): real tissue, the wrong moment. For that it
    keeps references to the images of the last `REPLAY_LATE_S` (about 25 MB at 512x512).
    """

    SHADOW_KEEP = 0.2
    REPLAY_LATE_S = 1.5
    MODES = ("blank", "frozen", "shadow", "mirrored", "replay")

    def __init__(self, image_at: Callable[[float], GreyImage]) -> None:
        self.image_at = image_at
        self.mode: str | None = None
        self._last: GreyImage | None = None
        self._rng = np.random.default_rng(0)
        self._sent: deque[tuple[float, GreyImage]] = deque()  # the last REPLAY_LATE_S of images

    def __call__(self, t_s: float) -> GreyImage:
        if self.mode == "frozen" and self._last is not None:
            return self._last
        if self.mode not in (None, *self.MODES):
            raise ValueError(f"unknown image fault {self.mode!r} (known: {', '.join(self.MODES)})")
        image = self.image_at(t_s)
        # The bridge keeps imaging while it replays: its buffer runs on.
        self._sent.append((t_s, image))
        while len(self._sent) > 1 and self._sent[1][0] <= t_s - self.REPLAY_LATE_S:
            self._sent.popleft()
        if self.mode == "replay":
            return self._sent[0][1]
        if self.mode == "mirrored":
            image = np.ascontiguousarray(image[:, ::-1])
        elif self.mode == "blank":
            image = self._no_echo(image.shape)
        elif self.mode == "shadow":
            image = image.copy()
            below = round(self.SHADOW_KEEP * image.shape[0])
            image[below:] = self._no_echo(image[below:].shape)
        self._last = image
        return image

    def _no_echo(self, shape: tuple[int, ...]) -> GreyImage:
        """Black with a little noise: what the probe shows where nothing reflects."""
        return self._rng.integers(0, 3, shape, dtype=np.uint8)


@dataclass
class SimBridge:
    """The simulated bridge (a pyusb backend) imaging one trial, with its fault switch."""

    session: SimulatedSession
    backend: SimProbeBackend
    images: ImageFaults

    def truth(self, frame: Frame) -> float:
        """The participant's true angle when `frame` was imaged (its bridge time)."""
        return float(self.session.true_angle_deg(frame.device_time_s))


@dataclass
class SimProbe(SimBridge):
    """The simulated bridge behind the real driver, found at the simulator's VID/PID."""

    probe: TelemedProbe


def sim_session(
    size_px: tuple[int, int],
    participant: ParticipantConfig | None = None,
    trial: int = 1,
    prepare: bool = False,
    mm_per_px: float | None = None,
) -> SimulatedSession:
    """Trial `trial` of the participant (default: the paper's, seed 0) on the phantom of
    `sonojoint.simulation.simulated_session` (same seed, same field of view), so that a model
    calibrated on that session's trial 0 registers on it; trial k starts at session time
    k x the trial's duration, so probe slip carries on from the calibration.

    `mm_per_px` images the phantom at another scale instead: a model trained on a guided
    simulated recording (`sonojoint record --sim`, `sonojoint calibrate --sim`) records the
    scale it was imaged at, and registers only on the phantom at that scale."""
    participant = participant or ParticipantConfig()
    return SimulatedSession(
        participant.seed,
        participant=participant,
        phantom=phantom_config(participant.seed, size_px, mm_per_px),
        prepare=prepare,
        trial=trial,
    )


def sim_bridge(session: SimulatedSession, realtime: bool = False) -> SimBridge:
    """The session's bridge with an `ImageFaults` switch between the phantom and the bridge.

    Fast (`realtime` False) it hands out the next frame at once; its host times stay on the
    wall clock, because the runtime loop keeps its own stream time."""
    images = ImageFaults(session.frame_at)
    config = SimProbeConfig(frame_rate_hz=session.frame_rate_hz, realtime=realtime)
    return SimBridge(session, session.probe_backend(config, image_at=images), images)


def sim_probe(
    size_px: tuple[int, int],
    seed: int = 0,
    trial: int = 1,
    n_cycles: int = 18,
    realtime: bool = False,
    mm_per_px: float | None = None,
) -> SimProbe:
    """The real driver on the simulated bridge imaging trial `trial` of participant `seed`."""
    participant = ParticipantConfig(seed=seed, n_cycles=n_cycles)
    # Real time: every texture built first, so that no paced frame waits for one.
    session = sim_session(size_px, participant, trial, prepare=realtime, mm_per_px=mm_per_px)
    return probe_on(sim_bridge(session, realtime))


def probe_on(bridge: SimBridge) -> SimProbe:
    """`TelemedProbe` found through pyusb at the simulator's IDs, on `bridge`'s backend."""
    config = TelemedConfig(usb_wire.SIM_VID, usb_wire.SIM_PID, first_frame_timeout_s=2.0)
    probe = TelemedProbe(config, bridge.backend)
    return SimProbe(bridge.session, bridge.backend, bridge.images, probe)


class ExoHarness:
    """The simulated exoskeleton as an `on_iteration` hook, with what it accepted against truth.

    `accepted_bad` counts accepted angles that came from an iteration that was not RUNNING with
    a good frame: the figure the safety claim is about, which must stay 0.
    """

    def __init__(
        self,
        channel: str,
        node_id: int,
        exo_node_id: int,
        truth: Truth | None,
        period_s: float,
    ) -> None:
        bus = can.Bus(interface="virtual", channel=channel)
        config = ExoConfig(node_id=node_id, exo_node_id=exo_node_id, cycle_s=period_s)
        self.node = ExoskeletonNode(bus, config)
        self.truth = truth
        self.errors_deg: list[float] = []
        self.accepted_bad = 0
        self.iterations: list[Iteration] = []  # kept only if `keep` (tests)
        self.keep = False
        self.after: Callable[[Iteration], None] | None = None  # a test's fault injector

    def __call__(self, it: Iteration) -> None:
        before = len(self.node.accepted)
        self.node.poll(t_s=it.t_s)
        new = len(self.node.accepted) - before
        if new:
            good = (
                it.state is State.RUNNING and it.frame is not None and it.health.condition() is None
            )
            if not good or not it.valid:
                self.accepted_bad += new
            if self.truth is not None and it.frame is not None:
                truth = self.truth(it.frame)
                for accepted in self.node.accepted[before:]:
                    self.errors_deg.append(accepted.angle_deg - truth)
        if self.keep:
            self.iterations.append(it)
        if self.after is not None:
            self.after(it)

    @property
    def rmse_deg(self) -> float:
        if not self.errors_deg:
            return math.nan
        return float(np.sqrt(np.mean(np.square(self.errors_deg))))

    def summary(self) -> dict[str, Any]:
        s = self.node.stats
        return {
            "accepted": s.accepted,
            "rejected": s.rejected,
            "e2e_failures": s.crc_errors + s.bad_counters + s.repeats + s.counter_jumps,
            "not_valid": s.not_valid,
            "lost_frames": s.lost_frames,
            "safe_entries": s.safe_entries,
            "fault_frames": s.fault_frames,
            "heartbeats": s.heartbeats,
            "accepted_not_valid": self.accepted_bad,
            "rmse_deg": self.rmse_deg,
            "n_compared": len(self.errors_deg),
            "stats": s.as_dict(),
        }

    def close(self) -> None:
        self.node.close()
