"""The real goniometer driver against the simulated adapter, over a pyserial URL and a pty.

One test per serial fault of the issue: each is reported as a typed error or a counter, and
`sent == delivered + counted drops` holds wherever the line keeps running. The adapter samples
the simulated participant (`sim_devices.session`), as in the joint test with the probe.
"""

from __future__ import annotations

import itertools
from typing import Any

import pytest

from hal.errors import (
    CommandError,
    DeviceDisconnectedError,
    DeviceError,
    DeviceTimeoutError,
    ProtocolError,
)
from hal.goniometer import Goniometer, GoniometerConfig
from hal.types import AngleSample
from sim_devices import gonio_sim as gs
from sim_devices.session import SimulatedSession


def sim_url(session: SimulatedSession, **kw: Any) -> tuple[gs.GoniometerSimCore, str]:
    """The adapter sampling the session's participant, as a fast `simgonio://` URL."""
    return session.goniometer_url(**kw)


def driver(core: gs.GoniometerSimCore, url: str, **kw: object) -> Goniometer:
    return Goniometer(GoniometerConfig(url, **kw), clock_ns=core.clock.now_ns)  # type: ignore[arg-type]


def stream(g: Goniometer, n: int) -> list[AngleSample]:
    out: list[AngleSample] = []
    while len(out) < n:
        out += g.read_available(timeout_s=1.0)
    return out


def test_clean_line_delivers_every_sample_in_order(session: SimulatedSession) -> None:
    core, url = sim_url(session)
    with driver(core, url) as g:
        assert g.info().serial == "SG110A-SIM-0001"
        g.start()
        samples = stream(g, 3000)
        g.stop()
        h = g.health
    assert h.samples == core.sent and h.drops == h.crc_errors == h.resyncs == 0
    seqs = [s.seq for s in samples]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    pairs = itertools.pairwise(samples)
    steps = {round((b.device_time_s - a.device_time_s) * 1e6) for a, b in pairs}
    assert steps == {1000}  # 1 kHz on the device clock


def test_fault_garbage_costs_resyncs_never_samples(session: SimulatedSession) -> None:
    core, url = sim_url(session, faults=frozenset({"garbage"}), fault_every=20)
    with driver(core, url) as g:
        g.start()
        stream(g, 2000)
        g.stop()
        h = g.health
    assert h.resyncs > 0 and h.bytes_discarded > 0
    assert h.samples == core.sent and h.drops == 0


def test_fault_drop_bytes_counts_each_lost_frame_as_a_gap(session: SimulatedSession) -> None:
    core, url = sim_url(session, faults=frozenset({"drop_bytes"}), fault_every=25)
    with driver(core, url) as g:
        g.start()
        stream(g, 2000)
        g.stop()
        h = g.health
    assert core.destroyed > 0
    assert h.drops == core.destroyed
    assert h.samples + h.drops == core.sent


def test_fault_corrupt_is_caught_by_the_crc_and_counted(session: SimulatedSession) -> None:
    core, url = sim_url(session, faults=frozenset({"corrupt"}), fault_every=25)
    with driver(core, url) as g:
        g.start()
        stream(g, 2000)
        g.stop()
        h = g.health
    assert h.crc_errors >= core.destroyed > 0
    assert h.drops == core.destroyed and h.samples + h.drops == core.sent


def test_drops_at_the_very_start_and_end_are_counted_from_the_acks(
    session: SimulatedSession,
) -> None:
    # With a fault every frame, the first and last frames are lost too: only the SEQ values
    # carried by START's and STOP's ACK can reveal them.
    core, url = sim_url(session, faults=frozenset({"drop_bytes"}), fault_every=1, first_seq=0xFFF0)
    with driver(core, url) as g:
        g.start()  # the first chunk (a few frames, all damaged) arrives with START's ACK
        g.stop()
        h = g.health
    assert h.samples == 0 and h.drops == core.sent > 0


def test_fault_wrong_baud_with_a_streaming_adapter_says_so(session: SimulatedSession) -> None:
    core, url = sim_url(session, streaming_at_power_on=True)
    with pytest.raises(ProtocolError, match="wrong baud rate"):
        driver(core, url, baudrate=115200, command_timeout_s=0.05).open()


def test_fault_wrong_baud_over_a_pty(session: SimulatedSession) -> None:
    with session.goniometer_pty() as pty:
        g = Goniometer(GoniometerConfig(pty.path, baudrate=115200, command_timeout_s=0.05))
        with pytest.raises(DeviceTimeoutError, match="baud rate 115200"):
            g.open()
        assert not g.is_open


def test_fault_unplug_raises_disconnected_and_counts_what_came(session: SimulatedSession) -> None:
    core, url = sim_url(session, faults=frozenset({"unplug"}), fault_every=500)
    with driver(core, url) as g:
        g.start()
        got = unplugged_after(g, core)
    assert len(got) == g.health.samples == core.sent == 500


def unplugged_after(g: Goniometer, core: gs.GoniometerSimCore) -> list[AngleSample]:
    """Stream until the simulated cable comes out and the driver gives up waiting for it."""
    got: list[AngleSample] = []
    with pytest.raises(DeviceDisconnectedError, match="did not come back"):
        while True:
            got += g.read_available(timeout_s=0.1)
    assert core.unplugged
    return got


@pytest.mark.parametrize("outage_s", [0.75, 70.0])  # 70 s at 1 kHz: SEQ wraps in the outage
def test_fault_unplug_replug_reconnects_and_counts_the_outage(
    session: SimulatedSession, outage_s: float
) -> None:
    core, url = sim_url(session, faults=frozenset({"unplug"}), fault_every=500)
    with driver(core, url) as g:
        g.start()
        got = unplugged_after(g, core)
        assert len(got) == 500 and g.health.reconnects == 0
        core.clock.t_ns += int(outage_s * 1e9)
        core.replug(core.clock.t_ns * 1e-9)  # same process, same driver object
        got += stream(g, 1000)
        g.stop()
        h = g.health
    assert h.reconnects == 1
    assert core.lost_unplugged == pytest.approx(outage_s * 1000, rel=0.05)
    assert h.drops == core.lost_unplugged  # every sample the outage cost is counted
    assert h.samples == len(got) == core.sent
    after = got[500]
    assert (after.seq - got[499].seq - 1) & 0xFFFF == core.lost_unplugged & 0xFFFF
    seqs = [s.seq for s in got[500:]]
    assert seqs == [(seqs[0] + k) & 0xFFFF for k in range(len(seqs))]


def test_a_different_sensor_on_replug_is_refused(session: SimulatedSession) -> None:
    core, url = sim_url(session, faults=frozenset({"unplug"}), fault_every=100)
    with driver(core, url) as g:
        g.start()
        unplugged_after(g, core)
        other = gs.GoniometerSimCore(gs.SimGoniometerConfig(serial="SG110A-SIM-0002"))
        gs.register(other, url.removeprefix("simgonio://"))
        with pytest.raises(DeviceError, match="came back as sensor SG110A-SIM-0002"):
            g.read(timeout_s=1.0)
        assert g.health.reconnects == 0


def test_pty_streams_in_real_time_and_unplug_is_detected(session: SimulatedSession) -> None:
    with session.goniometer_pty() as pty:
        core = pty.core
        g = Goniometer(GoniometerConfig(pty.path))
        with g:
            assert g.info().address.startswith("/dev/")
            g.start()
            stream(g, 200)
            pty.unplug()
            with pytest.raises(DeviceDisconnectedError, match="went away"):
                for _ in range(10_000):
                    g.read(timeout_s=1.0)
        assert g.health.drops == 0 and g.health.samples == core.sent


def test_rate_command_is_acknowledged_and_applied(session: SimulatedSession) -> None:
    core, url = sim_url(session)
    with driver(core, url, rate_hz=500) as g:
        g.start()
        a, b = stream(g, 2)[:2]
        assert g.info().settings["rate_hz"] == 500
        assert round((b.device_time_s - a.device_time_s) * 1e6) == 2000
    with pytest.raises(CommandError, match="SET_RATE"):
        driver(core, url, rate_hz=50_000).__enter__().start()


def test_device_clock_wrap_keeps_time_monotonic(session: SimulatedSession) -> None:
    core, url = sim_url(session, clock_offset_s=(2**32 - 50_000) * 1e-6)  # u32 us wraps 50 ms in
    with driver(core, url) as g:
        g.start()
        samples = stream(g, 200)
    times = [s.device_time_s for s in samples]
    assert times[-1] > 2**32 * 1e-6
    assert all(b > a for a, b in itertools.pairwise(times))


def test_connected_but_silent_times_out_clearly(session: SimulatedSession) -> None:
    core, url = sim_url(session)
    with driver(core, url) as g:
        g.start()
        core.streaming = False  # the adapter hangs: connected, acknowledged, then silent
        with pytest.raises(DeviceTimeoutError, match=r"no samples within 0\.05 s"):
            while True:
                g.read(timeout_s=0.05)
        assert g.health.timeouts == 1
