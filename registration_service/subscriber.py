"""Subscription to tracker-server: every TRANSFORM into the PoseBook, with PLUS status metadata.

The client says hello at header v2 on connect (as Slicer does, openigtlink-plus §1.5) so that
tracker-server sends ``TransformStatus``/``TransformValid``; it reconnects with capped back-off.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from protocols.igtl.client import IgtlClient
from protocols.igtl.codec import Message, TransformBody
from registration_service.config import Endpoint
from registration_service.poses import PoseBook

logger = logging.getLogger(__name__)


class TrackerSubscriber:
    """Keeps ``poses`` up to date from the tracker stream; ``connected`` tells whether it is up."""

    def __init__(
        self, endpoint: Endpoint, poses: PoseBook, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.endpoint = endpoint
        self.poses = poses
        self.clock = clock
        self.connected = False
        self.frames = 0
        self.client = IgtlClient(
            endpoint.host,
            endpoint.port,
            on_message=self.on_message,
            on_connect=self._on_connect,
            on_disconnect=self._on_disconnect,
            send_v2_hello=True,
        )

    async def start(self) -> None:
        await self.client.start()

    async def close(self) -> None:
        await self.client.close()
        self.connected = False

    def _on_connect(self) -> None:
        self.connected = True
        logger.info("subscribed to tracker-server %s:%d", self.endpoint.host, self.endpoint.port)

    def _on_disconnect(self) -> None:
        self.connected = False
        logger.warning(
            "tracker-server %s:%d connection lost; reconnecting", self.endpoint.host, self.endpoint.port
        )

    def on_message(self, msg: Message) -> None:
        if msg.type != "TRANSFORM" or not isinstance(msg.body, TransformBody):
            return
        status = msg.metadata.get("TransformStatus", "OK")
        valid = msg.metadata.get("TransformValid", "1") != "0"
        self.frames += 1
        self.poses.update(msg.device_name, np.asarray(msg.body.matrix), status, valid, self.clock())
