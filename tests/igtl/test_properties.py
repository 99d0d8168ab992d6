"""Property tests: every body type round-trips (v1 and v2); bad input raises only IgtlError."""

from __future__ import annotations

import contextlib
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from protocols.igtl import (
    CommandBody,
    IgtlError,
    Message,
    MessageDecoder,
    PointBody,
    PointElement,
    PolyDataAttribute,
    PolyDataBody,
    QueryBody,
    RawBody,
    StatusBody,
    StringBody,
    TransformBody,
    decode_message,
    encode_message,
)
from protocols.igtl.codec import decode_body, decode_header

pytestmark = pytest.mark.timeout(60)
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Text without NUL and without surrogates (which have no UTF-8 form).
_chars = st.characters(blacklist_categories=["Cs"], blacklist_characters="\x00")
text = st.text(_chars, max_size=40)
ascii_text = st.text(st.characters(min_codepoint=1, max_codepoint=127), max_size=40)


def fitting(max_bytes: int, min_size: int = 0) -> st.SearchStrategy[str]:
    return st.text(_chars, min_size=min_size, max_size=max_bytes).filter(
        lambda s: len(s.encode()) <= max_bytes
    )


float32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
# k / 2^20 seconds is exact both as float64 and as 32.32 fixed point.
timestamps = st.integers(0, (1 << 52) - 1).map(lambda k: k / 2**20)


@st.composite
def matrices(draw: st.DrawFn) -> np.ndarray:
    m = np.eye(4)
    m[:3, :] = np.array(draw(st.lists(float32, min_size=12, max_size=12)), dtype=np.float64).reshape(3, 4)
    return m


point_elements = st.builds(
    PointElement,
    name=fitting(64),
    position=st.tuples(float32, float32, float32),
    group=fitting(32),
    rgba=st.tuples(*[st.integers(0, 255)] * 4),
    diameter=float32,
    owner=fitting(20),
)


@st.composite
def polydata(draw: st.DrawFn) -> PolyDataBody:
    npoints = draw(st.integers(0, 12))
    points = np.array(
        draw(st.lists(st.tuples(float32, float32, float32), min_size=npoints, max_size=npoints))
    )
    points = points.reshape(npoints, 3)

    def cells() -> st.SearchStrategy[tuple[tuple[int, ...], ...]]:
        if npoints == 0:
            return st.just(())
        cell = st.lists(st.integers(0, npoints - 1), min_size=1, max_size=5).map(tuple)
        return st.lists(cell, max_size=4).map(tuple)

    attributes = []
    names = draw(st.lists(fitting(12, min_size=1), max_size=3, unique=True))
    for name in names:
        type_code = draw(st.sampled_from([0x00, 0x01, 0x02, 0x03, 0x04, 0x10, 0x11, 0x12, 0x13, 0x14]))
        ncomp = {0x01: 3, 0x02: 3, 0x03: 9, 0x04: 4}.get(type_code & 0x0F) or draw(st.integers(1, 4))
        n = draw(st.integers(0, 6))
        values = draw(st.lists(float32, min_size=n * ncomp, max_size=n * ncomp))
        attributes.append(PolyDataAttribute(type_code, name, np.array(values).reshape(n, ncomp)))
    return PolyDataBody(points, draw(cells()), draw(cells()), draw(cells()), draw(cells()), tuple(attributes))


@st.composite
def strings(draw: st.DrawFn) -> StringBody:
    encoding = draw(st.sampled_from([3, 106, 4]))
    if encoding == 3:
        return StringBody(draw(ascii_text), 3)
    if encoding == 4:
        return StringBody(draw(st.text(st.characters(min_codepoint=1, max_codepoint=255), max_size=40)), 4)
    return StringBody(draw(text), 106)


@st.composite
def commands(draw: st.DrawFn) -> CommandBody:
    encoding = draw(st.sampled_from([3, 106]))
    body_text = draw(ascii_text if encoding == 3 else text)
    return CommandBody(draw(st.integers(0, 2**32 - 1)), draw(fitting(128)), body_text, encoding)


unknown_types = st.sampled_from(["POSITION", "IMAGE", "TDATA", "RTS_TDATA", "RTS_TRANS", "CAPABILITY", "X"])

bodies = st.one_of(
    st.tuples(st.just("TRANSFORM"), matrices().map(TransformBody)),
    st.tuples(
        st.just("STATUS"),
        st.builds(StatusBody, st.integers(0, 65535), st.integers(-(2**63), 2**63 - 1), fitting(20), text),
    ),
    st.tuples(st.just("STRING"), strings()),
    st.tuples(st.just("POINT"), st.lists(point_elements, max_size=4).map(lambda p: PointBody(tuple(p)))),
    st.tuples(st.just("POLYDATA"), polydata()),
    st.tuples(st.sampled_from(["COMMAND", "RTS_COMMAND"]), commands()),
    st.tuples(
        st.sampled_from(["GET_STATUS", "GET_TRANS", "STP_TDATA", "GET_POLYDATA"]), st.just(QueryBody())
    ),
    st.tuples(unknown_types, st.binary(min_size=1, max_size=64).map(RawBody)),
)

metadata = st.dictionaries(fitting(20, min_size=1), text, max_size=5)


@st.composite
def messages(draw: st.DrawFn) -> Message:
    type_name, body = draw(bodies)
    version = draw(st.sampled_from([1, 2]))
    return Message(
        type_name,
        draw(fitting(20)),
        body,
        draw(timestamps),
        draw(metadata) if version == 2 else {},
        version,
        draw(st.integers(0, 2**32 - 1)) if version == 2 else 0,
    )


@FAST
@given(messages())
def test_every_body_round_trips(msg: Message) -> None:
    data = encode_message(msg)
    assert decode_message(data) == msg
    assert encode_message(decode_message(data)) == data


@FAST
@given(st.lists(messages(), min_size=1, max_size=5), st.integers(1, 97))
def test_stream_decoder_any_chunking(batch: list[Message], chunk: int) -> None:
    data = b"".join(encode_message(m) for m in batch)
    decoder = MessageDecoder()
    out: list[Message] = []
    for start in range(0, len(data), chunk):
        out.extend(decoder.feed(data[start : start + chunk]))
    assert out == batch
    assert decoder.pending_bytes == 0 and decoder.crc_errors == 0


@FAST
@given(messages())
def test_v1_drops_metadata_and_v2_keeps_it(msg: Message) -> None:
    v1 = decode_message(
        encode_message(Message(msg.type, msg.device_name, msg.body, msg.timestamp, {"K": "v"}, 1))
    )
    assert v1.metadata == {} and v1.header_version == 1
    v2 = decode_message(
        encode_message(Message(msg.type, msg.device_name, msg.body, msg.timestamp, {"K": "ü"}, 2))
    )
    assert v2.metadata == {"K": "ü"} and v2.header_version == 2


@FAST
@given(st.binary(max_size=300))
def test_random_bytes_raise_only_igtl_error(data: bytes) -> None:
    decoder = MessageDecoder()
    with contextlib.suppress(IgtlError):
        decoder.feed(data)
    with contextlib.suppress(IgtlError):
        decode_message(data)


@FAST
@given(messages(), st.data())
def test_truncated_message_waits_without_error(msg: Message, data: st.DataObject) -> None:
    wire = encode_message(msg)
    cut = data.draw(st.integers(0, len(wire) - 1))
    decoder = MessageDecoder()
    assert decoder.feed(wire[:cut]) == []
    assert decoder.error is None
    assert decoder.feed(wire[cut:]) == [msg]
    with pytest.raises(IgtlError):
        decode_message(wire[:cut])


@FAST
@given(messages(), st.data())
def test_bit_flips_raise_only_igtl_error(msg: Message, data: st.DataObject) -> None:
    wire = bytearray(encode_message(msg))
    for _ in range(data.draw(st.integers(1, 4))):
        position = data.draw(st.integers(0, len(wire) - 1))
        wire[position] ^= 1 << data.draw(st.integers(0, 7))
    for check_crc in (True, False):  # without the CRC check the content parsers see the damage
        decoder = MessageDecoder(check_crc=check_crc)
        with contextlib.suppress(IgtlError):
            decoder.feed(bytes(wire))
        with contextlib.suppress(IgtlError):
            decode_message(bytes(wire), check_crc=check_crc)


@FAST
@given(messages(), st.data())
def test_body_flips_with_crc_are_counted_not_raised(msg: Message, data: st.DataObject) -> None:
    wire = bytearray(encode_message(msg))
    if len(wire) == 58:
        return
    position = data.draw(st.integers(58, len(wire) - 1))
    wire[position] ^= 0x10
    decoder = MessageDecoder()
    assert decoder.feed(bytes(wire) + encode_message(msg)) == [msg]
    assert decoder.crc_errors == 1


@FAST
@given(bodies, st.binary(min_size=0, max_size=200))
def test_garbage_content_raises_only_igtl_error(type_and_body: tuple[str, object], garbage: bytes) -> None:
    type_name = type_and_body[0]
    for version in (1, 2):
        header = decode_header(
            struct.pack(">H12s20sQQQ", version, type_name.encode(), b"dev", 0, len(garbage), 0)
        )
        with contextlib.suppress(IgtlError):
            decode_body(header, garbage, check_crc=False)


def test_oversized_body_rejected_at_header() -> None:
    header = struct.pack(">H12s20sQQQ", 1, b"TRANSFORM", b"x", 0, 2 * 1024**3, 0)
    decoder = MessageDecoder()
    with pytest.raises(IgtlError, match="exceeds"):
        decoder.feed(header)
    with pytest.raises(IgtlError):
        decoder.feed(b"")  # the stream stays failed
    assert MessageDecoder(max_body_size=10).max_body_size == 10
    small = MessageDecoder(max_body_size=10)
    with pytest.raises(IgtlError):
        small.feed(struct.pack(">H12s20sQQQ", 1, b"STRING", b"x", 0, 11, 0))


def test_messages_before_a_bad_header_are_delivered_first() -> None:
    good = encode_message(Message("STRING", "a", StringBody("hi")))
    bad = struct.pack(">H12s20sQQQ", 7, b"STRING", b"x", 0, 0, 0)
    decoder = MessageDecoder()
    assert [m.device_name for m in decoder.feed(good + bad)] == ["a"]
    assert decoder.error is not None
    with pytest.raises(IgtlError, match="version 7"):
        decoder.feed(good)


@pytest.mark.parametrize(
    "make",
    [
        lambda: TransformBody(np.full((4, 4), np.nan)),
        lambda: TransformBody(np.eye(3)),
        lambda: TransformBody(np.diag([1e39, 1.0, 1.0, 1.0])),
        lambda: PointElement("p", (1e300, 2.0, 3.0)),
        lambda: PolyDataBody(np.full((2, 3), 1e40)),
        lambda: TransformBody(np.ones((4, 4))),
        lambda: TransformBody("abc"),  # type: ignore[arg-type]
        lambda: StatusBody(70000),
        lambda: StatusBody(1, 2**63),
        lambda: StatusBody(1, 0, "x" * 21),
        lambda: StringBody("é", 3),
        lambda: StringBody("x", 9999),
        lambda: StringBody("x" * 70000),
        lambda: StringBody("\ud800", 106),
        lambda: PointElement("p", (1.0, 2.0)),  # type: ignore[arg-type]
        lambda: PointElement("p", (1.0, 2.0, float("inf"))),
        lambda: PointElement("p" * 65, (1.0, 2.0, 3.0)),
        lambda: PointElement("p", (1.0, 2.0, 3.0), rgba=(0, 0, 0, 256)),
        lambda: PolyDataBody(np.zeros((3, 2))),
        lambda: PolyDataBody(np.zeros((3, 3)), polygons=((0, 1, 3),)),
        lambda: PolyDataBody(np.zeros((3, 3)), lines=((),)),
        lambda: PolyDataAttribute(0x01, "n", np.zeros((3, 2))),
        lambda: PolyDataAttribute(0x07, "n", np.zeros(3)),
        lambda: PolyDataAttribute(0x00, "", np.zeros(3)),
        lambda: CommandBody(-1, "x", ""),
        lambda: CommandBody(1, "x" * 129, ""),
        lambda: Message("TRANSFORM", "x", StringBody("a")),
        lambda: Message("THIS_IS_TOO_LONG", "x", RawBody(b"")),
        lambda: Message("", "x", RawBody(b"")),
        lambda: Message("STRING", "a\x00b", StringBody("a")),
        lambda: Message("STRING", "a", StringBody("a"), timestamp=-1.0),
        lambda: Message("STRING", "a", StringBody("a"), timestamp=float("nan")),
        lambda: Message("STRING", "a", StringBody("a"), header_version=3),
        lambda: Message("STRING", "a", StringBody("a"), metadata={"k": 1}),  # type: ignore[dict-item]
        lambda: Message("STRING", "a", StringBody("a"), metadata={"": "v"}),
        lambda: Message("GET_STATUS", "a", StringBody("a")),
        lambda: encode_message(
            Message("STRING", "a", StringBody("a"), metadata={"k": "v" * 70000}, header_version=2)
        ),
    ],
)
def test_bad_values_raise_igtl_error(make) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(IgtlError):
        make()


def test_bodies_are_immutable() -> None:
    body = TransformBody(np.eye(4))
    with pytest.raises(ValueError):
        body.matrix[0, 0] = 5.0
    source = np.eye(4)
    body = TransformBody(source)
    source[0, 3] = 9.0
    assert body.matrix[0, 3] == 0.0


def test_long_device_name_cut_and_carried_in_metadata_at_v2() -> None:
    name = "StylusTipToReferenceLonger"
    v2 = decode_message(
        encode_message(Message("TRANSFORM", name, TransformBody(np.eye(4)), header_version=2))
    )
    assert v2.device_name == name[:20] and v2.metadata == {"IGTL_DEVICE_NAME": name}
    v1 = decode_message(encode_message(Message("TRANSFORM", name, TransformBody(np.eye(4)))))
    assert v1.device_name == name[:20] and v1.metadata == {}


def test_v2_without_index_count_is_accepted() -> None:
    """A peer that omits INDEX_COUNT (META_HEADER_SIZE 0) still decodes."""
    from protocols.igtl import crc64

    body = struct.pack(">HHII", 12, 0, 0, 0) + struct.pack(">HH", 3, 2) + b"hi"
    header = struct.pack(">H12s20sQQQ", 2, b"STRING", b"s", 0, len(body), crc64(body))
    msg = decode_message(header + body)
    assert msg.body == StringBody("hi") and msg.metadata == {}


def test_large_polydata_round_trip_is_fast() -> None:
    """A 500k-face mesh fits the default size limit and round-trips."""
    import time

    rng = np.random.default_rng(1)
    points = rng.normal(size=(250_000, 3)).astype(np.float32).astype(np.float64)
    faces = rng.integers(0, 250_000, size=(500_000, 3))
    body = PolyDataBody(points, polygons=faces)  # type: ignore[arg-type]  # an (n, 3) int array is accepted
    start = time.perf_counter()
    wire = encode_message(Message("POLYDATA", "Model", body))
    decoder = MessageDecoder()
    (decoded,) = decoder.feed(wire)
    elapsed = time.perf_counter() - start
    assert decoded.body == body
    assert len(wire) < decoder.max_body_size
    assert elapsed < 20.0
    assert isinstance(decoded.body, PolyDataBody)
    assert decoded.body.polygons[-1] == tuple(faces[-1].tolist())


@settings(max_examples=300, deadline=None)
@given(
    st.sampled_from(["STRING", "TRANSFORM", "STATUS", "COMMAND", "POINT", "POLYDATA", "GET_STATUS", "IMAGE"]),
    st.sampled_from([0, 11, 12, 13, 20]),
    st.sampled_from([0, 1, 2, 3, 9, 10, 11, 18, 26]),
    st.sampled_from([0, 1, 2, 7, 16, 40]),
    st.binary(max_size=80),
)
@example("STRING", 12, 1, 0, b"\x00\x03\x00\x02hi")
def test_v2_framing_fields_fuzzed(
    type_name: str, ext_size: int, meta_header: int, meta_size: int, rest: bytes
) -> None:
    """Small, inconsistent ext-header sizes (the likely bugs) raise IgtlError only."""
    from protocols.igtl import crc64

    body = struct.pack(">HHII", ext_size, meta_header, meta_size, 0) + rest
    wire = struct.pack(">H12s20sQQQ", 2, type_name.encode(), b"d", 0, len(body), crc64(body)) + body
    with contextlib.suppress(IgtlError):
        decode_message(wire)
    decoder = MessageDecoder()
    decoder.feed(wire)
    assert decoder.messages_decoded + decoder.body_errors == 1
