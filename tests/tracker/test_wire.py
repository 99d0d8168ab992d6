"""The fast TRANSFORM encoder is byte-identical to the codec, and matches the golden vectors."""

from __future__ import annotations

import numpy as np
import pytest

from protocols.igtl.codec import Message, TransformBody, decode_message, encode_message
from tracker_server.wire import TransformEncoder

STAMP = 1700000000.5


def _matrix() -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    m[:3, 3] = (10.5, -20.25, 300.0)
    return m


@pytest.mark.parametrize("name", ["StylusToTracker", "StylusTipToReference", "A"])
@pytest.mark.parametrize(("status", "valid"), [("OK", True), ("OUT_OF_VIEW", False), ("MISSING", False)])
def test_identical_to_codec(name: str, status: str, valid: bool) -> None:
    matrix = _matrix() if valid else np.eye(4)
    encoder = TransformEncoder(name)
    content = encoder.content(matrix)
    assert encoder.v1(content, STAMP) == encode_message(
        Message("TRANSFORM", name, TransformBody(matrix), STAMP)
    )
    metadata = {"TransformStatus": status, "TransformValid": "1" if valid else "0"}
    expected = encode_message(
        Message("TRANSFORM", name, TransformBody(matrix), STAMP, metadata, header_version=2)
    )
    data = encoder.v2(content, STAMP, status, valid)
    assert data == expected
    decoded = decode_message(data)
    assert decoded.metadata == metadata
    np.testing.assert_allclose(decoded.body.matrix, matrix, atol=1e-5)


def test_golden_vectors_from_the_reference_library() -> None:
    """openigtlink-plus.md §1.9 (made with the OpenIGTLink C++ library)."""
    matrix = np.eye(4)
    matrix[:3, 3] = (10.5, -20.25, 300.0)
    v1 = TransformEncoder("StylusToTracker").v1(TransformEncoder.content(matrix), STAMP)
    header = (
        "0001 5452414e53464f524d000000 5374796c7573546f547261636b6572 0000000000 6553f10080000000 "
        "0000000000000030 0169ecc2d6bf80e8"
    )
    body = "3f800000 00000000 00000000 00000000 3f800000 00000000 00000000 00000000 3f800000 41280000 c1a20000 43960000"
    assert v1.hex() == (header + body).replace(" ", "")
    encoder = TransformEncoder("StylusTipToReference")
    v2 = encoder.v2(encoder.content(matrix), STAMP, "OK", True)
    assert len(v2) == 168
    assert v2[42:58].hex() == "000000000000006e" + "1372adc551ec0cbe"
