"""The link's receive side under other traffic: every pending frame read, within a budget.

The links here are opened from their configuration, as `run` opens them, so that whatever the
link asks python-can for (filters included) is what is tested. The foreign traffic is what a
CiA 402 drive and its neighbours put on a bus (PDOs, SYNC, other nodes' heartbeats, an extended
frame whose low 11 bits are the exoskeleton's heartbeat ID). Time is simulated: `poll(now_ns)`
at 63 polls/s of stream time, frames sent in time order between the polls; nothing sleeps.
"""

from __future__ import annotations

import heapq
import json
import random
from collections.abc import Iterator
from typing import Any

import can
import pytest

from hal import can_wire as wire
from hal.can_link import RX_BUDGET_FRAMES, CanConfig, CanConfigError, CanLink

from .helpers import channel, virtual

T = 1 / 63  # the loop's period: one poll per frame
EXO = 16
EXO_HB_ID = wire.heartbeat_id(EXO)
HB_PERIOD_S = wire.HEARTBEAT_PERIOD_S
TIMEOUT_S = CanConfig().exo_heartbeat_timeout_s

# A drive at node 5 (TPDO1-4, RPDO1), SYNC, node 5's heartbeat, and an extended-ID frame that
# only a filter ignoring the IDE bit would take for the exoskeleton's heartbeat.
FOREIGN: list[tuple[int, bool]] = [
    (0x185, False),
    (0x285, False),
    (0x385, False),
    (0x485, False),
    (0x205, False),
    (0x080, False),
    (0x705, False),
    (EXO_HB_ID, True),
]


def foreign(k: int) -> can.Message:
    frame_id, extended = FOREIGN[k % len(FOREIGN)]
    return can.Message(arbitration_id=frame_id, is_extended_id=extended, data=bytes(8))


def exo_heartbeat(state: int = 0x05) -> can.Message:
    return can.Message(arbitration_id=EXO_HB_ID, is_extended_id=False, data=bytes([state]))


@pytest.fixture
def ch() -> str:
    return channel()


@pytest.fixture
def node(ch: str) -> Iterator[can.BusABC]:
    """The other nodes on the bus (the drive, the exoskeleton), as one python-can bus."""
    bus = virtual(ch)
    yield bus
    bus.shutdown()


def open_link(ch: str, **kwargs: Any) -> CanLink:
    link = CanLink(CanConfig(channel=ch, exo_node_id=EXO, **kwargs))
    link.open()
    return link


@pytest.mark.parametrize(("n_foreign", "budget"), [(240, RX_BUDGET_FRAMES), (1000, 1024)])
def test_every_exo_heartbeat_is_read_in_the_poll_after_it_under_a_foreign_flood(
    ch: str, node: can.BusABC, n_foreign: int, budget: int
) -> None:
    # 240 foreign frames a poll is 15 000 frames/s at 63 polls/s: more than a 1 Mbit/s bus
    # carries with 8-byte frames. 1000 in one poll: a loop stall of a second under a 1 kHz
    # flood, read in one poll by a link given the budget for it.
    link = open_link(ch, rx_budget_frames=budget)
    rng = random.Random(n_foreign)
    try:
        for k in range(30):
            frames = [foreign(i) for i in range(n_foreign)]
            state = rng.choice([0x04, 0x05, 0x7F])  # NMT stopped, operational, pre-operational
            frames.insert(rng.randrange(n_foreign + 1), exo_heartbeat(state))
            for f in frames:
                node.send(f)
            link.poll(round(k * T * 1e9))
            assert link.stats.exo_heartbeats == k + 1 and link.exo_state == state
            assert link.exo_alive
        assert link.stats.rx_frames == 30 * (n_foreign + 1)
        assert link.stats.rx_budget_exhausted == 0 and link.receive_note() is None
    finally:
        link.close()


def stream(
    t_end_s: float, foreign_hz: float, silent_from_s: float | None
) -> Iterator[tuple[float, can.Message]]:
    """(time, frame) in time order: the foreign flood, and the exoskeleton's 10 Hz heartbeat
    until `silent_from_s`."""
    n_foreign = round(t_end_s * foreign_hz)
    flood = ((i / foreign_hz, i) for i in range(n_foreign))
    n_beats = round(t_end_s / HB_PERIOD_S)
    beats = (
        (j * HB_PERIOD_S, -1 - j)
        for j in range(n_beats)
        if silent_from_s is None or j * HB_PERIOD_S < silent_from_s
    )
    for t, i in heapq.merge(flood, beats):
        yield t, foreign(i) if i >= 0 else exo_heartbeat()


def run_polls(
    link: CanLink,
    node: can.BusABC,
    frames: Iterator[tuple[float, can.Message]],
    n_polls: int,
) -> tuple[list[tuple[float, bool]], int]:
    """Polls at 63/s of stream time from 0, each after the frames due by then: (t, exo_silent)
    of each poll, and how many frames were sent."""
    pending = next(frames, None)
    seen = []
    n_sent = 0
    for k in range(n_polls):
        t = k * T
        while pending is not None and pending[0] <= t:
            node.send(pending[1])
            n_sent += 1
            pending = next(frames, None)
        link.poll(round(t * 1e9))
        seen.append((t, link.exo_silent))
    return seen, n_sent


def test_exo_silence_under_a_1khz_flood_is_flagged_within_timeout_plus_one_period(
    ch: str, node: can.BusABC
) -> None:
    # Our own frames come back too (as on udp_multicast): the link reads and drops them.
    link = open_link(ch, extra={"receive_own_messages": True})
    silent_from_s = 2.05
    last_beat_s = 2.0  # the exoskeleton's last heartbeat
    try:
        polls, n_sent = run_polls(link, node, stream(4.0, 1000.0, silent_from_s), 4 * 63)
        assert not any(silent for t, silent in polls if t <= last_beat_s + TIMEOUT_S)
        flagged_s = next(t for t, silent in polls if silent)
        # Not before the timeout has passed since the last heartbeat, and at most two polls
        # after that (the poll that read it dates it, the first poll past the timeout flags
        # it): within the timeout plus one heartbeat period (0.1 s > 2/63 s).
        assert last_beat_s + TIMEOUT_S < flagged_s <= last_beat_s + TIMEOUT_S + 2 * T
        assert all(silent for t, silent in polls if t >= flagged_s)
        assert link.stats.exo_heartbeat_timeouts == 1
        assert link.stats.exo_heartbeats == round(last_beat_s / HB_PERIOD_S) + 1
        assert link.stats.rx_budget_exhausted == 0
        # Every frame read: the flood, the heartbeats, our own heartbeats looped back (but the
        # last, if the last poll sent one).
        own = link.stats.heartbeats
        assert n_sent + own - 1 <= link.stats.rx_frames <= n_sent + own
    finally:
        link.close()


def test_a_backlog_beyond_the_budget_is_read_over_the_next_polls_and_counted(
    ch: str, node: can.BusABC
) -> None:
    link = open_link(ch)
    budget = link.config.rx_budget_frames
    try:
        link.poll(0)
        for i in range(1000):
            node.send(foreign(i))
        node.send(exo_heartbeat())
        read = []
        for k in range(1, 6):
            before = link.stats.rx_frames
            link.poll(round(k * T * 1e9))
            read.append(link.stats.rx_frames - before)
        # At most a budget a poll; the polls that stopped at it are counted, the one that
        # found the queue empty is not, and the heartbeat at the end is read then.
        assert read == [budget, budget, budget, 1001 - 3 * budget, 0]
        assert link.stats.rx_budget_exhausted == 3
        assert link.stats.exo_heartbeats == 1
        note = link.receive_note()  # what `run` prints
        assert note is not None and note.startswith("CAN receive: 3 polls read their whole")
    finally:
        link.close()


def test_a_flood_beyond_the_budget_makes_the_exo_silent_not_late_and_is_counted(
    ch: str, node: can.BusABC
) -> None:
    """300 frames a poll against a budget of 256: the backlog grows, and the heartbeats read
    out of it may be any age, so they are dated by the last poll that found the queue empty.
    The link says silent a timeout after that, though heartbeats keep arriving; when the flood
    stops and the backlog is read, the exoskeleton is heard again. Nothing is lost (the
    virtual bus's queue is unbounded)."""
    link = open_link(ch)
    n_polls = 95  # 1.5 s
    try:
        polls, n_sent = run_polls(link, node, stream(1.5, 300 / T, None), n_polls)
        flagged_s = next(t for t, silent in polls if silent)
        # The first poll (t = 0) read the first heartbeat and found the queue empty, and no
        # poll has since: silent from the first poll more than the timeout after it.
        assert TIMEOUT_S < flagged_s <= TIMEOUT_S + T
        assert all(silent for t, silent in polls if t >= flagged_s)
        assert link.stats.rx_budget_exhausted == n_polls - 1  # every poll after the first
        assert link.stats.exo_heartbeats > 0  # read from the backlog, too old to count
        for k in range(n_polls, n_polls + 63):  # the flood is over; the exoskeleton goes on
            node.send(exo_heartbeat())
            link.poll(round(k * T * 1e9))
        assert link.exo_alive and not link.exo_silent
        assert link.stats.rx_frames == n_sent + 63
        assert link.stats.exo_heartbeat_timeouts == 1
    finally:
        link.close()


def test_controller_rx_overflow_and_error_frames_reach_a_configured_link(
    ch: str, node: can.BusABC
) -> None:
    link = open_link(ch)
    try:
        for data1 in (wire.CAN_ERR_CRTL_RX_OVERFLOW, 0x02):  # receive, then transmit overflow
            node.send(
                can.Message(
                    arbitration_id=wire.CAN_ERR_CRTL,
                    is_error_frame=True,
                    data=bytes([0, data1, 0, 0, 0, 0, 0, 0]),
                )
            )
        node.send(foreign(0))
        link.poll(0)
        assert link.stats.error_frames == 2 and link.stats.rx_overflows == 1
        assert link.stats.rx_frames == 3
        note = link.receive_note()
        assert note == "CAN receive: 1 receive overflows reported by the CAN controller"
    finally:
        link.close()


def test_no_software_filter_reaches_the_bus(ch: str, monkeypatch: pytest.MonkeyPatch) -> None:
    # python-can merges CAN_CONFIG into every Bus: its filters must not get in.
    monkeypatch.setenv("CAN_CONFIG", json.dumps({"can_filters": [{"can_id": 1, "can_mask": 1}]}))
    bus = CanConfig(channel=ch).open_bus()
    try:
        assert bus.filters is None
    finally:
        bus.shutdown()
    with pytest.raises(CanConfigError, match="can_filters"):
        CanConfig(channel=ch, extra={"can_filters": [{"can_id": 1, "can_mask": 1}]})
    with pytest.raises(CanConfigError, match="rx_budget_frames"):
        CanConfig(rx_budget_frames=0)
    filtered = can.Bus(
        interface="virtual", channel=ch, can_filters=[{"can_id": EXO_HB_ID, "can_mask": 0x7FF}]
    )
    try:
        with pytest.raises(CanConfigError, match="can_filters"):
            CanLink(CanConfig(channel=ch), bus=filtered)
    finally:
        filtered.shutdown()
