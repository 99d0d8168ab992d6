"""Container health check: exit 0 when a TCP connection to HOST:PORT succeeds within the timeout.

Used by docker-compose.yml as ``python -m navdemo.healthcheck 127.0.0.1:18944``; navdemo runs the same
check against its local processes.
"""

from __future__ import annotations

import argparse
import socket
import sys


def parse_endpoint(text: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); raises ValueError naming what is wrong."""
    host, sep, port_text = text.rpartition(":")
    if not sep or not host:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"port in {text!r} is not a number") from None
    if not 0 < port < 65536:
        raise ValueError(f"port in {text!r} is outside 1..65535")
    return host, port


def is_listening(host: str, port: int, timeout_s: float = 2.0) -> bool:
    """True when something accepts TCP connections on host:port."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m navdemo.healthcheck", description=__doc__)
    parser.add_argument("endpoint", help="HOST:PORT to connect to")
    parser.add_argument("--timeout", type=float, default=2.0, help="connect timeout in seconds (default 2)")
    args = parser.parse_args(argv)
    try:
        host, port = parse_endpoint(args.endpoint)
    except ValueError as exc:
        parser.error(str(exc))
    return 0 if is_listening(host, port, args.timeout) else 1


if __name__ == "__main__":
    sys.exit(main())
