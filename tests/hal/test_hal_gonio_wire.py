"""Property tests of the goniometer stream decoder (hypothesis)."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from hal import gonio_wire as wire

data_frames = st.builds(
    wire.DataFrame,
    seq=st.integers(0, 0xFFFF),
    t_us=st.integers(0, 0xFFFFFFFF),
    ch0=st.integers(-32768, 32767),
    ch1=st.integers(-32768, 32767),
    status=st.integers(0, 0xFF & ~wire.STATUS_RESERVED),  # the protocol's bits; the rest are 0
)


def encode(f: wire.DataFrame) -> bytes:
    return wire.encode_data(f.seq, f.t_us, f.ch0, f.ch1, f.status)


def test_crc_is_ccitt_false() -> None:
    assert wire.crc16(b"123456789") == 0x29B1  # the catalogue check value of CRC-16/CCITT-FALSE
    assert len(encode(wire.DataFrame(1, 2, 3, 4, 5))) == wire.DATA_FRAME_BYTES == 17


@settings(max_examples=200, deadline=None)
@given(chunks=st.lists(st.binary(max_size=300), max_size=20))
def test_arbitrary_bytes_never_crash_and_memory_stays_bounded(chunks: list[bytes]) -> None:
    dec = wire.StreamDecoder()
    for chunk in chunks:
        dec.feed(chunk)
        # At most one incomplete frame is kept between feeds.
        assert dec.pending_bytes <= wire.OVERHEAD + wire.MAX_LEN


@settings(max_examples=200, deadline=None)
@given(
    before=st.binary(max_size=100),
    frames=st.lists(data_frames, min_size=1, max_size=5),
    between=st.lists(st.binary(max_size=40), min_size=5, max_size=5),
    cut=st.integers(0, 1000),
)
def test_every_valid_frame_among_random_bytes_is_found(
    before: bytes, frames: list[wire.DataFrame], between: list[bytes], cut: int
) -> None:
    stream = before + b"".join(encode(f) + gap for f, gap in zip(frames, between, strict=False))
    # A false start in the garbage just before the last frame may claim more bytes than are left;
    # a live stream goes on, so the frame is found once a few more bytes (one longest frame) arrive.
    stream += bytes(wire.OVERHEAD + wire.MAX_LEN)
    cut %= len(stream) + 1  # split anywhere: frames straddling feeds must still be found
    dec = wire.StreamDecoder()
    found = dec.feed(stream[:cut]) + dec.feed(stream[cut:])
    found_data = [m for m in found if isinstance(m, wire.DataFrame)]
    # Random bytes may by chance contain a valid frame too, so `frames` is a subsequence.
    it = iter(found_data)
    assert all(any(f == g for g in it) for f in frames)


@settings(max_examples=100, deadline=None)
@given(frame=data_frames, reserved=st.integers(1, 0xFF).map(lambda b: b & wire.STATUS_RESERVED))
def test_a_data_frame_with_reserved_status_bits_is_refused_and_counted(
    frame: wire.DataFrame, reserved: int
) -> None:
    if not reserved:
        return  # hypothesis drew only defined bits: nothing reserved to set
    bad = wire.DataFrame(frame.seq, frame.t_us, frame.ch0, frame.ch1, frame.status | reserved)
    dec = wire.StreamDecoder()
    assert dec.feed(encode(bad) + encode(frame)) == [frame]  # the next frame is still found
    assert dec.rejected_status == 1 and dec.data_frames == 2 and dec.crc_errors == 0


def test_a_refused_frame_is_rescanned_so_a_real_frame_inside_it_is_found() -> None:
    # A CRC-valid "outer" frame whose last 11 bytes are the first 11 of a real frame, as a
    # window over shifted bytes can be: the real frame's T_US top byte and CH0 low byte are
    # chosen to be the outer frame's CRC, and the outer STATUS (T_US byte 2) is a defined one.
    k = 6  # where the real frame starts inside the outer one
    t_low = 0x053344
    head = encode(wire.DataFrame(8, t_low, 0, -11, 0))[: wire.DATA_FRAME_BYTES - k - 2]
    outer_head = wire.SYNC + bytes((12, wire.TYPE_DATA)) + bytes(k - 4) + head
    crc = wire.crc16(outer_head[2:])
    inner_frame = wire.DataFrame(8, t_low | (crc & 0xFF) << 24, crc >> 8, -11, 0)
    inner = encode(inner_frame)
    outer = outer_head + crc.to_bytes(2, "little")
    assert outer[k:] == inner[: wire.DATA_FRAME_BYTES - k]
    stream = outer + inner[wire.DATA_FRAME_BYTES - k :]

    trusting = wire.StreamDecoder()
    found = trusting.feed(stream)
    assert len(found) == 1 and found[0] != inner_frame  # taken whole, it hides the real frame

    def accept(msg: wire.Message) -> bool:
        return not (isinstance(msg, wire.DataFrame) and msg.seq == 0)  # the outer frame's SEQ

    checking = wire.StreamDecoder()
    assert checking.feed(stream, accept) == [inner_frame]
    assert checking.refused == 1 and checking.data_frames == 2


def test_resync_drops_one_byte_and_finds_the_frame_inside_a_false_start() -> None:
    good = encode(wire.DataFrame(7, 1000, 10, -10, 0))
    # A false sync whose LEN is plausible swallows the real frame's first bytes.
    false_start = wire.SYNC + bytes([good[2], wire.TYPE_DATA])
    dec = wire.StreamDecoder()
    found = dec.feed(false_start + good)
    assert found == [wire.DataFrame(7, 1000, 10, -10, 0)]
    assert dec.crc_errors == 1 and dec.resyncs >= 1


def test_commands_round_trip() -> None:
    dec = wire.StreamDecoder()
    msgs = dec.feed(
        wire.encode_cmd(wire.CMD_SET_RATE, 9, 1000)
        + wire.encode_ack(wire.CMD_SET_RATE, 9, wire.RESULT_OK, 1000)
        + wire.encode_info(9, 1000, "SN-1", "fw-2")
    )
    assert msgs == [
        wire.CmdFrame(wire.CMD_SET_RATE, 9, 1000),
        wire.AckFrame(wire.CMD_SET_RATE, 9, wire.RESULT_OK, 1000),
        wire.InfoFrame(9, wire.PROTOCOL_VERSION, 1000, "SN-1", "fw-2"),
    ]


def test_the_example_in_docs_protocols_md() -> None:
    example = "A5 5A 0C 01 01 00 02 00 00 00 03 00 FC FF 00 BE 40"
    assert encode(wire.DataFrame(1, 2, 3, -4, 0)) == bytes.fromhex(example)
