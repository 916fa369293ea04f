"""CAN bus load of the sonojoint node (computed), and the cost of the link's poll (measured).

A classical CAN 2.0A data frame with n data bytes has 47 + 8n bits (SOF, 11-bit ID, RTR, IDE, r0,
DLC, data, 15-bit CRC, delimiters, ACK, EOF, 3-bit intermission). Bit stuffing inserts one bit
after five equal bits in SOF..CRC (34 + 8n bits); the worst case is one stuff bit per four bits
after the first, floor((34 + 8n - 1) / 4). The load is bits per second over the bitrate, with
and without worst-case stuffing.

The poll: `CanLink.poll` on a virtual bus opened from its configuration (as `run` opens it), in
stream time at 63 polls/s, three kinds interleaved poll by poll: a quiet bus; a 1 kHz foreign
flood (16 frames queued before the poll, 1000/63); a full read budget (256 frames queued).
Only the poll is timed (not the sends that queue the frames); medians, and ratios to the quiet
poll of the same run.

Run: ``python -m bench.bench_can``; `run()` returns the figures.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Sequence

import can

from bench import parse_no_options
from hal import can_wire as wire
from hal.can_link import CanConfig, CanLink

ANGLE_RATE_HZ = 63.0
HEARTBEAT_RATE_HZ = 1 / wire.HEARTBEAT_PERIOD_S
BITRATE = 500_000


def frame_bits(n_bytes: int, stuffing: bool = True) -> int:
    """Bits on the wire for a standard-ID data frame (worst-case stuffing if `stuffing`)."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"classical CAN carries 0..8 bytes, not {n_bytes}")
    bits = 47 + 8 * n_bytes
    if stuffing:
        bits += (34 + 8 * n_bytes - 1) // 4
    return bits


def poll_cost(polls: int = 600) -> dict[str, float]:
    """Median microseconds of one poll per kind (module docstring), and ratios to the quiet one."""
    channel = f"bench-can-{os.getpid()}"
    link = CanLink(CanConfig(channel=channel))
    link.open()
    node = can.Bus(interface="virtual", channel=channel)
    budget = link.config.rx_budget_frames
    kinds = {"quiet": 0, "flood_1khz": round(1000 / ANGLE_RATE_HZ), "full_budget": budget}
    times_ns: dict[str, list[int]] = {kind: [] for kind in kinds}
    frame = can.Message(arbitration_id=0x185, data=bytes(8), is_extended_id=False)
    try:
        for k in range(polls):
            kind = list(kinds)[k % len(kinds)]
            for _ in range(kinds[kind]):
                node.send(frame)
            now_ns = round(k / ANGLE_RATE_HZ * 1e9)
            t0 = time.perf_counter_ns()
            link.poll(now_ns)
            times_ns[kind].append(time.perf_counter_ns() - t0)
    finally:
        link.close()
        node.shutdown()
    us = {kind: statistics.median(t) / 1000 for kind, t in times_ns.items()}
    return {
        "poll_us_quiet": us["quiet"],
        "poll_us_flood_1khz": us["flood_1khz"],
        "poll_us_full_budget": us["full_budget"],
        "poll_ratio_flood_1khz": us["flood_1khz"] / us["quiet"],
        "poll_ratio_full_budget": us["full_budget"] / us["quiet"],
        "rx_budget_frames": budget,
        "polls": polls,
    }


def run(bitrate: int = BITRATE, angle_hz: float = ANGLE_RATE_HZ) -> dict[str, float]:
    db = wire.database()
    angle_len = db.get_message_by_name(wire.ANGLE).length
    hb_len = db.get_message_by_name(wire.HEARTBEAT).length
    out: dict[str, float] = {
        "bitrate": bitrate,
        "angle_hz": angle_hz,
        "heartbeat_hz": HEARTBEAT_RATE_HZ,
    }
    for stuffing, tag in ((False, "no_stuffing"), (True, "worst_stuffing")):
        bps = angle_hz * frame_bits(angle_len, stuffing) + HEARTBEAT_RATE_HZ * frame_bits(
            hb_len, stuffing
        )
        out[f"angle_frame_bits_{tag}"] = frame_bits(angle_len, stuffing)
        out[f"heartbeat_bits_{tag}"] = frame_bits(hb_len, stuffing)
        out[f"bits_per_s_{tag}"] = bps
        out[f"load_pct_{tag}"] = 100 * bps / bitrate
    out.update(poll_cost())
    return out


def main(argv: Sequence[str] | None = None) -> None:
    parse_no_options("python -m bench.bench_can", __doc__, argv)
    r = run()
    print(
        f"CAN load at {r['bitrate'] / 1000:.0f} kbit/s: angle {r['angle_hz']:.0f} Hz "
        f"({r['angle_frame_bits_no_stuffing']:.0f}-{r['angle_frame_bits_worst_stuffing']:.0f} "
        f"bits) + heartbeat {r['heartbeat_hz']:.0f} Hz "
        f"({r['heartbeat_bits_no_stuffing']:.0f}-{r['heartbeat_bits_worst_stuffing']:.0f} bits): "
        f"{r['bits_per_s_no_stuffing']:.0f}-{r['bits_per_s_worst_stuffing']:.0f} bit/s = "
        f"{r['load_pct_no_stuffing']:.2f} % (no stuffing) .. "
        f"{r['load_pct_worst_stuffing']:.2f} % (worst-case stuffing)"
    )
    print(
        f"CanLink.poll (virtual, median of {r['polls'] / 3:.0f} each): quiet "
        f"{r['poll_us_quiet']:.1f} us; 1 kHz flood {r['poll_us_flood_1khz']:.1f} us "
        f"({r['poll_ratio_flood_1khz']:.2f}x); full budget of {r['rx_budget_frames']:.0f} frames "
        f"{r['poll_us_full_budget']:.1f} us ({r['poll_ratio_full_budget']:.2f}x); "
        f"load average {os.getloadavg()[0]:.1f}"
    )


if __name__ == "__main__":
    main()
