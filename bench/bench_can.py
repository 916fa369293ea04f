"""CAN bus load of the sonojoint node: computed from frame bit counts, not measured.

A classical CAN 2.0A data frame with n data bytes has 47 + 8n bits (SOF, 11-bit ID, RTR, IDE, r0,
DLC, data, 15-bit CRC, delimiters, ACK, EOF, 3-bit intermission). Bit stuffing inserts one bit
after five equal bits in SOF..CRC (34 + 8n bits); the worst case is one stuff bit per four bits
after the first, floor((34 + 8n - 1) / 4). The load is bits per second over the bitrate, with
and without worst-case stuffing.

Run: ``python -m bench.bench_can``; `run()` returns the figures.
"""

from __future__ import annotations

from collections.abc import Sequence

from bench import parse_no_options
from hal import can_wire as wire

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


if __name__ == "__main__":
    main()
