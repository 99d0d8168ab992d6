"""A real Polaris on the bench: NAVREG_HARDWARE=1 NAVREG_TRACKER_URL=serial:///dev/ttyUSB0?baud=115200."""

from __future__ import annotations

import os
import threading

import pytest

from tracker_server.config import load_config, with_overrides
from tracker_server.session import NdiSession, TrackerFrame
from tracker_server.transport import open_transport

from .helpers import ROOT

pytestmark = [
    pytest.mark.hardware,
    pytest.mark.timeout(60),
    pytest.mark.skipif(
        os.environ.get("NAVREG_HARDWARE") != "1", reason="needs a tracker (NAVREG_HARDWARE=1)"
    ),
]


def test_real_tracker_streams_frames_with_increasing_numbers() -> None:
    url = os.environ.get("NAVREG_TRACKER_URL", "serial:///dev/ttyUSB0?baud=115200")
    config = with_overrides(load_config(ROOT / "configs" / "vicra.yaml"), url)
    frames: list[TrackerFrame] = []
    enough = threading.Event()

    def on_frame(frame: TrackerFrame) -> None:
        frames.append(frame)
        if len(frames) >= 40:
            enough.set()

    session = NdiSession(config, open_transport(config.device.url), on_frame)
    session.start()
    try:
        assert enough.wait(30), (
            f"only {len(frames)} frames; state {session.state}, last error {session.last_error}"
        )
    finally:
        session.stop()
    numbers = [f.frame for f in frames]
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)
    assert {t.tool_id for t in frames[-1].tools} == {tool.id for tool in config.tools}
    assert session.firmware
