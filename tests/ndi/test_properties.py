"""Property tests: encode→parse round trips, stream framing independent of chunking, corrupt input."""

from __future__ import annotations

import contextlib
import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from protocols.ndi import (
    BinaryReply,
    HandleStatus,
    NdiProtocolError,
    ReplyFramer,
    ToolTransform,
    TrackingReply,
    build_command,
    encode_bx,
    encode_phsr,
    encode_tx,
    frame_reply,
    parse_bx,
    parse_command,
    parse_phsr,
    parse_reply,
    parse_tx,
)


def _quantised(scale: int, limit: int) -> st.SearchStrategy[float]:
    return st.integers(-limit, limit).map(lambda n: n / scale)


def _f32(x: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


@st.composite
def tool_transforms(draw: st.DrawFn, handle: int) -> ToolTransform:
    status = draw(st.sampled_from(list(HandleStatus)))
    port = draw(st.integers(0, 0xFFFFFFFF))
    frame = draw(st.integers(0, 0xFFFFFFFF))
    if status is HandleStatus.DISABLED:
        return ToolTransform(handle, status)
    if status is HandleStatus.MISSING:
        return ToolTransform(handle, status, port_status=port, frame=frame)
    q = tuple(draw(_quantised(10000, 99999)) for _ in range(4))
    t = tuple(draw(_quantised(100, 999999)) for _ in range(3))
    e = draw(_quantised(10000, 99999).map(abs))
    return ToolTransform(handle, status, q, t, e, port, frame)  # type: ignore[arg-type]


@st.composite
def tracking_replies(draw: st.DrawFn) -> TrackingReply:
    handles = draw(st.lists(st.integers(1, 0xFF), max_size=8, unique=True))
    tools = tuple(draw(tool_transforms(h)) for h in handles)
    return TrackingReply(tools, draw(st.integers(0, 0xFFFF)))


@given(tracking_replies())
def test_tx_round_trip(reply: TrackingReply) -> None:
    assert parse_tx(encode_tx(reply)) == reply


@given(tracking_replies())
def test_bx_round_trip(reply: TrackingReply) -> None:
    parsed = parse_bx(encode_bx(reply))
    assert len(parsed.tools) == len(reply.tools) and parsed.system_status == reply.system_status
    for got, want in zip(parsed.tools, reply.tools, strict=True):
        if want.status is HandleStatus.DISABLED:
            assert got == want
            continue
        assert (got.handle, got.status, got.port_status, got.frame) == (
            want.handle,
            want.status,
            want.port_status,
            want.frame,
        )
        if want.status is HandleStatus.VALID:
            assert want.quaternion and want.translation and want.error is not None
            assert got.quaternion == tuple(_f32(v) for v in want.quaternion)
            assert got.translation == tuple(_f32(v) for v in want.translation)
            assert got.error == _f32(want.error)


@given(st.lists(st.tuples(st.integers(0, 0xFF), st.integers(0, 0xFFF)), max_size=20))
def test_phsr_round_trip(entries: list[tuple[int, int]]) -> None:
    assert parse_phsr(encode_phsr(entries)) == entries


@given(
    st.sampled_from(["INIT", "PHSR", "PINIT", "TX", "BX", "PVWR", "COMM"]),
    st.text(alphabet="0123456789ABCDEFabcdef*", max_size=140),
    st.booleans(),
)
def test_command_round_trip(name: str, params: str, with_crc: bool) -> None:
    parsed = parse_command(build_command(name, params, with_crc=with_crc))
    assert (parsed.name, parsed.params) == (name, params)
    assert parsed.crc_ok is (True if with_crc else None)


def _stream_replies() -> st.SearchStrategy[list[bytes]]:
    ascii_reply = st.text(alphabet="0123456789ABCDEFOKYRST+-\n", min_size=1, max_size=60).map(frame_reply)
    bx_reply = tracking_replies().map(encode_bx)
    return st.lists(st.one_of(ascii_reply, bx_reply), max_size=6)


@settings(max_examples=200)
@given(_stream_replies(), st.lists(st.integers(0, 2000), max_size=10))
def test_framer_split_invariance(replies: list[bytes], cuts: list[int]) -> None:
    stream = b"".join(replies)
    points = sorted({min(c, len(stream)) for c in cuts})
    chunks = [stream[a:b] for a, b in zip([0, *points], [*points, len(stream)], strict=True)]
    framer = ReplyFramer()
    split_frames = [f for chunk in chunks for f in framer.feed(chunk)]
    assert split_frames == replies
    assert ReplyFramer().feed(stream) == replies
    for frame in split_frames:
        parse_reply(frame)


@settings(max_examples=100)
@given(st.binary(max_size=300), _stream_replies(), st.lists(st.integers(0, 2000), max_size=6))
def test_framer_garbage_only_raises_protocol_errors(
    garbage: bytes, replies: list[bytes], cuts: list[int]
) -> None:
    stream = garbage + b"\r" + b"".join(replies)
    unsplit = ReplyFramer().feed(stream)
    framer = ReplyFramer()
    points = sorted({min(c, len(stream)) for c in cuts})
    split = [
        f for a, b in zip([0, *points], [*points, len(stream)], strict=True) for f in framer.feed(stream[a:b])
    ]
    assert split == unsplit
    for frame in unsplit:
        with contextlib.suppress(NdiProtocolError):
            parse_reply(frame)


@given(st.binary(max_size=200))
def test_parsers_raise_only_protocol_errors(data: bytes) -> None:
    for parse in (parse_reply, parse_bx, parse_tx, parse_command):
        with contextlib.suppress(NdiProtocolError):
            parse(data)  # type: ignore[operator]


def test_framer_resynchronises_after_corrupt_binary_header() -> None:
    good = encode_bx(TrackingReply((ToolTransform(1, HandleStatus.MISSING, port_status=0x31, frame=5),)))
    corrupt = bytearray(good)
    corrupt[4] ^= 0xFF  # header CRC wrong: its length cannot be trusted
    framer = ReplyFramer()
    frames = framer.feed(bytes(corrupt) + b"\r" + frame_reply("OKAY") + good)
    assert frames[-2:] == [frame_reply("OKAY"), good]
    assert isinstance(parse_reply(frames[-1]), BinaryReply)
    assert framer.discarded >= 1
