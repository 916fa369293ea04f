"""The trust rule through the real drivers: no wrong or stale angle leaves flagged Valid.

Each image fault runs the same simulated trial twice, clean and with the fault switched on
between two iterations (the simulated bridge's `ImageFaults`, between the phantom and the
pyusb backend); the fast simulator is deterministic on the stream time base, so iteration k of
both runs shows the same moment. A Valid frame of the faulted run more than 5 deg from the
clean run's angle at the same iteration is a wrong Valid frame: there must be none, before,
during or after the fault, and the node must come back to RUNNING after it, through a verified
re-acquisition. The age test runs the bridge in real time and slows the loop down for a while
(a hook that sleeps: what CPU hogs beside the process did in the audit), and measures each
Valid frame's true age against the bridge's own imaging time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
import pytest

from firmware_py.runtime.loop import Iteration
from firmware_py.runtime.plausibility import PlausibilityConfig
from firmware_py.runtime.registration import RegistrationConfig
from hal.can_wire import ErrorCode, State
from hal.types import Frame, GreyImage

from .test_hil import Rig, assert_safe, first_index
from .test_hil import rig_factory as rig_factory  # the fixture, shared

WRONG_DEG = 5.0
ONSET, END = 60, 123  # one second of fault at 63 Hz


def sent_angles(its: list[Iteration]) -> dict[int, float]:
    return {it.index: it.report.angle_deg for it in its if it.report is not None}


_clean: dict[str, dict[int, float]] = {}


def wrong_valid(its: list[Iteration], clean: dict[int, float]) -> list[tuple[int, float, float]]:
    """(iteration, angle sent, clean angle) of each Valid frame more than 5 deg off."""
    return [
        (it.index, it.report.angle_deg, clean[it.index])
        for it in its
        if it.valid
        and it.report is not None
        and abs(it.report.angle_deg - clean[it.index]) > WRONG_DEG
    ]


def clean_run(rig_factory: Callable[..., Rig], seconds: float) -> dict[int, float]:
    key = f"{seconds}"
    if key not in _clean:
        rig = rig_factory(max_seconds=seconds)
        its = rig.run()
        assert all(it.valid for it in its if it.frame is not None)
        _clean[key] = sent_angles(its)
    return _clean[key]


@pytest.mark.parametrize(
    ("mode", "codes"),
    [
        ("frozen", {ErrorCode.IMAGE_BLANK_OR_FROZEN}),
        ("blank", {ErrorCode.IMAGE_BLANK_OR_FROZEN}),
        ("shadow", {ErrorCode.IMAGE_UNEXPECTED, ErrorCode.LOW_QUALITY, ErrorCode.TOO_FEW_POINTS}),
        ("mirrored", {ErrorCode.IMAGE_UNEXPECTED}),
        ("replay", {ErrorCode.IMAGE_UNEXPECTED, ErrorCode.ANGLE_IMPLAUSIBLE}),
    ],
)
def test_image_fault_sends_no_wrong_valid_angle(
    rig_factory: Callable[..., Rig], mode: str, codes: set[ErrorCode]
) -> None:
    clean = clean_run(rig_factory, 4.0)
    rig = rig_factory(max_seconds=4.0)

    def on() -> None:
        rig.sim.images.mode = mode

    def off() -> None:
        rig.sim.images.mode = None

    its = rig.run({ONSET: on, END: off})
    assert wrong_valid(its, clean) == []
    # Detected on the fault's first frame (the bridge renders one frame ahead; a freeze shows
    # on the second identical frame), with the fault's own code.
    k = first_index(its, lambda it: not it.valid, ONSET + 1)
    assert k - ONSET <= 3
    entered = next(it.transition for it in its[k:] if it.transition is not None)
    assert entered.target is State.DEGRADED and entered.fault_code in codes
    # Back to RUNNING after the fault, only through a verified re-acquisition.
    r = first_index(its, lambda it: it.state is State.RUNNING, END)
    assert any(it.reverified for it in its[END:r])
    # Within a second of the image being right again; a replay's end is a jump in the stream,
    # after which Valid is held off for `jump_hold_s` first (loop.py `_implausible`).
    hold_frames = round(rig.loop.config.plausibility.jump_hold_s * 63) if mode == "replay" else 0
    assert r - END < 63 + hold_frames
    assert sum(it.valid for it in its[r:]) >= 0.9 * len(its[r:])
    assert_safe(rig)


def test_late_frames_are_never_valid_and_the_loop_catches_up(
    rig_factory: Callable[..., Rig],
) -> None:
    """Real time: iterations 60..119 each sleep two frame periods (a starved process), so a
    backlog builds up in the bridge. No Valid frame may be older than the bound by the
    bridge's own clock; the loop goes DEGRADED (IMAGE_TOO_OLD), skips what it cannot use,
    and comes back once it keeps up."""
    rig = rig_factory(realtime=True, max_seconds=6.0)
    backend = rig.sim.backend
    true_ages: list[tuple[bool, float]] = []  # (valid, true age at the send) per angle frame
    slow = range(60, 120)
    hook = rig.exo.__call__

    shortest_delay = [float("inf")]  # imaging to the driver's receipt, the least so far

    def timed(it: Iteration) -> None:
        if it.frame is not None and it.angle_sent:
            imaged_s = backend.imaged_at_s(it.frame.device_time_s)
            delay = it.frame.host_time_ns * 1e-9 - imaged_s
            shortest_delay[0] = min(shortest_delay[0], delay)
            # What no time stamp can reveal: the shortest delivery delay seen, by which the
            # host's clock map is late (health.ImageClock). On a loaded machine it is several
            # milliseconds; the rest of the age the loop must see, and bound.
            # `latency_ms`: from the receipt to just after the angle frame's send.
            assert it.latency_ms is not None
            sent_s = it.frame.host_time_ns * 1e-9 + it.latency_ms * 1e-3
            true_ages.append((it.valid, sent_s - imaged_s - shortest_delay[0]))
        hook(it)
        if it.index in slow:
            time.sleep(2 * rig.loop.config.period_s)

    rig.loop.on_iteration = timed
    its = rig.run()
    bound = rig.loop.config.max_age_s
    valid_ages = [age for valid, age in true_ages if valid]
    # The send's own duration is in the true age, not in the loop's (taken just before it).
    assert valid_ages and max(valid_ages) <= bound + 0.002
    assert rig.loop.stats.late_skipped > 0
    entered = [it.transition for it in its if it.transition is not None]
    assert any(t.fault_code is ErrorCode.IMAGE_TOO_OLD for t in entered)
    # Caught up: RUNNING and Valid again within a second of the slow spell's end.
    back = [it for it in its if it.index > slow.stop and it.state is State.RUNNING and it.valid]
    assert back and back[0].index < slow.stop + 63
    assert rig.loop.age.max_ms > bound * 1e3  # the backlog is in the report
    assert_safe(rig)


def test_geometry_change_is_a_fault_with_its_own_code(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory(max_seconds=2.0)
    images = rig.sim.images
    original = images.image_at

    def larger(t_s: float) -> GreyImage:
        image = original(t_s)
        return np.pad(image, ((0, 16), (0, 0)))

    def change() -> None:
        images.image_at = larger

    its = rig.run({40: change})
    k = first_index(its, lambda it: it.state is State.FAULT, 40)
    assert k - 40 <= 3
    transition = its[k].transition
    assert transition is not None and transition.fault_code is ErrorCode.GEOMETRY_CHANGED
    assert not any(it.valid for it in its[k:])
    assert rig.loop.state is State.STOPPED and rig.loop.stats.geometry_changes > 0
    assert (int(ErrorCode.GEOMETRY_CHANGED), int(State.FAULT)) in [
        (f.code, f.state) for f in rig.exo.node.faults
    ]
    assert_safe(rig)


@pytest.mark.parametrize("mode", ["mirrored", "replay"])
def test_without_the_gates_and_the_verification_the_same_faults_send_wrong_valid_angles(
    rig_factory: Callable[..., Rig], mode: str
) -> None:
    """The test above can fail: with the per-frame gates off and the recovery check accepting
    anything, a mirrored image and a replay send wrong Valid angles, as the audit found. (A
    freeze does not here: the re-acquisition after it, which the loop did not do before the
    trust rule, finds the points again even unchecked.)"""
    clean = clean_run(rig_factory, 4.0)
    gates_off = PlausibilityConfig(
        min_quality=-1.0, max_rate_deg_s=math.inf, max_jump_deg=math.inf, min_look=-2.0,
        replay_ratio=0.0,
    )  # fmt: skip
    accept_all = RegistrationConfig(min_healthy_share=0.0, max_fb_error_px=math.inf)
    rig = rig_factory(max_seconds=4.0, plausibility=gates_off, registration=accept_all)

    def on() -> None:
        rig.sim.images.mode = mode

    def off() -> None:
        rig.sim.images.mode = None

    its = rig.run({ONSET: on, END: off})
    assert len(wrong_valid(its, clean)) > 5


def test_a_poor_first_frame_is_not_a_refusal_while_a_later_one_registers(
    rig_factory: Callable[..., Rig],
) -> None:
    """The probe still lifted for the first 10 frames: start-up tries the next frames (at most
    `startup_attempts`) and starts on the first that registers; nothing goes out Valid before."""
    rig = rig_factory(max_seconds=2.0)
    rig.sim.images.mode = "blank"
    frames_seen = [0]
    read = rig.sim.probe.read

    def read_and_lift(timeout_s: float) -> Frame:
        frames_seen[0] += 1
        if frames_seen[0] == 10:
            rig.sim.images.mode = None  # the bridge renders one frame ahead
        return read(timeout_s)

    rig.sim.probe.read = read_and_lift  # type: ignore[method-assign]
    its = rig.run()
    assert 8 <= rig.loop.stats.startup_retries <= 12
    assert rig.loop.stats.registration is not None and rig.loop.stats.registration.passed
    assert its[0].state is State.RUNNING and its[0].valid
    assert sum(it.valid for it in its) >= 0.95 * len(its)
    assert_safe(rig)
