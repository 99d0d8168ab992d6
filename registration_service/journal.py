"""Append-only, crash-safe session journal: one JSON object per line, fsync'd per record.

A record is durable once :meth:`Journal.append` returns. A process killed mid-write leaves at most
one partial last line; :func:`read_journal` drops it (and reports it) and :meth:`Journal.open`
truncates it away before appending, so the file is always a valid sequence of records.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)


class JournalError(RuntimeError):
    """The journal cannot be written or holds a corrupt record before its end."""


@dataclass(frozen=True)
class JournalContents:
    records: list[dict[str, Any]]
    valid_bytes: int
    dropped_tail: bool


def read_journal(path: Path) -> JournalContents:
    """All complete records. A truncated or unparsable *last* line is dropped; damage elsewhere raises."""
    data = path.read_bytes() if path.exists() else b""
    records: list[dict[str, Any]] = []
    offset = 0
    dropped = False
    while offset < len(data):
        end = data.find(b"\n", offset)
        last = end < 0
        line = data[offset:] if last else data[offset:end]
        try:
            record = json.loads(line)
            if not isinstance(record, dict):
                raise ValueError("record is not an object")
        except ValueError as exc:
            if last or data[end + 1 :].strip() == b"":
                dropped = True
                break
            raise JournalError(f"{path}: corrupt record at byte {offset}: {exc}") from None
        if last:
            # A complete JSON object without its newline: the write was cut just before "\n".
            dropped = True
            break
        records.append(record)
        offset = end + 1
    return JournalContents(records, offset, dropped)


class Journal:
    """Writer for one session's journal file."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path = path
        self._fd = fd

    @classmethod
    def open(cls, path: Path) -> tuple[Journal, list[dict[str, Any]]]:
        """Open for appending; returns the writer and the records already present."""
        contents = read_journal(path)
        if contents.dropped_tail:
            logger.warning("journal %s: dropped an incomplete last record (crash during write)", path)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        os.ftruncate(fd, contents.valid_bytes)
        os.lseek(fd, 0, os.SEEK_END)
        os.fsync(fd)
        fsync_dir(path.parent)
        return cls(path, fd), contents.records

    def append(self, record: Mapping[str, Any]) -> None:
        """Write one record and fsync it; on failure the file is restored to its previous length."""
        line = json.dumps(record, separators=(",", ":"), allow_nan=False).encode() + b"\n"
        start = os.lseek(self._fd, 0, os.SEEK_END)
        try:
            view = memoryview(line)
            while view:
                written = os.write(self._fd, view)
                view = view[written:]
            os.fsync(self._fd)
        except OSError as exc:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, start)
            raise JournalError(f"cannot write journal {self.path}: {exc}") from exc

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)
