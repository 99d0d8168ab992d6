"""The PLUS remote-command protocol (openigtlink-plus.md §3), shared by both services.

Two transports carry the same ``<Command Name="…" …/>`` XML:

* v3: COMMAND (COMMAND_ID, COMMAND_NAME) answered by RTS_COMMAND with the same id, name and device name,
  content ``<CommandReply Name Status [Error] Message></CommandReply>`` and metadata Status/Message
  (+ Error/ErrorMessage on failure) (§3.2, §3.3);
* legacy: STRING device ``CMD_<id>`` answered by STRING ``ACK_<id>`` with ``<CommandReply Status Message />``
  (§3.1).

Only pure functions here: parsing requests, building replies and requests, parsing replies.
"""

from __future__ import annotations

import re
import struct
import xml.etree.ElementTree as ElementTree
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from xml.sax.saxutils import escape

import defusedxml.ElementTree as SafeElementTree
from defusedxml import DefusedXmlException

from protocols.igtl.codec import (
    EXT_HEADER_SIZE,
    STATUS_ACCESS_DENIED,
    STATUS_CHECKSUM_ERROR,
    STATUS_CONFIG_ERROR,
    STATUS_OVERFLOW,
    CommandBody,
    Header,
    IgtlError,
    Message,
    StringBody,
    best_text_encoding,
    status_message,
)

COMMAND_DEVICE_NAME = "command"
MALFORMED_DEVICE_NAME_MESSAGE = "Malformed DeviceName. Expected CMD_cmdId (ex: CMD_001)"
DUPLICATE_MEMORY = 10
_LEGACY_UID = re.compile(r"\s*([+-]?\d+)")


@dataclass(frozen=True)
class CommandRequest:
    """One command received from a client."""

    name: str
    attributes: Mapping[str, str]
    xml: str
    command_id: int
    legacy: bool
    device_name: str


@dataclass(frozen=True)
class CommandResult:
    """What a command handler answers. ``metadata`` is added to v3 replies."""

    ok: bool
    message: str = ""
    error: str = ""
    metadata: Mapping[str, str] = field(default_factory=dict)


class CommandParseError(IgtlError):
    """A command message that cannot be executed; ``reply`` is the FAIL answer to send back."""

    def __init__(self, text: str, reply: Message, key: tuple[bool, int] | None = None) -> None:
        super().__init__(text)
        self.reply = reply
        #: (legacy, command id) when the request carried a usable id, for duplicate filtering.
        self.key = key


def is_command_message(msg: Message) -> bool:
    """True for a v3 COMMAND or a legacy STRING whose device name starts with ``CMD`` before any ``_``."""
    return is_command_type(msg.type, msg.device_name)


def is_command_type(type_name: str, device_name: str) -> bool:
    """:func:`is_command_message` from a header's type and device name alone (before the body is read)."""
    if type_name == "COMMAND":
        return True
    return type_name == "STRING" and device_name.split("_", 1)[0].upper() == "CMD"


_XML_FORBIDDEN = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\ufffe\uffff]")


def _escape_attribute(text: str) -> str:
    """``text`` as an XML attribute value in double quotes; characters XML 1.0 cannot carry become U+FFFD."""
    text = _XML_FORBIDDEN.sub("\ufffd", text)
    return escape(text, {'"': "&quot;", "\n": "&#10;", "\r": "&#13;", "\t": "&#9;"})


def _parse_command_xml(xml: str) -> tuple[str, dict[str, str]]:
    """(Name attribute, all attributes) of a ``<Command …/>`` element; raises ValueError with the reason."""
    try:
        root = SafeElementTree.fromstring(xml)
    except (ElementTree.ParseError, DefusedXmlException, ValueError) as exc:
        raise ValueError(f"Command XML cannot be parsed: {exc}") from None
    if root.tag != "Command":
        raise ValueError(f"Command XML root element is <{root.tag}>, expected <Command>")
    attributes = {str(k): str(v) for k, v in root.attrib.items()}
    name = attributes.get("Name", "").strip()
    if not name:
        raise ValueError("Command XML has no Name attribute")
    return name, attributes


def legacy_command_id(device_name: str) -> int | None:
    """The uid of a ``CMD_<uid>`` device name, read like ``std::stoi`` (``CMD_007`` → 7, ``CMD_12abc`` → 12)."""
    _, _, rest = device_name.partition("_")
    match = _LEGACY_UID.match(rest)
    return int(match.group(1)) if match else None


def parse_command_request(msg: Message, header_version: int = 1) -> CommandRequest:
    """Turn a COMMAND or ``CMD_`` STRING into a :class:`CommandRequest`.

    Raises :class:`CommandParseError` carrying the FAIL reply (built at ``header_version``) for a malformed
    request, so that the caller can always answer under the right id.
    """
    if msg.type == "COMMAND":
        assert isinstance(msg.body, CommandBody)
        body = msg.body
        partial = CommandRequest(body.name, {}, body.text, body.command_id, False, msg.device_name)
        try:
            xml_name, attributes = _parse_command_xml(body.text)
            if xml_name.lower() != body.name.lower():
                raise ValueError(f"COMMAND_NAME {body.name!r} does not match the XML Name {xml_name!r}")
        except ValueError as exc:
            result = CommandResult(False, error=str(exc), message=str(exc))
            reply = build_reply(partial, result, header_version)
            raise CommandParseError(str(exc), reply, (False, body.command_id)) from None
        return CommandRequest(body.name, attributes, body.text, body.command_id, False, msg.device_name)
    if msg.type == "STRING" and is_command_message(msg):
        assert isinstance(msg.body, StringBody)
        command_id = legacy_command_id(msg.device_name)
        if command_id is None:
            reply_text = (
                f'<CommandReply Status="FAIL" Message="{_escape_attribute(MALFORMED_DEVICE_NAME_MESSAGE)}" />'
            )
            reply = Message("STRING", "ACK", StringBody(reply_text), header_version=header_version)
            raise CommandParseError(MALFORMED_DEVICE_NAME_MESSAGE, reply)
        partial = CommandRequest("", {}, msg.body.text, command_id, True, msg.device_name)
        try:
            name, attributes = _parse_command_xml(msg.body.text)
        except ValueError as exc:
            result = CommandResult(False, error=str(exc), message=str(exc))
            reply = build_reply(partial, result, header_version)
            raise CommandParseError(str(exc), reply, (True, command_id)) from None
        return CommandRequest(name, attributes, msg.body.text, command_id, True, msg.device_name)
    raise IgtlError(f"a {msg.type} message from {msg.device_name!r} is not a command")


def build_reply(request: CommandRequest, result: CommandResult, header_version: int = 1) -> Message:
    """The reply message for ``request``: RTS_COMMAND for v3, STRING ``ACK_<id>`` for legacy commands."""
    status = "SUCCESS" if result.ok else "FAIL"
    message_text = result.message
    if request.legacy:
        if not result.ok and not message_text:
            message_text = result.error
        # PLUS's legacy reply has no Name; the contract adds it (a superset PlusRemote-style parsers accept).
        name_attribute = f'Name="{_escape_attribute(request.name)}" ' if request.name else ""
        text = (
            f'<CommandReply {name_attribute}Status="{status}" Message="{_escape_attribute(message_text)}" />'
        )
        body = StringBody(text, best_text_encoding(text))
        return Message("STRING", f"ACK_{request.command_id}", body, header_version=header_version)
    error_attribute = "" if result.ok else f' Error="{_escape_attribute(result.error)}"'
    text = (
        f'<CommandReply Name="{_escape_attribute(request.name)}" Status="{status}"{error_attribute} '
        f'Message="{_escape_attribute(message_text)}"></CommandReply>'
    )
    metadata: dict[str, str] = dict(result.metadata)
    metadata["Status"] = status
    metadata["Message"] = message_text
    if not result.ok:
        metadata["Error"] = result.error
        metadata["ErrorMessage"] = result.error
    name = request.name.encode("utf-8")[:128].decode("utf-8", errors="ignore")
    body_v3 = CommandBody(request.command_id, name, text, best_text_encoding(text))
    return Message(
        "RTS_COMMAND", request.device_name, body_v3, metadata=metadata, header_version=header_version
    )


def build_command_xml(name: str, attributes: Mapping[str, str] | None = None) -> str:
    """``<Command Name="name" key="value" … />`` with every value XML-escaped."""
    for text in (name, *(attributes or {}).values()):
        if _XML_FORBIDDEN.search(str(text)):
            raise IgtlError(f"command text {str(text)!r} holds characters XML cannot carry")
    parts = [f'Name="{_escape_attribute(name)}"']
    for key, value in (attributes or {}).items():
        if key == "Name":
            continue
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.-]*", key):
            raise IgtlError(f"command attribute name {key!r} is not a valid XML name")
        parts.append(f'{key}="{_escape_attribute(str(value))}"')
    return f"<Command {' '.join(parts)} />"


def build_command_message(
    name: str,
    attributes: Mapping[str, str] | None = None,
    command_id: int = 1,
    legacy: bool = False,
    device_name: str = COMMAND_DEVICE_NAME,
) -> Message:
    """A request as Slicer sends it (v3 COMMAND, device ``command``, header v2) or as ``STRING CMD_<id>``."""
    xml = build_command_xml(name, attributes)
    if legacy:
        return Message("STRING", f"CMD_{command_id}", StringBody(xml, best_text_encoding(xml)))
    body = CommandBody(command_id, name, xml, best_text_encoding(xml))
    return Message("COMMAND", device_name, body, header_version=2)


def reply_key(msg: Message) -> tuple[str, int] | None:
    """The (kind, id) a reply answers: ("v3", id) for RTS_COMMAND, ("legacy", id) for STRING ACK_<id>."""
    if msg.type == "RTS_COMMAND" and isinstance(msg.body, CommandBody):
        return ("v3", msg.body.command_id)
    if msg.type == "STRING" and msg.device_name.upper().startswith("ACK_"):
        command_id = legacy_command_id(msg.device_name)
        return ("legacy", command_id) if command_id is not None else None
    return None


def request_key(msg: Message) -> tuple[str, int]:
    """The (kind, id) under which the reply to request ``msg`` will arrive."""
    if msg.type == "COMMAND" and isinstance(msg.body, CommandBody):
        return ("v3", msg.body.command_id)
    if msg.type == "STRING" and is_command_message(msg):
        command_id = legacy_command_id(msg.device_name)
        if command_id is not None:
            return ("legacy", command_id)
    raise IgtlError(f"{msg.type} {msg.device_name!r} is not a command request with an id")


def parse_command_reply(msg: Message) -> tuple[int, CommandResult]:
    """(command id, result) of an RTS_COMMAND or STRING ``ACK_<id>`` reply.

    Success needs both the XML ``Status="SUCCESS"`` and, on v3 replies carrying metadata, ``Status`` metadata
    equal to ``SUCCESS``.
    """
    key = reply_key(msg)
    if key is None:
        raise IgtlError(f"{msg.type} {msg.device_name!r} is not a command reply")
    command_id = key[1]
    assert isinstance(msg.body, (CommandBody, StringBody))
    text = msg.body.text
    metadata = dict(msg.metadata)
    try:
        root = SafeElementTree.fromstring(text)
        if root.tag != "CommandReply":
            raise ValueError(f"root is <{root.tag}>, expected <CommandReply>")
        attributes = dict(root.attrib)
    except (ElementTree.ParseError, DefusedXmlException, ValueError) as exc:
        # PlusServer does not escape its v3 replies (§3.2); its metadata still says what happened.
        if "Status" not in metadata:
            raise IgtlError(f"command reply {command_id} is not a <CommandReply> element: {exc}") from None
        attributes = {"Status": metadata["Status"]}
    status = attributes.get("Status", "")
    ok = status == "SUCCESS" and metadata.get("Status", "SUCCESS") == "SUCCESS"
    error = attributes.get("Error", "") or metadata.get("Error", "") or metadata.get("ErrorMessage", "")
    message = attributes.get("Message", metadata.get("Message", ""))
    extra = {k: v for k, v in metadata.items() if k not in ("Status", "Message", "Error", "ErrorMessage")}
    return command_id, CommandResult(ok, message, error, extra)


#: Why a message was refused → (STATUS code, STATUS error name) for messages that are not commands.
REFUSAL_KINDS: dict[str, tuple[int, str]] = {
    "too_large": (STATUS_OVERFLOW, "TooLarge"),
    "refused": (STATUS_ACCESS_DENIED, "AccessDenied"),
    "crc": (STATUS_CHECKSUM_ERROR, "ChecksumError"),
    "malformed": (STATUS_CONFIG_ERROR, "Malformed"),
}
_COMMAND_HEAD = struct.Struct(">I128s")


def _command_head(header: Header, body: bytes) -> tuple[int, str] | None:
    """(COMMAND_ID, COMMAND_NAME) from the start of an undecoded COMMAND body, if it is long enough."""
    start = 0
    if header.version == 2:
        if len(body) < EXT_HEADER_SIZE:
            return None
        (start,) = struct.unpack_from(">H", body)
        if start < EXT_HEADER_SIZE:
            return None
    if len(body) < start + _COMMAND_HEAD.size:
        return None
    command_id, raw_name = _COMMAND_HEAD.unpack_from(body, start)
    name = raw_name.split(b"\x00", 1)[0].decode("utf-8", errors="replace")
    return command_id, name


def refusal_reply(header: Header, body: bytes, reason: str, kind: str, header_version: int = 1) -> Message:
    """The answer to a message that was refused or could not be decoded (``kind``: see REFUSAL_KINDS).

    A command is answered as a command (RTS_COMMAND with its id, or ``ACK_<id>``), FAIL with the reason, so
    a client waiting for that id gets it at once; anything else gets a STATUS under its device name.
    ``body`` may be the whole body or only its start; it is not trusted beyond reading the id.
    """
    if header.type == "COMMAND":
        head = _command_head(header, body)
        if head is not None:
            request = CommandRequest(head[1], {}, "", head[0], False, header.device_name)
            return build_reply(request, CommandResult(False, reason, reason), header_version)
    if header.type == "STRING" and is_command_type(header.type, header.device_name):
        command_id = legacy_command_id(header.device_name)
        if command_id is not None:
            request = CommandRequest("", {}, "", command_id, True, header.device_name)
            return build_reply(request, CommandResult(False, reason, reason), header_version)
    code, error_name = REFUSAL_KINDS.get(kind, (STATUS_CONFIG_ERROR, "Refused"))
    return status_message(
        code, header.device_name, error_name=error_name, text=reason[:1000], header_version=header_version
    )


class DuplicateFilter:
    """Remembers the last :data:`DUPLICATE_MEMORY` command ids of one connection (§3.1)."""

    def __init__(self, size: int = DUPLICATE_MEMORY) -> None:
        self._recent: deque[tuple[bool, int]] = deque(maxlen=size)

    def seen(self, legacy: bool, command_id: int) -> bool:
        """True if this id was seen recently; otherwise remember it and return False."""
        key = (legacy, command_id)
        if key in self._recent:
            return True
        self._recent.append(key)
        return False


__all__ = [
    "COMMAND_DEVICE_NAME",
    "CommandParseError",
    "CommandRequest",
    "CommandResult",
    "DuplicateFilter",
    "build_command_message",
    "build_command_xml",
    "build_reply",
    "is_command_message",
    "is_command_type",
    "legacy_command_id",
    "parse_command_reply",
    "parse_command_request",
    "refusal_reply",
    "reply_key",
    "request_key",
]
