"""The link on udp_multicast, with another process flooding the bus: every burst read at once.

udp_multicast is where the audit saw the link fall behind: python-can filters it only in
Python, and our own frames come back to us. A child process plays the other nodes: on each
request it sends a burst of foreign frames with the exoskeleton's heartbeat last. A plain
listener bus in this process waits until that heartbeat has arrived (the kernel hands each
datagram to every socket of the group on this host at once, so the link's socket then holds the
whole burst), and then the link polls once: it must have read the burst, heartbeat included.
Each burst (150 frames, plus our own heartbeats looped back) stays under the 256 datagrams a
socket holds with the default receive buffer (212992 bytes, measured here), so the kernel
drops nothing. Nothing is timed: the waits are bounded only so that a broken run fails instead
of hanging, and generously, for a loaded 2-core machine.
"""

from __future__ import annotations

import select
import subprocess
import sys
import time
from pathlib import Path

import can

from hal import can_wire as wire
from hal.can_link import CanConfig, CanLink

from .helpers import GROUP, free_udp_port, multicast_bus

EXO = 16
EXO_HB_ID = wire.heartbeat_id(EXO)
N_FOREIGN = 150
BURSTS = 10
T = 1 / 63

# The other nodes: a drive at node 5 (PDOs, its heartbeat), SYNC; then the exoskeleton.
CHILD = """
import sys
import can

group, port, n, exo_id = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
ids = [0x185, 0x285, 0x385, 0x485, 0x205, 0x080, 0x705]
bus = can.Bus(interface="udp_multicast", channel=group, port=port)
print("ready", flush=True)
for line in sys.stdin:
    if line.strip() != "burst":
        break
    for i in range(n):
        bus.send(can.Message(arbitration_id=ids[i % len(ids)], data=bytes(8), is_extended_id=False))
    bus.send(can.Message(arbitration_id=exo_id, data=b"\\x05", is_extended_id=False))
    print("sent", flush=True)
bus.shutdown()
"""


def read_line(proc: subprocess.Popen[str], timeout_s: float) -> str:
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    assert ready, f"the flooding process said nothing for {timeout_s} s"
    return proc.stdout.readline().strip()


def wait_for(bus: can.BusABC, frame_id: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = bus.recv(0.05)
        if msg is not None and msg.arbitration_id == frame_id and not msg.is_extended_id:
            return
    raise AssertionError(f"0x{frame_id:03X} did not arrive within {timeout_s} s")


def test_link_on_udp_multicast_reads_another_process_s_burst_in_one_poll(tmp_path: Path) -> None:
    port = free_udp_port()
    listener = multicast_bus(port)  # or a skip: no multicast here
    config = CanConfig.from_spec(f"udp_multicast:{GROUP}", exo_node_id=EXO, extra={"port": port})
    link = CanLink(config)
    link.open()
    errors = (tmp_path / "child.err").open("w+")
    cmd = [sys.executable, "-c", CHILD, GROUP, str(port), str(N_FOREIGN), str(EXO_HB_ID)]
    proc = subprocess.Popen(
        cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=errors, text=True
    )
    assert proc.stdin is not None
    try:
        assert read_line(proc, 60.0) == "ready"
        for b in range(BURSTS):
            proc.stdin.write("burst\n")
            proc.stdin.flush()
            assert read_line(proc, 30.0) == "sent"
            wait_for(listener, EXO_HB_ID, 10.0)
            before = link.stats.rx_frames
            link.poll(round(b * T * 1e9))  # stream time: a poll per loop period
            assert link.stats.exo_heartbeats == b + 1, f"burst {b}: heartbeat not read"
            assert link.stats.rx_frames - before >= N_FOREIGN + 1
            assert link.exo_alive
        proc.stdin.write("end\n")
        proc.stdin.flush()
        assert proc.wait(timeout=30.0) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        link.close()
        listener.shutdown()
        errors.seek(0)
        child_errors = errors.read()
        errors.close()
    assert proc.returncode == 0, child_errors
    assert link.stats.rx_budget_exhausted == 0
    # Our own heartbeats came back too (udp_multicast loops them), and were read and dropped.
    assert link.stats.rx_frames >= BURSTS * (N_FOREIGN + 1) + 1
