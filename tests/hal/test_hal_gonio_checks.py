"""Goniometer DATA frames checked beyond the CRC, through the real pyserial driver and simulator.

Frames that pass CRC-16 yet are not real (an outside fuzzing audit: bytes slipped, inserted or
duplicated pass about once in 18,000) are crafted or provoked on the simulated line
(`GoniometerSimCore.tamper`). Every sample out of `read()` is compared, by SEQ, with the frame
the adapter really sent; the counters must add up: `samples + drops == sent`, and every DATA
frame that passed the CRC is a sample, a duplicate or one counted rejection.
"""

from __future__ import annotations

import binascii
import dataclasses
import itertools
import struct
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from hal import gonio_wire as wire
from hal.goniometer import Goniometer, GoniometerConfig, GoniometerHealth
from hal.types import AngleSample
from sim_devices import gonio_sim as gs
from sim_devices.session import SimulatedSession

Change = Callable[[wire.DataFrame], wire.DataFrame]


def parse(frame: bytes) -> wire.DataFrame:
    """A clean DATA frame's fields (docs/protocols.md: SEQ, T_US, CH0, CH1, STATUS at offset 4)."""
    return wire.DataFrame(*struct.unpack_from("<HIhhB", frame, 4))


def encode(f: wire.DataFrame) -> bytes:
    return wire.encode_data(f.seq, f.t_us, f.ch0, f.ch1, f.status)


class Line:
    """The serial line as a test sees it: the frames really sent (by SEQ), and a hand on them.

    `forge` maps a frame index to a change: a forged copy (valid CRC) goes on the line just
    before the real frame, or instead of it with `instead=True`.
    """

    def __init__(self, forge: dict[int, Change] | None = None, instead: bool = False) -> None:
        self.truth: dict[int, wire.DataFrame] = {}
        self.forge = forge or {}
        self.instead = instead
        self.forged: list[wire.DataFrame] = []

    def __call__(self, index: int, frame: bytes) -> bytes:
        real = parse(frame)
        self.truth[real.seq] = real
        change = self.forge.get(index)
        if change is None:
            return frame
        fake = change(real)
        self.forged.append(fake)
        return encode(fake) if self.instead else encode(fake) + frame


def driver(core: gs.GoniometerSimCore, url: str) -> Goniometer:
    return Goniometer(GoniometerConfig(url), clock_ns=core.clock.now_ns)


def stream(g: Goniometer, n: int) -> list[AngleSample]:
    out: list[AngleSample] = []
    while len(out) < n:
        out += g.read_available(timeout_s=1.0)
    return out


def assert_true_to_the_line(samples: list[AngleSample], line: Line) -> None:
    """Every sample is a frame the adapter sent, unchanged, with time steps that fit SEQ."""
    for s in samples:
        real = line.truth.get(s.seq)
        assert real is not None, f"{s}: no frame with this SEQ was sent"
        assert (s.raw_counts, s.status) == ((real.ch0, real.ch1), real.status), s
        assert round(s.device_time_s * 1e6) % 2**32 == real.t_us, s
    for a, b in itertools.pairwise(samples):
        steps = (b.seq - a.seq) % 0x10000
        assert round((b.device_time_s - a.device_time_s) * 1e6) == 1000 * steps, (a, b)


def assert_counters_add_up(h: GoniometerHealth, sent: int) -> None:
    assert h.samples + h.drops == sent
    assert h.data_frames == h.samples + h.duplicates + h.rejected


def test_a_reserved_status_bit_with_a_valid_crc_is_rejected_and_counted(
    session: SimulatedSession,
) -> None:
    core, url = session.goniometer_url()
    line = Line({300: lambda f: dataclasses.replace(f, status=f.status | 0x40)})
    core.tamper = line
    with driver(core, url) as g:
        g.start()
        got = stream(g, 1000)
        g.stop()
        h = g.health
    assert len(line.forged) == 1
    assert not [s for s in got if s.status & wire.STATUS_RESERVED]
    assert h.rejected_status == h.rejected == 1
    assert h.samples == core.sent and h.drops == h.duplicates == 0
    assert_true_to_the_line(got, line)
    assert_counters_add_up(h, core.sent)
    assert h.as_dict()["rejected_status"] == 1  # what recordings and the wizard read


def test_a_forged_clock_wrap_does_not_move_later_timestamps(session: SimulatedSession) -> None:
    # The device clock really wraps 300 ms after START; a valid-CRC frame at 100 ms claims a
    # time just past the wrap. Trusted, it bumped the wrap counter for good: every later time
    # 2^32 us (71.6 min) late, and the real wrap then counted a second time.
    core, url = session.goniometer_url(clock_offset_s=(2**32 - 300_000) * 1e-6)
    line = Line({100: lambda f: dataclasses.replace(f, t_us=5)})
    core.tamper = line
    with driver(core, url) as g:
        g.start()
        got = stream(g, 600)
        g.stop()
        h = g.health
    times = [s.device_time_s for s in got]
    assert times[-1] - times[0] == pytest.approx((got[-1].seq - got[0].seq) * 1e-3)
    assert 2**32 * 1e-6 < times[-1] < 2**32 * 1e-6 + 1.0  # the one real wrap, taken once
    assert h.rejected_time == h.rejected == 1
    assert_true_to_the_line(got, line)
    assert_counters_add_up(h, core.sent)


@pytest.mark.parametrize("instead", [False, True], ids=["added", "replacing"])
def test_a_valid_crc_frame_with_an_impossible_angle_never_comes_out(
    session: SimulatedSession, instead: bool
) -> None:
    core, url = session.goniometer_url()
    line = Line({300: lambda f: dataclasses.replace(f, ch0=f.ch0 + 12800)}, instead)  # +128 deg
    core.tamper = line
    with driver(core, url) as g:
        g.start()
        got = stream(g, 1000)
        g.stop()
        h = g.health
    assert max(abs(s.angle_deg[0]) for s in got) < 90
    assert h.rejected_angle == h.rejected == 1
    assert h.drops == (1 if instead else 0)  # a replaced frame is a lost one, and counted
    assert_true_to_the_line(got, line)
    assert_counters_add_up(h, core.sent)


# -- fuzzing: bytes slipped, inserted, duplicated in a long valid stream ------------------------

_CRC_TABLE = np.array([binascii.crc_hqx(bytes([i]), 0) for i in range(256)], dtype=np.uint32)


def crc16_rows(rows: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint32]:
    """CRC-16/CCITT-FALSE of each row at once (the table form of `binascii.crc_hqx`)."""
    crc = np.full(len(rows), 0xFFFF, dtype=np.uint32)
    for column in rows.T.astype(np.uint32):
        crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[((crc >> 8) ^ column) & 0xFF]
    return crc


def crc_passing_insertions(frame: bytes) -> list[tuple[int, int]]:
    """Every (position, byte) whose insertion turns `frame`'s first 17 bytes into another
    CRC-valid frame (not `frame` itself: re-inserting its last byte at the end is a no-op).

    What one insertion in 18,000 does by chance, found on purpose: the decoder, starting at
    the frame's sync, then sees a CRC-valid frame made of shifted real bytes.
    """
    n = wire.DATA_FRAME_BYTES
    positions = np.arange(2, n)  # keep the sync; inserting after the frame changes nothing
    views = np.empty((len(positions), 256, n), dtype=np.uint8)
    raw = np.frombuffer(frame, dtype=np.uint8)
    for i, p in enumerate(positions):
        views[i, :, :p] = raw[:p]
        views[i, :, p] = np.arange(256)
        views[i, :, p + 1 :] = raw[p : n - 1]
    flat = views.reshape(-1, n)
    crc = flat[:, n - 2].astype(np.uint32) | flat[:, n - 1].astype(np.uint32) << 8
    header_ok = (flat[:, 2] == 12) & (flat[:, 3] == wire.TYPE_DATA)
    ok = header_ok & (crc16_rows(flat[:, 2 : n - 2]) == crc) & (flat != raw).any(axis=1)
    return [(int(positions[k // 256]), int(k % 256)) for k in np.flatnonzero(ok)]


RESERVED = wire.STATUS_RESERVED


def status_after(frame: bytes, p: int, byte: int) -> int:
    """The STATUS byte the decoder reads after `byte` is inserted at `p`."""
    return (frame[:p] + bytes([byte]) + frame[p:])[14]


class FuzzedLine(Line):
    """Damages one frame in `every`: a slipped (lost) byte, an inserted byte (a CRC-passing one
    whenever one exists; every other time one whose STATUS is a defined one, which only the
    driver's checks can catch), a duplicated run of 1-4 bytes, or the whole frame twice."""

    def __init__(self, seed: int, every: int) -> None:
        super().__init__()
        self.rng = np.random.default_rng(seed)
        self.every = every
        self.kinds: dict[str, int] = dict.fromkeys(("slip", "insert", "repeat", "twice"), 0)
        self.forged_frames: list[wire.DataFrame] = []  # CRC-valid windows over shifted bytes

    def __call__(self, index: int, frame: bytes) -> bytes:
        self.truth[parse(frame).seq] = parse(frame)
        rng = self.rng
        if rng.integers(self.every):
            return frame
        kind = ("slip", "insert", "repeat", "twice")[int(rng.integers(4))]
        self.kinds[kind] += 1
        p = int(rng.integers(len(frame)))
        if kind == "slip":
            return frame[:p] + frame[p + 1 :]
        if kind == "repeat":
            return frame[: p + int(rng.integers(1, 5))] + frame[p:]
        if kind == "twice":
            return frame + frame
        forgeries = crc_passing_insertions(frame)
        defined = [(p, b) for p, b in forgeries if not status_after(frame, p, b) & RESERVED]
        if defined and rng.integers(2):
            forgeries = defined
        if forgeries:
            p, byte = forgeries[int(rng.integers(len(forgeries)))]
            damaged = frame[:p] + bytes([byte]) + frame[p:]
            self.forged_frames.append(parse(damaged))
            return damaged
        return frame[:p] + bytes([int(rng.integers(256))]) + frame[p:]


def test_fuzzed_stream_never_yields_a_wrong_sample_and_the_counters_add_up(
    session: SimulatedSession,
) -> None:
    core, url = session.goniometer_url(chunk_s=0.05)  # 50 frames a read: a fast test
    line = FuzzedLine(seed=7, every=6)
    core.tamper = line
    n = 30_000  # 30 s at 1 kHz: SEQ does not wrap, so SEQ alone names the frame
    got: list[AngleSample] = []
    with driver(core, url) as g:
        g.start()
        while core.sent < n:
            got += g.read_available(timeout_s=1.0)
        g.stop()
        got += g.read_available(timeout_s=1.0) if g.health.samples > len(got) else []
        h = g.health
    wrong = [f for f in line.forged_frames if f != line.truth.get(f.seq)]
    assert len(wrong) > 40  # the fuzzer really made frames that pass the CRC and lie
    assert len([f for f in wrong if not f.status & RESERVED]) > 10  # past the STATUS rule
    assert_true_to_the_line(got, line)
    assert [s.seq for s in got] == sorted({s.seq for s in got})  # in order, none twice
    assert_counters_add_up(h, core.sent)
    assert h.rejected >= len(wrong)
    assert h.duplicates >= line.kinds["twice"] > 0
    assert h.samples > 0.7 * n  # a damaged frame costs itself, not a lock-out


# -- real discontinuities are taken up, not locked out -------------------------------------------


def test_an_adapter_restart_is_taken_up_after_a_short_consistent_run(
    session: SimulatedSession,
) -> None:
    core, url = session.goniometer_url(streaming_at_power_on=True, first_seq=40)
    with driver(core, url) as g:
        g.start()
        before = stream(g, 500)
        before += g.read_available(timeout_s=1.0) if core.sent > len(before) else []
        sent_before = core.sent
        off_ns = 200_000_000
        core.clock.t_ns += off_ns  # 200 ms without power
        core.power_cycle(core.clock.t_ns * 1e-9)  # SEQ from 40 again, the clock from 0
        after = stream(g, 1000)
        g.stop()
        h = g.health
    assert sent_before == len(before) and core.power_cycles == 1
    times = [s.device_time_s for s in before + after]
    assert all(b > a for a, b in itertools.pairwise(times))  # not back to 0 with the adapter
    across = after[0].device_time_s - before[-1].device_time_s
    assert across == pytest.approx(off_ns * 1e-9, abs=0.02)  # placed by the host clock
    seqs = [s.seq for s in after]
    assert seqs == list(range(40, 40 + len(after)))  # every frame since the restart, in order
    assert h.samples == core.sent  # the frames held to confirm the new run were delivered
    assert h.restarts == 1 and h.rejected == 0


def test_a_genuine_jump_in_angle_is_taken_up_after_a_short_consistent_run() -> None:
    # The sensor is re-seated at true time 0.3 s: the angle steps by 90 deg. No single frame
    # is trusted with it, but a run of frames that agree with each other is the new truth.
    def angle_at(t: npt.NDArray[np.float64]) -> Any:
        return np.where(t >= 0.3, 90.0, 0.0)

    core = gs.GoniometerSimCore(gs.SimGoniometerConfig(), angle_at=angle_at)
    url = gs.register(core, "angle-jump")
    with driver(core, url) as g:
        g.start()
        got = stream(g, 1000)
        g.stop()
        h = g.health
    assert h.samples == core.sent and h.drops == h.rejected == h.restarts == 0
    assert [s.seq for s in got] == list(range(len(got)))
    assert got[0].angle_deg[0] == pytest.approx(0, abs=2) and got[-1].angle_deg[0] > 80
