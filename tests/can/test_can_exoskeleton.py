"""The simulated exoskeleton through the real link: E2E rejections, safe state, recovery."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import can
import e2e
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal import can_wire as wire
from hal.can_link import CanConfig, CanLink
from sim_devices.can_faults import FaultyBus
from sim_devices.exoskeleton import ExoConfig, ExoskeletonNode, Rejection

from .helpers import Clock, channel, report, virtual

T = 1 / 63


@dataclass
class Rig:
    clock: Clock
    link: CanLink
    bus: FaultyBus
    exo: ExoskeletonNode
    raw: can.BusABC  # a third node on the bus, to put hand-made frames on it

    def step(self, angle: float = 10.0, valid: bool = True, send: bool = True) -> None:
        """One frame period: the firmware sends (or not), the exoskeleton reads and ticks."""
        self.clock.t_s += T
        if send:
            self.link.send_angle(report(angle=angle, valid=valid))
        self.exo.poll()

    def raw_frame(self, data: bytes | bytearray, frame_id: int = 0x181) -> Rejection | None:
        self.raw.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
        self.clock.t_s += T
        msg = self.exo.bus.recv(1.0)
        assert msg is not None
        return self.exo.handle(msg)


@pytest.fixture
def rig() -> Iterator[Rig]:
    ch = channel()
    clock = Clock()
    bus = FaultyBus(virtual(ch))
    link = CanLink(CanConfig(channel=ch), bus=bus, clock_ns=clock.ns)
    exo = ExoskeletonNode(virtual(ch), ExoConfig(resume_cycles=5), clock_s=clock.s)
    r = Rig(clock, link, bus, exo, virtual(ch))
    yield r
    for b in (bus, exo.bus, r.raw):
        b.shutdown()


def _frame(counter: int, data_id: int = 0x181, valid: bool = True, angle: float = 5.0) -> bytearray:
    msg = wire.database().get_message_by_name(wire.ANGLE)
    data = bytearray(msg.encode(wire.angle_signals(report(angle=angle, valid=valid), counter)))
    wire.e2e_protect(data, data_id, counter)
    return data


def test_clean_run_is_accepted_and_engages_after_resume_cycles(rig: Rig) -> None:
    truth = [0.37 * k - 20 for k in range(100)]
    for a in truth:
        rig.step(angle=a)
    acc = rig.exo.accepted
    assert len(acc) == 100 and rig.exo.stats.rejected == 0
    assert [a.engaged for a in acc[:5]] == [False] * 4 + [True]
    assert all(abs(a.angle_deg - t) <= 0.005 + 1e-9 for a, t in zip(acc, truth, strict=True))
    assert all(a.flags.valid for a in acc) and rig.exo.engaged


def test_corrupted_frame_is_rejected(rig: Rig) -> None:
    for _ in range(6):
        rig.step()
    rig.bus.corrupt_next = 1
    rig.step()
    assert rig.exo.rejections[-1][1] is Rejection.CRC and rig.exo.stats.crc_errors == 1
    assert len(rig.exo.accepted) == 6
    rig.step()  # the next good frame (counter step of 2: the corrupted one is lost) is taken
    assert len(rig.exo.accepted) == 7 and rig.exo.stats.lost_frames == 1


def test_wrong_data_id_is_rejected(rig: Rig) -> None:
    assert rig.raw_frame(_frame(0)) is None
    # node 2's frame (its data ID) on node 1's CAN ID: the CRC does not match ours
    assert rig.raw_frame(_frame(1, data_id=0x182)) is Rejection.CRC
    assert rig.raw_frame(_frame(1)) is None


def test_repeated_counter_is_rejected(rig: Rig) -> None:
    assert rig.raw_frame(_frame(3)) is None
    assert rig.raw_frame(_frame(3, angle=7.0)) is Rejection.REPEATED
    assert rig.exo.stats.repeats == 1 and [a.angle_deg for a in rig.exo.accepted] == [5.0]


def test_counter_jump_is_rejected_then_resynchronised(rig: Rig) -> None:
    assert rig.raw_frame(_frame(3)) is None
    assert rig.raw_frame(_frame(4)) is None
    assert rig.raw_frame(_frame(6)) is None  # one lost frame: within max_delta_counter
    assert rig.raw_frame(_frame(10)) is Rejection.COUNTER_JUMP
    assert rig.raw_frame(_frame(11)) is None
    assert rig.raw_frame(_frame(0)) is Rejection.COUNTER_JUMP  # wraps 11 -> 0 is a step of 4
    bad = _frame(1)
    bad[1] |= 0x0F
    e2e.p01.e2e_p01_protect(bad, 0x181, increment_counter=False)
    assert rig.raw_frame(bad) is Rejection.BAD_COUNTER
    s = rig.exo.stats
    assert (s.counter_jumps, s.lost_frames, s.bad_counters) == (2, 1, 1)


def test_counter_jump_from_lost_frames(rig: Rig) -> None:
    for _ in range(6):
        rig.step()
    rig.bus.drop_next = 2
    for _ in range(3):
        rig.step()
    assert rig.exo.rejections[-1][1] is Rejection.COUNTER_JUMP  # a step of 3
    assert rig.exo.engaged  # 3 periods without a good frame: not yet more than 3.5
    rig.step()
    # two lost and one rejected: the fourth period without a good frame is the safe state
    assert rig.exo.safe and rig.exo.stats.safe_entries == 1
    assert len(rig.exo.accepted) == 7 and not rig.exo.accepted[-1].engaged


def test_long_loss_is_a_timeout_then_a_fresh_start(rig: Rig) -> None:
    for _ in range(6):
        rig.step()
    rig.bus.drop_next = 3
    for _ in range(4):
        rig.step()
    # 4 periods since the last good frame: safe state, and the counter starts afresh
    assert rig.exo.safe and rig.exo.stats.counter_jumps == 0
    assert len(rig.exo.accepted) == 7 and not rig.exo.accepted[-1].engaged


def test_three_missed_cycles_to_safe_state_and_recovery(rig: Rig) -> None:
    for _ in range(10):
        rig.step()
    assert rig.exo.engaged
    for _ in range(3):
        rig.step(send=False)
    assert rig.exo.engaged  # 3 periods: the third frame may still be on its way
    rig.step(send=False)
    assert rig.exo.safe and rig.exo.stats.safe_entries == 1
    for _ in range(4):
        rig.step()
    assert rig.exo.safe  # 4 good frames are not enough
    rig.step()
    assert rig.exo.engaged and rig.exo.accepted[-1].engaged


def test_not_valid_frames_are_never_accepted_and_lead_to_safe_state(rig: Rig) -> None:
    for _ in range(10):
        rig.step()
    n = len(rig.exo.accepted)
    for _ in range(4):
        rig.step(valid=False)
    assert len(rig.exo.accepted) == n and rig.exo.stats.not_valid == 4
    assert rig.exo.safe
    rig.step()
    rig.step(valid=False)  # breaks the streak
    for _ in range(4):
        rig.step()
    assert rig.exo.safe
    rig.step()
    assert rig.exo.engaged


def test_silent_sender_gap_is_noticed_on_the_next_frame_without_tick(rig: Rig) -> None:
    for _ in range(10):
        rig.step()
    rig.clock.t_s += 10 * T
    rig.link.send_angle(report())
    msg = rig.exo.bus.recv(1.0)
    assert msg is not None
    rig.exo.handle(msg)
    assert rig.exo.safe and rig.exo.stats.safe_entries == 1


def test_heartbeats_and_faults_are_recorded_and_exo_heartbeat_consumed(rig: Rig) -> None:
    rig.link.state = wire.State.RUNNING
    for _ in range(70):  # about 1.1 s
        rig.step()
        rig.link.poll()
    assert 11 <= rig.exo.stats.heartbeats <= 12
    assert {s for _, s in rig.exo.heartbeats} == {wire.State.RUNNING}
    assert rig.link.exo_alive and rig.link.stats.exo_heartbeats >= 10
    rig.link.send_fault(
        wire.ErrorCode.SENSOR_TIMEOUT, wire.ErrorRegister.GENERIC, wire.State.DEGRADED, 3
    )
    rig.link.send_fault(wire.ErrorCode.NO_ERROR, wire.ErrorRegister.NONE, wire.State.RUNNING)
    rig.exo.poll()
    codes = [(f.code, f.state, f.detail) for f in rig.exo.faults]
    assert codes == [(0xFF01, wire.State.DEGRADED, 3), (0, wire.State.RUNNING, 0)]
    rig.exo.silent = True
    for _ in range(30):  # about 0.5 s without an exoskeleton heartbeat
        rig.step()
        rig.link.poll()
    assert not rig.link.exo_alive and rig.link.stats.exo_heartbeat_timeouts == 1


@settings(max_examples=200, deadline=None)
@given(frames=st.lists(st.binary(min_size=8, max_size=8), min_size=1, max_size=30))
def test_random_frames_are_accepted_only_when_e2e_correct_and_valid(frames: list[bytes]) -> None:
    exo = ExoskeletonNode(virtual(channel()), ExoConfig())
    try:
        for k, data in enumerate(frames):
            msg = can.Message(arbitration_id=0x181, data=data, is_extended_id=False)
            why = exo.handle(msg, t_s=k * T)
            if why is None:
                assert wire.e2e_check(data, 0x181)
                assert data[7] & 0x01  # the Valid bit
                assert data[1] & 0x0F != 0x0F
        assert all(a.flags.valid for a in exo.accepted)
        assert exo.stats.accepted + exo.stats.rejected == len(frames)
    finally:
        exo.close()
