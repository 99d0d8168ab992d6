"""``regctl``: send one command to registration-service and print the reply, or watch it live.

    regctl [--host H] [--port P] [--legacy] [--timeout S] [--json] COMMAND [Attr=Value ...]
    regctl [--host H] [--port P] watch [--tracker HOST:PORT] [--duration S]

Exit codes: 0 SUCCESS, 1 FAIL, 2 bad usage, 3 no connection or no reply within the timeout.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any

from protocols import package_version
from protocols.igtl.client import IgtlClient
from protocols.igtl.codec import IgtlError, Message, PointBody, StringBody, TransformBody
from protocols.igtl.commands import build_command_message, parse_command_reply

EXIT_OK, EXIT_FAIL, EXIT_USAGE, EXIT_NO_REPLY = 0, 1, 2, 3

logger = logging.getLogger(__name__)


def parse_attributes(items: list[str]) -> dict[str, str]:
    """``Attr=Value`` words → dict; raises ValueError naming the bad word."""
    attributes: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"'{item}' is not Attr=Value")
        if key == "Name":
            raise ValueError("'Name' is the command itself; give it as COMMAND")
        attributes[key] = value
    return attributes


async def send_command(
    host: str, port: int, name: str, attributes: dict[str, str], *, legacy: bool, timeout: float
) -> dict[str, Any]:
    """Send one command and return the reply as a dict (``ok``, ``status``, ``message``, ``error``, ``metadata``).

    Raises TimeoutError / ConnectionError when there is no connection or no reply in ``timeout`` seconds.
    """
    request = build_command_message(
        name, attributes, command_id=int(time.time() * 1000) % 1_000_000 + 1, legacy=legacy
    )
    client = IgtlClient(host, port, send_v2_hello=not legacy, backoff_initial=0.1, backoff_max=0.5)
    await client.start()
    deadline = time.monotonic() + timeout
    try:
        try:
            await client.wait_connected(min(timeout, 5.0))
        except TimeoutError:
            raise ConnectionError(f"cannot connect to registration-service at {host}:{port}") from None
        reply = await client.request(request, max(0.1, deadline - time.monotonic()))
    finally:
        await client.close()
    _, result = parse_command_reply(reply)
    out: dict[str, Any] = {
        "command": name,
        "ok": result.ok,
        "status": "SUCCESS" if result.ok else "FAIL",
        "message": result.message,
        "error": result.error,
        "metadata": dict(result.metadata),
    }
    if name == "GetReport" and result.ok:
        with contextlib.suppress(json.JSONDecodeError):
            out["report"] = json.loads(result.message)
    return out


def format_reply(reply: dict[str, Any]) -> str:
    lines = [
        f"{reply['status']} {reply['command']}: {reply['message'] if reply['command'] != 'GetReport' else ''}"
    ]
    if not reply["ok"] and reply.get("error") and reply["error"] != reply["message"]:
        lines.append(f"  Error: {reply['error']}")
    for key, value in sorted(reply["metadata"].items()):
        if "\n" in value:
            lines.append(f"  {key}:")
            lines.extend(f"    {line}" for line in value.splitlines())
        else:
            lines.append(f"  {key} = {value}")
    if reply["command"] == "GetReport" and reply["ok"]:
        lines.append(json.dumps(reply.get("report", reply["message"]), indent=2))
    return "\n".join(lines)


@dataclass
class WatchState:
    tools: dict[str, tuple[str, float]] = field(default_factory=dict)  # name -> (status, arrival)
    registration: dict[str, str] = field(default_factory=dict)
    landmarks: int = 0
    surface: int = 0
    outliers: int = 0
    step: str = "?"

    def line(self, now: float, max_age: float = 1.0) -> str:
        tools = []
        for name, (status, arrival) in sorted(self.tools.items()):
            shown = status if now - arrival <= max_age else "LOST"
            tools.append(f"{name}={shown}")
        reg = self.registration
        result = (
            f"ReferenceToRas {reg.get('RegistrationStep', '?')} RMS {reg.get('RegistrationRMS', '?')} mm "
            f"TRE~{reg.get('ExpectedTRE', '?')} mm{' STALE' if reg.get('Stale') == '1' else ''}"
            if reg
            else "not registered"
        )
        return (
            f"{' '.join(tools) or 'no tracker data'} | step {self.step} | landmarks {self.landmarks} "
            f"surface {self.surface} (outliers {self.outliers}) | {result}"
        )


async def watch(host: str, port: int, tracker_host: str, tracker_port: int, duration: float | None) -> int:
    state = WatchState()

    def on_tracker(msg: Message) -> None:
        if msg.type == "TRANSFORM":
            status = msg.metadata.get("TransformStatus", "OK")
            if msg.metadata.get("TransformValid", "1") == "0":
                status = status if status != "OK" else "INVALID"
            state.tools[msg.device_name] = (status, time.monotonic())

    def on_service(msg: Message) -> None:
        if (
            msg.type == "TRANSFORM"
            and msg.device_name == "ReferenceToRas"
            and isinstance(msg.body, TransformBody)
        ):
            state.registration = dict(msg.metadata)
        elif msg.type == "POINT" and isinstance(msg.body, PointBody):
            if msg.device_name == "CollectedLandmarks":
                state.landmarks = len(msg.body.points)
            elif msg.device_name == "SurfacePoints":
                state.surface = len(msg.body.points)
                state.outliers = sum(1 for p in msg.body.points if p.group == "Unselected")
        elif (
            msg.type == "STRING"
            and msg.device_name == "RegistrationReport"
            and isinstance(msg.body, StringBody)
        ):
            with contextlib.suppress(json.JSONDecodeError, AttributeError, TypeError):
                report = json.loads(msg.body.text)
                state.step = str(report.get("step", "?"))
                points = report.get("points") or {}
                if "landmarks" in points and "surface" in points:  # absent when the report was cut to fit
                    state.landmarks = len(points["landmarks"])
                    state.surface = len(points["surface"])
                if report.get("reference_to_ras") is None:
                    state.registration = {}

    service = IgtlClient(host, port, on_message=on_service, send_v2_hello=True)
    tracker = IgtlClient(tracker_host, tracker_port, on_message=on_tracker, send_v2_hello=True)
    await service.start()
    await tracker.start()
    started = time.monotonic()
    tty = sys.stdout.isatty()
    try:
        while duration is None or time.monotonic() - started < duration:
            await asyncio.sleep(0.2)
            line = state.line(time.monotonic())
            if not service.connected:
                line = f"(registration-service {host}:{port} not connected) " + line
            if tty:
                sys.stdout.write("\r\x1b[2K" + line)
            else:
                sys.stdout.write(line + "\n")
            sys.stdout.flush()
    finally:
        if tty:
            sys.stdout.write("\n")
        await service.close()
        await tracker.close()
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="regctl",
        description="Send a command to registration-service (OpenIGTLink COMMAND or legacy CMD_) and print "
        "the reply; 'regctl watch' shows tool status and the latest outputs live.",
        epilog="exit codes: 0 SUCCESS, 1 FAIL, 2 bad usage, 3 no connection or timeout. "
        "Example: regctl CollectLandmark Index=1",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    parser.add_argument("--host", default="127.0.0.1", help="registration-service host (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=18945, help="registration-service port (default 18945)")
    parser.add_argument("--legacy", action="store_true", help="send as STRING CMD_<id> (reply ACK_<id>)")
    parser.add_argument(
        "--timeout", type=float, default=30.0, help="seconds to wait for the reply (default 30)"
    )
    parser.add_argument("--json", action="store_true", help="print the reply as one JSON object")
    parser.add_argument("--tracker", default="127.0.0.1:18944", help="watch: tracker-server HOST:PORT")
    parser.add_argument("--duration", type=float, help="watch: stop after this many seconds")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="log connection details")
    parser.add_argument("command", help="command name (e.g. GetStatus, CollectLandmark) or 'watch'")
    parser.add_argument("attributes", nargs="*", metavar="Attr=Value", help="command attributes")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING if args.verbose == 0 else logging.DEBUG,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if not 0 < args.port <= 65535:
        print(f"regctl: --port {args.port} outside 1..65535", file=sys.stderr)
        return EXIT_USAGE
    if not args.timeout > 0:
        print(f"regctl: --timeout must be > 0, got {args.timeout}", file=sys.stderr)
        return EXIT_USAGE
    if args.command == "watch":
        host, _, port_text = args.tracker.rpartition(":")
        try:
            tracker_port = int(port_text)
        except ValueError:
            print(f"regctl: --tracker '{args.tracker}' is not HOST:PORT", file=sys.stderr)
            return EXIT_USAGE
        try:
            return asyncio.run(watch(args.host, args.port, host or "127.0.0.1", tracker_port, args.duration))
        except KeyboardInterrupt:
            return EXIT_OK
    try:
        attributes = parse_attributes(args.attributes)
        build_command_message(args.command, attributes)
    except (ValueError, IgtlError) as exc:
        print(f"regctl: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        reply = asyncio.run(
            send_command(
                args.host, args.port, args.command, attributes, legacy=args.legacy, timeout=args.timeout
            )
        )
    except (TimeoutError, ConnectionError, OSError, IgtlError) as exc:
        if args.json:
            print(
                json.dumps({"command": args.command, "ok": False, "status": "NO_REPLY", "message": str(exc)})
            )
        print(f"regctl: {exc}", file=sys.stderr)
        return EXIT_NO_REPLY
    try:
        print(json.dumps(reply) if args.json else format_reply(reply), flush=True)
    except BrokenPipeError:  # e.g. piped into head
        with contextlib.suppress(OSError):
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - silence the interpreter's final flush
    return EXIT_OK if reply["ok"] else EXIT_FAIL


if __name__ == "__main__":
    sys.exit(main())
