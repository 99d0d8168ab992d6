"""Drives registration-service through the ``regctl`` console script, one subprocess per command."""

from __future__ import annotations

import json
import logging
import subprocess
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class CommandOutcome:
    command: str
    ok: bool
    message: str
    returncode: int
    reply: dict[str, Any] = field(default_factory=dict)
    stderr: str = ""


class RegctlError(RuntimeError):
    """A command failed; carries the outcome."""

    def __init__(self, outcome: CommandOutcome) -> None:
        detail = outcome.message or outcome.stderr.strip() or f"exit code {outcome.returncode}"
        super().__init__(f"{outcome.command} failed: {detail}")
        self.outcome = outcome


def _message_of(reply: dict[str, Any]) -> str:
    for key in ("message", "Message"):
        if isinstance(reply.get(key), str):
            return str(reply[key])
    return ""


def _ok_of(reply: dict[str, Any], returncode: int) -> bool:
    for key in ("ok", "success"):
        if isinstance(reply.get(key), bool):
            return bool(reply[key]) and returncode == 0
    status = reply.get("status", reply.get("Status"))
    if isinstance(status, str):
        return status.upper() in ("SUCCESS", "OK") and returncode == 0
    return returncode == 0


class Regctl:
    def __init__(self, executable: Path, host: str, port: int, *, timeout_s: float = 30.0) -> None:
        self.executable = executable
        self.host = host
        self.port = port
        self.timeout_s = timeout_s

    def argv(self, command: str, **attributes: object) -> list[str]:
        return [
            str(self.executable),
            "--host",
            self.host,
            "--port",
            str(self.port),
            "--json",
            command,
            *(f"{k}={v}" for k, v in attributes.items()),
        ]

    def run(self, command: str, **attributes: object) -> CommandOutcome:
        argv = self.argv(command, **attributes)
        logger.debug("regctl: %s", " ".join(argv[5:]))
        try:
            proc = subprocess.run(argv, capture_output=True, text=True, timeout=self.timeout_s, check=False)
        except subprocess.TimeoutExpired:
            return CommandOutcome(command, False, f"regctl timed out after {self.timeout_s:.0f} s", -1)
        reply: dict[str, Any] = {}
        text = proc.stdout.strip()
        if text:
            try:
                parsed = json.loads(text)
                if isinstance(parsed, dict):
                    reply = parsed
            except json.JSONDecodeError:
                reply = {"message": text}
        return CommandOutcome(
            command, _ok_of(reply, proc.returncode), _message_of(reply), proc.returncode, reply, proc.stderr
        )

    def check(self, command: str, **attributes: object) -> CommandOutcome:
        outcome = self.run(command, **attributes)
        if not outcome.ok:
            raise RegctlError(outcome)
        return outcome

    def retry(
        self,
        command: str,
        attempts: int,
        attributes: Mapping[str, object],
        before: Callable[[], None] | None = None,
    ) -> CommandOutcome:
        """``command`` up to ``attempts`` times, 0.3 s apart, until it succeeds (a Collect* waits for a still,
        seen stylus); the last outcome either way. ``before`` runs before each attempt."""
        outcome = None
        for attempt in range(attempts):
            if attempt:
                logger.info("%s refused (%s); retrying", command, outcome_text(outcome))
                time.sleep(0.3)
            if before is not None:
                before()
            outcome = self.run(command, **attributes)
            if outcome.ok:
                break
        assert outcome is not None
        return outcome


def outcome_text(outcome: CommandOutcome | None) -> str:
    """What a failed command said (its reply, else regctl's error output)."""
    if outcome is None:
        return ""
    return outcome.message or outcome.stderr.strip()
