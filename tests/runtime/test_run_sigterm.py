"""A real SIGTERM to a `sonojoint run` process, watched from another process on a real CAN bus.

python-can's `virtual` bus is in-process only, and there is no vcan here (HARDWARE.md), so the
bus is python-can's `udp_multicast` interface: CAN frames as UDP multicast datagrams, which both
processes can reach. The group is python-can's default; the port is a free one per test (given to
the child through python-can's own `CAN_CONFIG` environment variable), so that parallel runs on
one host do not hear each other. The simulated exoskeleton (`ExoskeletonNode`) runs here, in the
test process, on the wall clock: it sends the heartbeat `run` waits for, and checks every angle
frame's E2E protection. `run` streams the simulated probe in real time until the signal.

What is asserted: the exoskeleton accepted valid RUNNING angles, with no E2E failure, before
the signal; after it, the process's last angle frame and last heartbeat say STOPPED (the angle
flagged not valid), its --json says "stop requested" and it exits 0. Nothing is timed: the waits
are bounded only so that a broken run fails instead of hanging.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can

from hal import can_wire as wire
from sim_devices.exoskeleton import ExoConfig, ExoskeletonNode

from ..can.helpers import GROUP, free_udp_port, multicast_bus
from .sim_params import CYCLES

NODE, EXO = 1, 16
ANGLE_ID, HEARTBEAT_ID = wire.angle_id(NODE), wire.heartbeat_id(NODE)


class Watcher:
    """The exoskeleton on the bus, and every frame of the sonojoint node, in arrival order."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.node = ExoskeletonNode(bus, ExoConfig(node_id=NODE, exo_node_id=EXO))
        self.frames: list[can.Message] = []

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = self.bus.recv(0.005)
            if msg is not None:
                if msg.arbitration_id in (ANGLE_ID, HEARTBEAT_ID):
                    self.frames.append(msg)
                self.node.handle(msg)
            self.node.tick()  # its heartbeat at 10 Hz, its missed-frames timeout

    def last(self, frame_id: int) -> can.Message:
        return next(m for m in reversed(self.frames) if m.arbitration_id == frame_id)


def test_sigterm_ends_with_stopped_angle_and_heartbeat_seen_on_the_bus(
    model_file: Path, tmp_path: Path
) -> None:
    port = free_udp_port()
    watcher = Watcher(multicast_bus(port))
    out = tmp_path / "run.json"
    env = {**os.environ, "CAN_CONFIG": json.dumps({"port": port})}
    cmd = [
        sys.executable, "-m", "sonojoint.cli", "run", "--model", str(model_file),
        "--source", "sim", "--realtime", "--sim-cycles", str(CYCLES),
        "--can", f"udp_multicast:{GROUP}", "--node", str(NODE), "--exo-node", str(EXO),
        "--json", str(out),
    ]  # fmt: skip
    log = (tmp_path / "run.log").open("w+")
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 90.0  # start-up is imports and a model load: bounded
        while watcher.node.stats.accepted < 40 and proc.poll() is None:
            assert time.monotonic() < deadline, "no valid angle frames from the run process"
            watcher.pump(0.05)
        assert proc.poll() is None, "run exited before the signal"
        proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 30.0
        while proc.poll() is None:
            assert time.monotonic() < deadline, "run did not stop on SIGTERM"
            watcher.pump(0.05)
        watcher.pump(0.3)  # what was still in flight
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        watcher.node.close()
    log.seek(0)
    printed = log.read()
    assert proc.returncode == 0, printed

    stats = watcher.node.stats
    assert stats.accepted >= 40
    assert stats.crc_errors + stats.bad_counters + stats.repeats + stats.counter_jumps == 0
    assert all(a.flags.valid and a.state is wire.State.RUNNING for a in watcher.node.accepted)
    angle_message = wire.database(NODE, EXO).get_message_by_name(wire.ANGLE)
    data = bytes(watcher.last(ANGLE_ID).data)
    last_angle = wire.report_from_signals(angle_message.decode(data, decode_choices=False))
    assert last_angle.state is wire.State.STOPPED and not last_angle.flags.valid
    assert watcher.last(HEARTBEAT_ID).data[0] == wire.State.STOPPED
    summary = json.loads(out.read_text())
    assert summary["stop_reason"] == "stop requested" and summary["final_state"] == "STOPPED"
    assert summary["frames"] >= stats.accepted and summary["can"]["send_errors"] == 0
    assert "final state STOPPED (stop requested)" in printed
