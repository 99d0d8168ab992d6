"""The tracker-server process core: NDI session thread -> asyncio publisher -> OpenIGTLink clients.

The session thread hands each frame to the event loop with ``call_soon_threadsafe``; the loop turns it into
TRANSFORM messages and broadcasts them (each client at its own header version, §1.5). Keep-alives,
GET_STATUS and slow or dead clients are handled by :class:`protocols.igtl.server.IgtlServer`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time

from protocols.igtl.commands import CommandRequest, CommandResult
from protocols.igtl.server import ClientConnection, IgtlServer
from tracker_server.config import TrackerConfig
from tracker_server.publisher import CommandHandler, TransformPublisher
from tracker_server.repository import ToolStatus
from tracker_server.session import NdiSession, TrackerFrame
from tracker_server.transport import Transport, open_transport

logger = logging.getLogger(__name__)


class TrackerServer:
    """Owns the IGTL server, the publisher and the NDI session. Use :meth:`start` / :meth:`close`."""

    def __init__(self, config: TrackerConfig, transport: Transport | None = None) -> None:
        self.config = config
        self.publisher = TransformPublisher(config)
        self.commands = CommandHandler(self.publisher, self.status)
        self.igtl = IgtlServer(
            config.server.host,
            config.server.listening_port,
            command_handler=self._handle_command,
            keepalive_interval=config.server.keep_alive_interval_s,
        )
        self._transport = transport if transport is not None else open_transport(config.device.url)
        self.session = NdiSession(config, self._transport, self._frame_from_thread, self._state_from_thread)
        self._loop: asyncio.AbstractEventLoop | None = None
        self.frames_received = 0
        self.messages_sent = 0
        self.started_at = time.time()
        self.tool_status: dict[str, str] = {tool.id: ToolStatus.UNKNOWN.name for tool in config.tools}

    @property
    def port(self) -> int:
        return self.igtl.port

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        await self.igtl.start()
        for name in self.publisher.names:
            logger.info("publishing TRANSFORM %s", name)
        self.session.start()

    async def close(self) -> None:
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, self.session.stop)
        await self.igtl.close()

    # --------------------------------------------------------------- session thread -> loop

    def _frame_from_thread(self, frame: TrackerFrame) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self.publish, frame)

    def _state_from_thread(self, state: str, detail: str) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed() and state == "reconnecting":
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._mark_lost)

    def _mark_lost(self) -> None:
        self.tool_status = {tool: ToolStatus.REQ_TIMEOUT.name for tool in self.tool_status}

    def publish(self, frame: TrackerFrame) -> None:
        """Send one frame to every client at its header version (runs on the event loop)."""
        self.frames_received += 1
        for sample in frame.tools:
            self.tool_status[sample.tool_id] = sample.status.name
        selected = self.publisher.update(frame)
        clients = self.igtl.clients
        if not clients or not selected:
            return
        versions = {client.header_version for client in clients}
        encoded = self.publisher.encode(selected, frame.acquired_utc, 1 in versions, 2 in versions)
        for key, v1, v2 in encoded:
            for client in clients:
                client.send_stream_bytes(key, v2 if client.header_version == 2 else v1)
        self.messages_sent += len(encoded) * len(clients)

    # --------------------------------------------------------------- commands

    async def _handle_command(self, request: CommandRequest, client: ClientConnection) -> CommandResult:
        logger.info("command %s from %s", request.name, client.peer)
        return self.commands(request)

    def status(self) -> dict[str, object]:
        return {
            "device": self.config.device.url.text,
            "state": self.session.state,
            "last_error": self.session.last_error,
            "frames": self.frames_received,
            "reconnects": self.session.reconnects,
            "clients": len(self.igtl.clients),
            "tools": dict(self.tool_status),
        }
