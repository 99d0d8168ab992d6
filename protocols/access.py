"""Who may change state: the one access rule of both services (and the panel), docs/threat-model.md.

OpenIGTLink has no authentication, and 3D Slicer on the same computer must work with no configuration.
So the rule is by the client's address, with a shared secret for everyone else:

* state-changing requests (commands that change anything, POINT/POLYDATA inputs) are accepted from
  exactly 127.0.0.1 and ::1 (a client on the same computer), from configured addresses and networks
  (``access.allow`` / ``--allow``), and from any client that presents the shared secret (``Secret``
  command attribute; the secret lives in ``access.secret_file``);
* streaming out and read-only requests are open to every client that may connect.

:class:`AccessPolicy` is pure: addresses and secrets in, a refusal reason (or None) out.
"""

from __future__ import annotations

import contextlib
import hmac
import ipaddress
import logging
import os
import re
import stat
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

from protocols.igtl.commands import CommandRequest

logger = logging.getLogger(__name__)

#: The command attribute a client presents the shared secret in; removed before the command's own checks.
SECRET_ATTRIBUTE = "Secret"
LOOPBACK_ADDRESSES = frozenset({ipaddress.ip_address("127.0.0.1"), ipaddress.ip_address("::1")})
MAX_SECRET_BYTES = 1024

Network = ipaddress.IPv4Network | ipaddress.IPv6Network


class AccessConfigError(ValueError):
    """An ``access`` setting is invalid; ``key`` names it."""

    def __init__(self, key: str, problem: str) -> None:
        super().__init__(f"{key}: {problem}")
        self.key = key
        self.problem = problem


def parse_address(text: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    """A peer address as asyncio reports it (``::ffff:10.0.0.5``, ``fe80::1%eth0``) → an IP, else None."""
    try:
        address = ipaddress.ip_address(text.strip().strip("[]").split("%", 1)[0])
    except ValueError:
        return None
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        return address.ipv4_mapped
    return address


def parse_networks(values: Iterable[Any], key: str) -> tuple[Network, ...]:
    """Addresses or CIDR networks (``10.1.2.3``, ``192.168.4.0/24``, ``fd00::/8``)."""
    networks = []
    for value in values:
        if not isinstance(value, str) or not value.strip():
            raise AccessConfigError(
                key, f"expected an address or network such as 192.168.4.0/24, got {value!r}"
            )
        try:
            networks.append(ipaddress.ip_network(value.strip(), strict=False))
        except ValueError:
            raise AccessConfigError(
                key, f"{value!r} is not an address or network (e.g. 192.168.4.20 or 192.168.4.0/24)"
            ) from None
    return tuple(networks)


def read_secret(path: Path, key: str) -> str:
    """The shared secret: the file's text without surrounding whitespace; must not be empty."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise AccessConfigError(key, f"cannot read the secret file {path}: {exc.strerror or exc}") from None
    try:
        secret = data.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise AccessConfigError(key, f"the secret file {path} is not UTF-8 text") from None
    if not secret:
        raise AccessConfigError(key, f"the secret file {path} is empty")
    if len(secret.encode()) > MAX_SECRET_BYTES or any(c in secret for c in "\r\n\x00"):
        raise AccessConfigError(
            key, f"the secret in {path} must be one line of at most {MAX_SECRET_BYTES} bytes"
        )
    with contextlib.suppress(OSError):
        if os.stat(path).st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            logger.warning("secret file %s can be read by other users (chmod 600 it)", path)
    return secret


@dataclass(frozen=True)
class AccessPolicy:
    """Loopback, the ``allow`` networks, or the secret may change state; see the module docstring."""

    allow: tuple[Network, ...] = ()
    secret: str | None = field(default=None, repr=False)

    @classmethod
    def from_settings(
        cls, allow: Iterable[str] = (), secret_file: Path | None = None, key: str = "access"
    ) -> AccessPolicy:
        secret = read_secret(secret_file, f"{key}.secret_file") if secret_file is not None else None
        return cls(parse_networks(allow, f"{key}.allow"), secret)

    def address_allowed(self, address: str) -> bool:
        ip = parse_address(address)
        if ip is None:
            return False
        return ip in LOOPBACK_ADDRESSES or any(ip in network for network in self.allow)

    def secret_matches(self, secret: str | None) -> bool:
        if self.secret is None or secret is None:
            return False
        return hmac.compare_digest(secret.encode("utf-8", "replace"), self.secret.encode("utf-8"))

    def refusal(self, address: str, secret: str | None) -> str | None:
        """None when a client at ``address`` (presenting ``secret``, or None) may change state, else why not."""
        if self.address_allowed(address) or self.secret_matches(secret):
            return None
        if secret is not None:
            return f"refused: the secret presented from {address} is wrong"
        how = (
            "present the shared secret (attribute Secret) or have the address allowed (access.allow, --allow)"
            if self.secret is not None
            else "only allowed addresses may (access.allow, --allow); no shared secret is configured"
        )
        return f"refused: {address} may not change state; {how}"

    def describe(self) -> str:
        """For the start-up log: who may change state (never the secret)."""
        allowed = ", ".join(["127.0.0.1", "::1", *(str(n) for n in self.allow)])
        return f"state changes from {allowed}" + (" or with the shared secret" if self.secret else "")


def access_settings(
    data: Any, base: Path, prefix: str = "access"
) -> tuple[tuple[str, ...], Path | None, Mapping[str, Any]]:
    """(allow, secret_file, the whole section) of a config's ``access`` mapping; relative paths from ``base``."""
    if data is None:
        return (), None, {}
    if not isinstance(data, Mapping):
        raise AccessConfigError(prefix, f"expected a mapping, got {type(data).__name__}")
    allow = data.get("allow", [])
    if allow is None:
        allow = []
    if not isinstance(allow, list):
        raise AccessConfigError(f"{prefix}.allow", "expected a list of addresses or networks")
    parse_networks(allow, f"{prefix}.allow")
    secret_file = data.get("secret_file")
    path: Path | None = None
    if secret_file is not None:
        if not isinstance(secret_file, str) or not secret_file:
            raise AccessConfigError(f"{prefix}.secret_file", f"expected a file path, got {secret_file!r}")
        path = Path(secret_file).expanduser()
        if not path.is_absolute():
            path = (base / path).resolve()
    return tuple(str(a) for a in allow), path, data


def take_secret(attributes: Mapping[str, str]) -> tuple[dict[str, str], str | None]:
    """(the attributes without ``Secret``, the secret presented or None)."""
    rest = {k: v for k, v in attributes.items() if k != SECRET_ATTRIBUTE}
    return rest, attributes.get(SECRET_ATTRIBUTE)


_SECRET_IN_XML = re.compile(SECRET_ATTRIBUTE + r"""\s*=\s*("[^"]*"|'[^']*')""")


class Client(Protocol):
    """What the gate needs of a connection: its peer address and whether it has presented the secret."""

    address: str
    authenticated: bool


def screen_command(
    policy: AccessPolicy, client: Client, request: CommandRequest, changes_state: bool
) -> tuple[CommandRequest, str | None]:
    """(the request without its secret, a refusal reason or None) for one command of ``client``.

    A right secret authenticates the connection for its lifetime (its later commands and POINT/POLYDATA
    inputs need none); a wrong one is refused unless the address is allowed anyway.
    """
    attributes, secret = take_secret(request.attributes)
    cleaned = replace(
        request, attributes=attributes, xml=_SECRET_IN_XML.sub(f'{SECRET_ATTRIBUTE}="***"', request.xml)
    )
    if secret is not None:
        if policy.secret_matches(secret):
            client.authenticated = True
        else:
            reason = policy.refusal(client.address, secret)
            if reason is not None:
                return cleaned, reason
    if changes_state and not client.authenticated:
        return cleaned, policy.refusal(client.address, None)
    return cleaned, None


def screen_input(policy: AccessPolicy, client: Client, what: str) -> str | None:
    """A refusal reason for a state-changing input (POINT/POLYDATA) from ``client``, or None."""
    if client.authenticated:
        return None
    reason = policy.refusal(client.address, None)
    return None if reason is None else f"{what} {reason}"


__all__ = [
    "AccessConfigError",
    "AccessPolicy",
    "SECRET_ATTRIBUTE",
    "access_settings",
    "parse_address",
    "parse_networks",
    "read_secret",
    "screen_command",
    "screen_input",
    "take_secret",
]
