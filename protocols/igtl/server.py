"""Asyncio OpenIGTLink server behaving like PlusServer towards its clients (openigtlink-plus.md §2.1, §2.5).

One :class:`asyncio.Protocol` per client, so the send path only appends bytes (encoded once per header
version) to the client's staging list; one callback per event-loop iteration writes each client's staged
bytes with a single ``transport.write``. No task or queue per message. Each client has

* a reliable FIFO (command replies, initial state) that is never dropped, and
* a stream slot per ``(type, device)`` that keeps only the newest message while the socket is congested.

A single housekeeping task per server sends keep-alives, drops clients whose socket made no progress for
``send_timeout``, clients that sent nothing for ``idle_timeout`` and clients stuck in an incomplete message
(slow-loris).

Input is bounded so that no client can hold the event loop (and the device poll that shares it):

* bytes are only framed as they arrive (:class:`~protocols.igtl.framing.MessageFramer`): a message whose
  header declares more than its type's limit, or that ``admission`` refuses (e.g. an input from a client
  not allowed to change state), is answered and its body dropped unread; while a command of the same
  client is still waiting ahead of it (it may present the secret), a message ``admission`` refuses is read
  after all and judged again when its turn comes (messages are handled in the order they were sent);
* framed messages wait in the client's queue; past ``max_queued_messages`` or ``max_queued_bytes`` the
  server stops reading that socket (TCP then slows the sender) until the queue drains;
* one worker task per client checks and decodes one message per turn of the event loop, in order; a body
  over ``offload_bytes`` is CRC-checked and decoded on a worker thread;
* a client may have ``client_rate`` messages handled per second (bursts of ``client_burst``), all clients
  together ``total_rate``: a flooding client is slowed (its socket then fills and TCP slows it further),
  and the process is never pinned to a core by client traffic;
* replies a client does not read are bounded too (``max_reply_bytes``): past that it is dropped.

Every message that is refused or cannot be decoded is answered with the reason: a command under its id
(RTS_COMMAND / ``ACK_<id>`` FAIL), anything else with a STATUS under its device name
(:func:`~protocols.igtl.commands.refusal_reply`). A stream that cannot be followed (a header that does not
parse) gets a STATUS with the reason, then the connection is closed.
"""

from __future__ import annotations

import asyncio
import gc
import inspect
import logging
import socket
import time
from collections import OrderedDict, deque
from collections.abc import Awaitable, Callable, Mapping
from typing import Any

from protocols.igtl.codec import (
    STATUS_CONFIG_ERROR,
    Header,
    IgtlCrcError,
    IgtlError,
    Message,
    decode_body,
    encode_message,
    status_message,
    with_header_version,
)
from protocols.igtl.commands import (
    CommandParseError,
    CommandRequest,
    CommandResult,
    DuplicateFilter,
    build_reply,
    is_command_message,
    is_command_type,
    parse_command_request,
    refusal_reply,
)
from protocols.igtl.framing import REFUSED_PREFIX, BodyLimits, Framed, MessageFramer, Refused
from protocols.memory import release_free_memory

logger = logging.getLogger(__name__)

MessageCallback = Callable[["ClientConnection", Message], "Awaitable[None] | None"]
ConnectCallback = Callable[["ClientConnection"], "Awaitable[None] | None"]
CommandHandler = Callable[[CommandRequest, "ClientConnection"], Awaitable[CommandResult]]
#: Called with each complete header of a client; a reason refuses the message before its body is read.
AdmissionCallback = Callable[["ClientConnection", Header], "str | None"]

#: A partial message must progress at least this fast once its header is complete (bytes/s).
MIN_BODY_RATE = 1_000_000
#: Bodies a message type may declare unless the server is given other limits: 64 KiB of text plus 64 KiB
#: of v2 metadata and headers fit every command, STRING, STATUS, TRANSFORM and query.
DEFAULT_BODY_LIMIT = 256 * 1024
#: A refused body larger than this is not dropped byte by byte: the connection is closed after the reply.
MAX_DROPPED_BODY = 64 * 1024 * 1024
_KEEPALIVE_BYTES = encode_message(status_message())


class RateLimit:
    """A token bucket: ``rate`` per second, at most ``burst`` saved up."""

    def __init__(self, rate: float, burst: float, clock: Callable[[], float]) -> None:
        self.rate = rate
        self.burst = burst
        self._clock = clock
        self._tokens = burst
        self._last = clock()

    def wait_time(self) -> float:
        """Seconds until a token is available (0: one is there now)."""
        now = self._clock()
        self._tokens = min(self.burst, self._tokens + (now - self._last) * self.rate)
        self._last = now
        return 0.0 if self._tokens >= 1.0 else (1.0 - self._tokens) / self.rate

    def take(self) -> None:
        self._tokens -= 1.0


async def _call(callback: Callable[..., Any], *args: Any) -> None:
    result = callback(*args)
    if inspect.isawaitable(result):
        await result


class ClientConnection(asyncio.Protocol):
    """One connected client. Created by :class:`IgtlServer`; use :meth:`send` and :meth:`send_stream`."""

    def __init__(self, server: IgtlServer) -> None:
        self._server = server
        self._loop = asyncio.get_running_loop()
        self.peer = "?"
        #: The peer's IP address (for access decisions), "" until connected.
        self.address = ""
        #: True once this connection presented the right shared secret (protocols.access).
        self.authenticated = False
        #: Commands framed from this client and not yet handled (what they do is not known yet).
        self.commands_pending = 0
        #: Headers refused while a command was pending, in stream order: judged again at their turn.
        self._judge_again: deque[Header] = deque()
        #: 1 until the client sends any v2 message, then 2 (§1.5).
        self.header_version = server.min_header_version
        self.closed = False
        self.messages_received = 0
        self.stream_dropped = 0
        self._transport: asyncio.Transport | None = None
        self._framer = MessageFramer(server.limits, self._admit, MAX_DROPPED_BODY)
        self._staged: list[bytes] = []
        self._reliable: deque[bytes] = deque()
        self._reliable_bytes = 0
        self._stream: OrderedDict[tuple[str, str], bytes] = OrderedDict()
        self._paused = False
        self._progress_time = 0.0
        self._progress_size = 0
        now = self._loop.time()
        self._last_send = now
        self._last_receive = now
        self._partial_since: float | None = None
        self._work: deque[Framed | Refused] = deque()
        self._work_bytes = 0
        self._wake = asyncio.Event()
        self._reading_paused = False
        self.refused = 0
        self._rate = RateLimit(server.client_rate, server.client_burst, self._loop.time)
        self._worker: asyncio.Task[None] | None = None
        self._duplicates = DuplicateFilter()

    def __repr__(self) -> str:
        return f"<ClientConnection {self.peer} v{self.header_version}{' closed' if self.closed else ''}>"

    # ---------------------------------------------------------------- sending

    def send(self, msg: Message) -> None:
        """Queue ``msg`` reliably (never dropped while connected), at this client's header version."""
        self.send_bytes(encode_message(with_header_version(msg, self.header_version)))

    def send_bytes(self, data: bytes) -> None:
        """Queue already-encoded bytes on the reliable path."""
        if self.closed:
            return
        if self._paused or self._reliable or self._stream:
            self._reliable.append(data)
            self._reliable_bytes += len(data)
            if self._reliable_bytes > self._server.max_reply_bytes:
                self.close(f"not reading its replies ({self._reliable_bytes} bytes waiting)")
        else:
            self._write(data)

    def send_stream(self, msg: Message) -> None:
        """Send stream data; while the socket is congested only the newest per (type, device) is kept."""
        self.send_stream_bytes(
            (msg.type, msg.device_name), encode_message(with_header_version(msg, self.header_version))
        )

    def send_stream_bytes(self, key: tuple[str, str], data: bytes) -> None:
        """Stream already-encoded bytes; ``key`` is the (type, device) whose newest message is kept."""
        if self.closed:
            return
        if not (self._paused or self._reliable or self._stream):
            self._write(data)
            return
        stream = self._stream
        if stream.pop(key, None) is not None:
            self.stream_dropped += 1
        stream[key] = data
        if len(stream) > self._server.queue_size:
            stream.popitem(last=False)
            self.stream_dropped += 1

    def _write(self, data: bytes) -> None:
        # Staged and written once per event-loop iteration: a burst (one tracker frame, many names)
        # becomes one send() system call per client instead of one per message.
        if not self._staged:
            self._server._schedule_flush(self)
        self._staged.append(data)
        self._last_send = self._loop.time()

    def _write_staged(self) -> None:
        staged = self._staged
        if not staged:
            return
        data = staged[0] if len(staged) == 1 else b"".join(staged)
        staged.clear()
        if not self.closed and self._transport is not None:
            self._transport.write(data)

    def _flush(self) -> None:
        while self._reliable and not self._paused and not self.closed:
            data = self._reliable.popleft()
            self._reliable_bytes -= len(data)
            self._write(data)
        while self._stream and not self._paused and not self.closed:
            _, data = self._stream.popitem(last=False)
            self._write(data)

    def close(self, reason: str = "") -> None:
        """Drop the connection at once (pending data is discarded)."""
        if self.closed:
            return
        if reason:
            logger.info("dropping client %s: %s", self.peer, reason)
        self._mark_closed()
        if self._transport is not None:
            self._transport.abort()

    def close_after(self, msg: Message, reason: str) -> None:
        """Send ``msg`` (the reason, as a STATUS) and close once it is written; nothing more is sent or read."""
        if self.closed:
            return
        logger.info("closing client %s: %s", self.peer, reason)
        data = encode_message(with_header_version(msg, self.header_version))
        self._write_staged()
        self._mark_closed()
        if self._transport is not None:
            self._transport.write(data)
            self._transport.close()

    def _mark_closed(self) -> None:
        self.closed = True
        self._staged.clear()
        self._reliable.clear()
        self._reliable_bytes = 0
        self._stream.clear()
        self._work.clear()
        self._server._remove(self)
        if self._worker is not None and not self._worker.done():
            self._worker.cancel()

    # ---------------------------------------------------------------- asyncio.Protocol

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self._transport = transport
        peername = transport.get_extra_info("peername")
        self.peer = f"{peername[0]}:{peername[1]}" if isinstance(peername, tuple) else str(peername)
        self.address = str(peername[0]) if isinstance(peername, tuple) else ""
        sock = transport.get_extra_info("socket")
        if sock is not None:
            _tune_socket(sock, self._server.tcp_user_timeout)
        self._server._add(self)
        self._worker = self._loop.create_task(self._run_worker(), name=f"igtl-client-{self.peer}")
        logger.info("client connected: %s", self.peer)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.closed:
            logger.info("client disconnected: %s%s", self.peer, f" ({exc})" if exc else "")
            self._mark_closed()

    def pause_writing(self) -> None:
        self._paused = True
        self._progress_time = self._loop.time()
        assert self._transport is not None
        self._progress_size = self._transport.get_write_buffer_size()

    def resume_writing(self) -> None:
        self._paused = False
        self._flush()

    def data_received(self, data: bytes) -> None:
        now = self._loop.time()
        self._last_receive = now
        framer = self._framer
        items = framer.feed(data)
        if items:
            server = self._server
            for item in items:
                if item.header.version > self.header_version:
                    # At once, not when the worker reaches it: on_connect may wait for a v2 hello (§1.5).
                    self.header_version = min(2, item.header.version)
                    logger.debug("client %s now at header version %d", self.peer, self.header_version)
                self._work.append(item)
                self._work_bytes += len(item.body) if isinstance(item, Framed) else len(item.prefix)
            self._wake.set()
            if (
                len(self._work) >= server.max_queued_messages or self._work_bytes >= server.max_queued_bytes
            ) and not self._reading_paused:
                self._pause_reading()
        if framer.error is not None:
            reason = f"unreadable message header ({framer.error}); closing the connection"
            self.close_after(
                status_message(STATUS_CONFIG_ERROR, "", error_name="BadHeader", text=reason), reason
            )
            return
        if not framer.receiving:
            self._partial_since = None
        elif self._partial_since is None or items:
            self._partial_since = now

    def _pause_reading(self) -> None:
        if self._transport is not None:
            self._reading_paused = True
            self._transport.pause_reading()

    def _resume_reading(self) -> None:
        if self._transport is not None and not self.closed:
            self._reading_paused = False
            self._transport.resume_reading()

    def eof_received(self) -> bool | None:
        return None  # close our side too

    # ---------------------------------------------------------------- incoming messages

    def _admit(self, header: Header) -> str | None:
        """The server's admission of one complete header, in stream order.

        Messages are handled in the order they were sent, so a command still waiting ahead (it may present
        the secret) can change the answer: a message refused then is read after all and judged again when
        its turn comes (:meth:`_judged_again`)."""
        admission = self._server.admission
        reason = None if admission is None else admission(self, header)
        command = is_command_type(header.type, header.device_name)
        if reason is not None and self.commands_pending and not command:
            self._judge_again.append(header)
            return None
        if reason is None and command:
            self.commands_pending += 1
        return reason

    def _judged_again(self, item: Framed) -> bool:
        """True (and the refusal answered) when ``item`` was admitted only for later and is still refused."""
        if not self._judge_again or self._judge_again[0] is not item.header:
            return False
        self._judge_again.popleft()
        admission = self._server.admission
        reason = None if admission is None else admission(self, item.header)
        if reason is None:
            return False
        self._reject(item.header, item.body, reason, "refused")
        return True

    async def _run_worker(self) -> None:
        server = self._server
        if server.on_connect is not None:
            try:
                await _call(server.on_connect, self)
            except Exception:
                logger.exception("on_connect failed for client %s", self.peer)
        work = self._work
        while not self.closed:
            if not work:
                self._wake.clear()
                await self._wake.wait()
                continue
            wait = self._rate.wait_time() or server._total_rate.wait_time()
            if wait > 0:
                await asyncio.sleep(wait)
                continue
            self._rate.take()
            server._total_rate.take()
            item = work.popleft()
            self._work_bytes -= len(item.body) if isinstance(item, Framed) else len(item.prefix)
            if (
                self._reading_paused
                and len(work) <= server.max_queued_messages // 4
                and self._work_bytes <= server.max_queued_bytes // 4
            ):
                self._resume_reading()
            large = isinstance(item, Framed) and len(item.body) > server.offload_bytes
            command = isinstance(item, Framed) and is_command_type(item.header.type, item.header.device_name)
            try:
                if isinstance(item, Refused):
                    self._answer_refusal(item)
                elif not self._judged_again(item):
                    await self._process(item)
            except asyncio.CancelledError:
                raise
            except Exception:
                logger.exception(
                    "handling %s %r from %s failed", item.header.type, item.header.device_name, self.peer
                )
            finally:
                if command:
                    self.commands_pending -= 1
            # Not kept while waiting for the next message: a large body must not outlive its handling.
            del item
            if large:
                # What was decoded from it is garbage too, some held by reference cycles (an exception's
                # traceback and the futures it went through): collect, then give the memory back.
                gc.collect()
                await self._loop.run_in_executor(None, release_free_memory)
            # One message per turn of the event loop: other clients and the device poll run in between.
            await asyncio.sleep(0)

    def _log_refusal(self, reason: str) -> None:
        """The first refusals of a client at WARNING, then one in a hundred (a flood must not flood the log)."""
        self.refused += 1
        if self.refused <= 3 or self.refused % 100 == 0:
            logger.warning("client %s: %s (%d refused on this connection)", self.peer, reason, self.refused)
        else:
            logger.debug("client %s: %s", self.peer, reason)

    def _answer_refusal(self, item: Refused) -> None:
        self._log_refusal(item.reason)
        reply = refusal_reply(item.header, item.prefix, item.reason, item.code, self.header_version)
        if item.header.body_size > MAX_DROPPED_BODY:
            self.close_after(reply, f"declared a {item.header.body_size}-byte body")
            return
        self.send(reply)

    async def _process(self, item: Framed) -> None:
        header, body = item.header, item.body
        try:
            if len(body) > self._server.offload_bytes:
                msg = await self._loop.run_in_executor(None, decode_body, header, body)
            else:
                msg = decode_body(header, body)
        except IgtlCrcError as exc:
            self._reject(header, body, str(exc), "crc")
            return
        except IgtlError as exc:
            self._reject(
                header, body, f"{header.type} {header.device_name!r} cannot be decoded: {exc}", "malformed"
            )
            return
        await self._handle(msg)

    def _reject(self, header: Header, body: bytes | bytearray, reason: str, kind: str) -> None:
        self._log_refusal(reason)
        self.send(refusal_reply(header, bytes(body[:REFUSED_PREFIX]), reason, kind, self.header_version))

    async def _handle(self, msg: Message) -> None:
        self.messages_received += 1
        if msg.type == "STATUS":
            return  # keep-alive (§2.1)
        if msg.type == "GET_STATUS":
            self.send(status_message())
            return
        server = self._server
        if server.command_handler is not None and is_command_message(msg):
            await self._execute_command(msg)
        elif server.on_message is not None:
            await _call(server.on_message, self, msg)

    async def _execute_command(self, msg: Message) -> None:
        handler = self._server.command_handler
        assert handler is not None
        try:
            request = parse_command_request(msg, self.header_version)
        except CommandParseError as exc:
            if exc.key is not None and self._duplicates.seen(*exc.key):
                return
            logger.warning("malformed command from %s: %s", self.peer, exc)
            self.send(exc.reply)
            return
        if self._duplicates.seen(request.legacy, request.command_id):
            logger.info("ignoring repeated command id %d from %s", request.command_id, self.peer)
            return
        try:
            result = await handler(request, self)
            if not isinstance(result, CommandResult):
                raise TypeError(f"command handler returned {type(result).__name__}, not CommandResult")
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            logger.exception("command %s from %s failed", request.name, self.peer)
            result = CommandResult(
                False, "Command failed. See error message.", f"{type(exc).__name__}: {exc}"
            )
        try:
            reply = build_reply(request, result, self.header_version)
            data = encode_message(reply)
        except IgtlError as exc:
            logger.error("reply to %s cannot be encoded: %s", request.name, exc)
            failure = CommandResult(False, "Command reply could not be encoded.", str(exc))
            data = encode_message(build_reply(request, failure, self.header_version))
        self.send_bytes(data)

    # ---------------------------------------------------------------- housekeeping

    def _check(self, now: float) -> None:
        server = self._server
        assert self._transport is not None
        if self._paused:
            size = self._transport.get_write_buffer_size()
            if size < self._progress_size:
                self._progress_size = size
                self._progress_time = now
            elif now - self._progress_time > server.send_timeout:
                self.close(f"send timed out after {server.send_timeout:.2f} s ({size} bytes unsent)")
                return
        elif now - self._last_send >= server.keepalive_interval and not self._reliable and not self._stream:
            self._write(_KEEPALIVE_BYTES)
        if self._reading_paused:
            # We stopped reading (this client's messages wait for a slow handler): its silence is ours.
            self._last_receive = now
            if self._partial_since is not None:
                self._partial_since = now
            return
        if server.idle_timeout is not None and now - self._last_receive > server.idle_timeout:
            self.close(f"nothing received for {server.idle_timeout:.2f} s")
            return
        if self._partial_since is not None:
            allowed = server.header_timeout + (self._framer.pending_body_size or 0) / MIN_BODY_RATE
            if now - self._partial_since > allowed:
                reason = f"incomplete message for {now - self._partial_since:.2f} s; closing the connection"
                self.close_after(
                    status_message(STATUS_CONFIG_ERROR, "", error_name="Incomplete", text=reason), reason
                )


def _tune_socket(sock: socket.socket, user_timeout: float | None) -> None:
    try:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
        if user_timeout and hasattr(socket, "TCP_USER_TIMEOUT"):
            # Unacknowledged data older than this closes the connection: detects vanished peers.
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_USER_TIMEOUT, int(user_timeout * 1000))
    except OSError as exc:  # pragma: no cover - platform dependent
        logger.debug("socket option not set: %s", exc)


class IgtlServer:
    """An OpenIGTLink server for any number of clients (PlusServer semantics, §2.1, §2.5, §3)."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 18944,
        *,
        on_message: MessageCallback | None = None,
        on_connect: ConnectCallback | None = None,
        command_handler: CommandHandler | None = None,
        send_timeout: float = 0.5,
        keepalive_interval: float = 0.25,
        idle_timeout: float | None = None,
        header_timeout: float = 5.0,
        max_body_size: int = DEFAULT_BODY_LIMIT,
        max_body_sizes: Mapping[str, int] | None = None,
        admission: AdmissionCallback | None = None,
        queue_size: int = 64,
        min_header_version: int = 1,
        tcp_user_timeout: float | None = 5.0,
        max_queued_messages: int = 64,
        max_queued_bytes: int = 1024 * 1024,
        max_reply_bytes: int = 8 * 1024 * 1024,
        offload_bytes: int = 1024 * 1024,
        client_rate: float = 500.0,
        client_burst: float = 100.0,
        total_rate: float = 2000.0,
    ) -> None:
        if min_header_version not in (1, 2):
            raise ValueError(f"min_header_version must be 1 or 2, got {min_header_version}")
        for name, value in (
            ("send_timeout", send_timeout),
            ("keepalive_interval", keepalive_interval),
            ("header_timeout", header_timeout),
        ):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        if idle_timeout is not None and not idle_timeout > 0:
            raise ValueError(f"idle_timeout must be > 0 or None, got {idle_timeout}")
        if queue_size < 1 or max_body_size < 0:
            raise ValueError("queue_size must be >= 1 and max_body_size >= 0")
        if min(max_queued_messages, max_queued_bytes, max_reply_bytes) < 1 or offload_bytes < 0:
            raise ValueError("queue and reply bounds must be >= 1, offload_bytes >= 0")
        if not (client_rate > 0 and total_rate > 0 and client_burst >= 1):
            raise ValueError("client_rate and total_rate must be > 0, client_burst >= 1")
        self.host = host
        self._requested_port = port
        self.on_message = on_message
        self.on_connect = on_connect
        self.command_handler = command_handler
        self.send_timeout = send_timeout
        self.keepalive_interval = keepalive_interval
        self.idle_timeout = idle_timeout
        self.header_timeout = header_timeout
        self.limits = BodyLimits(max_body_size, max_body_sizes)
        self.admission = admission
        self.queue_size = queue_size
        self.max_queued_messages = max_queued_messages
        self.max_queued_bytes = max_queued_bytes
        self.max_reply_bytes = max_reply_bytes
        self.offload_bytes = offload_bytes
        self.client_rate = client_rate
        self.client_burst = client_burst
        self._total_rate = RateLimit(total_rate, max(client_burst, total_rate / 10), time.monotonic)
        self.min_header_version = min_header_version
        self.tcp_user_timeout = tcp_user_timeout
        self._clients: list[ClientConnection] = []
        self._dirty: list[ClientConnection] = []
        self._flush_handle: asyncio.Handle | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.base_events.Server | None = None
        self._housekeeping: asyncio.Task[None] | None = None

    @property
    def port(self) -> int:
        """The bound port (the real one when constructed with port 0)."""
        if self._server is None or not self._server.sockets:
            return self._requested_port
        return int(self._server.sockets[0].getsockname()[1])

    @property
    def clients(self) -> list[ClientConnection]:
        return list(self._clients)

    async def start(self) -> None:
        if self._server is not None:
            raise RuntimeError("server already started")
        loop = self._loop = asyncio.get_running_loop()
        self._server = await loop.create_server(
            lambda: ClientConnection(self), self.host, self._requested_port, reuse_address=True
        )
        self._housekeeping = loop.create_task(self._run_housekeeping(), name="igtl-server-housekeeping")
        logger.info("OpenIGTLink server listening on %s:%d", self.host, self.port)

    async def close(self) -> None:
        if self._server is None:
            return
        server, self._server = self._server, None
        server.close()
        for client in list(self._clients):
            client.close()
        if self._housekeeping is not None:
            self._housekeeping.cancel()
            await asyncio.gather(self._housekeeping, return_exceptions=True)
            self._housekeeping = None
        await server.wait_closed()
        logger.info("OpenIGTLink server on %s closed", self.host)

    async def __aenter__(self) -> IgtlServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    def broadcast(self, msg: Message) -> None:
        """Stream ``msg`` to every client at its header version; encoded at most once per version."""
        clients = self._clients
        if not clients:
            return
        key = (msg.type, msg.device_name)
        encoded: dict[int, bytes] = {}
        for client in clients:
            version = client.header_version
            data = encoded.get(version)
            if data is None:
                data = encoded[version] = encode_message(with_header_version(msg, version))
            client.send_stream_bytes(key, data)

    def _schedule_flush(self, client: ClientConnection) -> None:
        self._dirty.append(client)
        if self._flush_handle is None:
            loop = self._loop or asyncio.get_running_loop()
            self._flush_handle = loop.call_soon(self._flush_dirty)

    def _flush_dirty(self) -> None:
        self._flush_handle = None
        dirty, self._dirty = self._dirty, []
        for client in dirty:
            client._write_staged()

    def _add(self, client: ClientConnection) -> None:
        self._clients.append(client)

    def _remove(self, client: ClientConnection) -> None:
        if client in self._clients:
            self._clients.remove(client)

    async def _run_housekeeping(self) -> None:
        loop = asyncio.get_running_loop()
        tick = max(0.01, min(self.keepalive_interval, self.send_timeout, self.header_timeout) / 5)
        while True:
            await asyncio.sleep(tick)
            now = loop.time()
            for client in list(self._clients):
                try:
                    client._check(now)
                except Exception:  # pragma: no cover - defensive: never stop housekeeping
                    logger.exception("housekeeping failed for %s", client.peer)


__all__ = ["ClientConnection", "DEFAULT_BODY_LIMIT", "IgtlServer", "MIN_BODY_RATE"]
