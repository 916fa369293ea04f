"""The fault matrix's two instruments on the loop: a tap on the CAN channel, and a loop's copy.

`AngleTap` is one more python-can `virtual` bus on the loop's channel: it reads back every angle
frame the loop sent, decoded with the shipped DBC, so that what a row counts is what the
exoskeleton would have received (angle and Valid flag), not what the loop meant to send.

`clone_loop` copies a `RuntimeLoop` in the middle of a run (estimator, state machine, image
checks, counters: everything) onto another frame source, link and hook. A faulted run is the
clean run up to the fault's onset, so it starts from the clean run's copy there instead of
replaying the same frames again: the matrix then costs the frames from each onset on, not the
whole clip each time. The loop's stream time base makes the copy carry on exactly as a run
from the start would (tests/test_bench_faults.py checks that the two agree); a loop that cannot
be copied (a new thread or lock in it, a wall-clock watchdog) is run from the start instead.
"""

from __future__ import annotations

import copy
import threading
from collections.abc import Callable
from typing import Any

import can

from firmware_py.runtime.loop import FrameSource, Iteration, RuntimeLoop
from hal import can_wire as wire
from hal.can_link import CanConfig, CanLink

_LOCK = type(threading.Lock())
_RLOCK = type(threading.RLock())


class AngleTap:
    """Every frame sent on `config`'s channel by others, read back without blocking."""

    def __init__(self, config: CanConfig) -> None:
        self.bus = can.Bus(interface="virtual", channel=config.channel)
        db = wire.database(config.node_id, config.exo_node_id)
        self._angle = db.get_message_by_name(wire.ANGLE)
        self.exo_heartbeat_id = wire.heartbeat_id(config.exo_node_id)

    def drain(self) -> list[can.Message]:
        """All frames waiting (the bus has no filter, so `recv` never stops at a foreign one)."""
        out = []
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            out.append(msg)
        return out

    def angles(self, messages: list[can.Message]) -> list[wire.AngleReport]:
        """The angle frames among `messages`, decoded."""
        return [
            wire.report_from_signals(self._angle.decode(bytes(m.data), decode_choices=False))
            for m in messages
            if m.arbitration_id == self._angle.frame_id and not m.is_extended_id
        ]

    def close(self) -> None:
        self.bus.shutdown()


def clone_loop(
    loop: RuntimeLoop,
    source: FrameSource,
    link: CanLink,
    on_iteration: Callable[[Iteration], None],
) -> RuntimeLoop | None:
    """A deep copy of `loop` that reads `source`, sends on `link` and reports to `on_iteration`;
    None if the loop holds something that cannot be copied.

    The link is a fresh one: of its state the loop acts only on its status (OK on the clean
    run's virtual bus) and the exoskeleton's silence (not watched in these rows)."""
    memo: dict[int, Any] = {
        id(loop.source): source,
        id(loop.link): link,
        id(loop.on_iteration): on_iteration,
    }
    for value in vars(loop).values():
        if isinstance(value, _LOCK):
            memo[id(value)] = threading.Lock()
        elif isinstance(value, _RLOCK):
            memo[id(value)] = threading.RLock()
    if getattr(loop, "watchdog", None) is not None:
        return None  # a thread on the wall clock: not a copy that carries on alike
    try:
        return copy.deepcopy(loop, memo)
    except (TypeError, copy.Error, AttributeError):
        return None
