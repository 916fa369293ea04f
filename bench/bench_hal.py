"""HAL throughput: USB frame decode against a bare copy, serial decode against 1000 Hz.

Run with `python -m bench.bench_hal` (or `make bench`, which runs every bench);
`run()` returns the figures as a dict. Both figures are ratios measured in one run on one
machine, so they hold up better than absolute times on a shared 2-core box.

- USB: decoding one 512x512 frame (header and payload CRC-32C checks, pixel copy out of the
  transfer buffer) against a bare copy of the payload. Target <= 3x. In the same run, the
  integrity checks considered for the payload, each timed alone and as a ratio to the copy:
  CRC-32C (what protocol version 2 uses), CRC-32/IEEE via zlib (version 1), Adler-32 (weaker),
  and CRC-32 over every 8th row (leaves 7/8 of the pixels unchecked; not adopted).
- Serial: goniometer frames decoded per second, fed in 64-byte chunks as a USB-serial adapter
  delivers them, against the 1000 frames/s the line carries. Target >= 20x.
"""

from __future__ import annotations

import array
import os
import timeit
import zlib
from collections.abc import Sequence

import crc32c
import numpy as np

from bench import parse_no_options
from hal import gonio_wire, usb_wire


def _best(stmt: object, number: int, repeat: int = 15) -> float:
    return min(timeit.repeat(stmt, number=number, repeat=repeat)) / number  # type: ignore[arg-type]


def bench_usb(height: int = 512, width: int = 512) -> dict[str, float]:
    rng = np.random.default_rng(0)
    pixels = rng.integers(0, 256, (height, width), dtype=np.uint8)
    header = usb_wire.FrameHeader(1, 0, width, height, 0, 0.1, 0.1, 0)
    frame = usb_wire.encode_frame(header, pixels.tobytes())
    buf = array.array("B", frame)  # as the driver holds it: pyusb's transfer buffer
    view = memoryview(buf)[: len(frame)]
    payload = view[usb_wire.HEADER_BYTES :]
    dec = usb_wire.FrameDecoder()

    def bare_copy() -> None:
        np.frombuffer(payload, dtype=np.uint8).reshape(height, width).copy()

    def decode() -> None:
        dec.decode(view)

    rows = np.frombuffer(payload, dtype=np.uint8).reshape(height, width)
    checks = {
        "crc32c": lambda: crc32c.crc32c(payload),
        "crc32_zlib": lambda: zlib.crc32(payload),
        "adler32": lambda: zlib.adler32(payload),
        "crc32_every_8th_row": lambda: zlib.crc32(np.ascontiguousarray(rows[::8]).data),
    }

    t_copy = _best(bare_copy, 300)
    t_decode = _best(decode, 300)
    out = {
        "usb_copy_us": t_copy * 1e6,
        "usb_decode_us": t_decode * 1e6,
        "usb_decode_over_copy": t_decode / t_copy,
        "usb_crc32c_hardware": float(crc32c.hardware_based),
    }
    for name, check in checks.items():
        t = _best(check, 300)
        out[f"usb_{name}_us"] = t * 1e6
        # What the decoder would cost with this check in place of CRC-32C, over the copy.
        out[f"usb_decode_with_{name}_over_copy"] = (
            t_decode - _best(checks["crc32c"], 300) + t
        ) / t_copy
    return out


def bench_serial(n_frames: int = 20_000, chunk: int = 64) -> dict[str, float]:
    stream = b"".join(
        gonio_wire.encode_data(k & 0xFFFF, k * 1000, k % 3000, -(k % 2000), 0)
        for k in range(n_frames)
    )
    chunks = [stream[i : i + chunk] for i in range(0, len(stream), chunk)]

    def decode_all() -> None:
        dec = gonio_wire.StreamDecoder()
        for c in chunks:
            dec.feed(c)

    t = _best(decode_all, 1, repeat=3)
    rate = n_frames / t
    return {
        "serial_frames_per_s": rate,
        "serial_over_1000hz": rate / 1000.0,
        "serial_driver_samples_per_s": _driver_rate(n_frames),
    }


def _driver_rate(n: int) -> float:
    """The whole driver path (pyserial, decode, SEQ check, calibration, AngleSample) through the
    simulated adapter's URL in fast mode. The simulator's own cost is included: a lower bound."""
    import time

    from hal.goniometer import Goniometer, GoniometerConfig
    from sim_devices import gonio_sim

    core = gonio_sim.GoniometerSimCore(angle_at=lambda t: 10.0)
    with Goniometer(GoniometerConfig(gonio_sim.register(core, "bench")), core.clock.now_ns) as g:
        g.start()
        t0 = time.perf_counter()
        got = 0
        while got < n:
            got += len(g.read_available(1.0))
        return got / (time.perf_counter() - t0)


USB_TARGET = 3.0  # decode / bare copy, at most
SERIAL_TARGET = 20.0  # decoded frames/s over the 1000 Hz line, at least


def run(height: int = 512, width: int = 512, n_frames: int = 20_000) -> dict[str, float]:
    """Every figure of this bench, with the targets and the load average before and after."""
    load_before = os.getloadavg()[0]
    r = {**bench_usb(height, width), **bench_serial(n_frames)}
    return {
        **r,
        "usb_target_ratio": USB_TARGET,
        "usb_meets_target": float(r["usb_decode_over_copy"] <= USB_TARGET),
        "serial_target_ratio": SERIAL_TARGET,
        "serial_meets_target": float(r["serial_over_1000hz"] >= SERIAL_TARGET),
        "load_avg_before": load_before,
        "load_avg_after": os.getloadavg()[0],
        "cpus": float(os.cpu_count() or 0),
    }


def main(argv: Sequence[str] | None = None) -> None:
    parse_no_options("python -m bench.bench_hal", __doc__, argv)
    r = run()
    hw = "hardware" if r["usb_crc32c_hardware"] else "SOFTWARE fallback"
    print(
        f"USB 512x512 frame: decode {r['usb_decode_us']:.1f} us (of which CRC-32C of the payload "
        f"{r['usb_crc32c_us']:.1f} us, {hw}), bare copy {r['usb_copy_us']:.1f} us: "
        f"{r['usb_decode_over_copy']:.1f}x (target <= 3x)"
    )
    for name in ("crc32c", "crc32_zlib", "adler32", "crc32_every_8th_row"):
        print(
            f"  payload check {name:>20}: {r[f'usb_{name}_us']:6.1f} us; decoder with it "
            f"{r[f'usb_decode_with_{name}_over_copy']:.1f}x the copy"
        )
    print(
        f"serial: {r['serial_frames_per_s']:,.0f} frames/s decoded, "
        f"{r['serial_over_1000hz']:.0f}x the 1000 Hz line (target >= 20x); whole driver with "
        f"the simulator: {r['serial_driver_samples_per_s']:,.0f} samples/s"
    )
    print(
        f"load average {r['load_avg_before']:.2f} -> {r['load_avg_after']:.2f} on "
        f"{r['cpus']:.0f} CPUs"
    )


if __name__ == "__main__":
    main()
