"""Fixtures for the compose-driven integration tests.

The services of docker-compose.yml run here as LOCAL processes (there is no Docker engine). Rewriting rule
from the compose network to this host, applied to every word of a service's ``command`` (and its health
check):

- the first word is the console script of that name in the project's ``.venv/bin`` (``python`` is this
  interpreter);
- ``NAME:PORT`` (alone or inside a URL such as ``socket://vicra-sim:8765``) where NAME is a compose
  service or network alias -> ``127.0.0.1:<free local port for (that service, PORT)>``;
  ``0.0.0.0:PORT`` / ``127.0.0.1:PORT`` -> the service's own local port for PORT;
- the value after ``--host`` (``0.0.0.0``) -> ``127.0.0.1``; the value after ``--port`` -> the service's
  own local port;
- a path under a named volume's mount point -> the same path under a temporary folder;
- relative paths stay: the processes run in the project root (the image's WORKDIR /app);
- ``environment`` is added to the test's environment.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker-compose.yml"
SIM_PROFILE_SERVICES = ("vicra-sim", "tracker-server", "registration-service")
_ENDPOINT = re.compile(r"^(?P<scheme>[a-z]+://)?(?P<host>[A-Za-z0-9_.-]+):(?P<port>\d+)(?P<rest>.*)$")


def load_compose_yaml() -> dict[str, Any]:
    data = yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))
    assert isinstance(data, dict)
    return data


_VARIABLE = re.compile(r"\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?::-(?P<default>[^}]*))?\}")


def as_list(command: Any) -> list[str]:
    """A command as compose runs it: ``${VAR:-default}`` taken from the environment."""
    words = command.split() if isinstance(command, str) else [str(c) for c in command]
    return [_VARIABLE.sub(lambda m: os.environ.get(m["name"]) or (m["default"] or ""), w) for w in words]


def _free_port(taken: set[int]) -> int:
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if port not in taken:
            return port


class LocalCompose:
    """The rewriting rule of this module's docstring, written independently of navdemo.compose."""

    def __init__(
        self, compose: dict[str, Any], bin_dir: Path, volume_root: Path, profile: str = "sim"
    ) -> None:
        self.compose = compose
        self.bin_dir = bin_dir
        self.volume_root = volume_root
        self.ports: dict[tuple[str, int], int] = {}
        self.active = {
            name
            for name, svc in compose["services"].items()
            if not svc.get("profiles") or profile in svc.get("profiles", [])
        }

    def port(self, service: str, container_port: int) -> int:
        key = (service, container_port)
        if key not in self.ports:
            self.ports[key] = _free_port(set(self.ports.values()))
        return self.ports[key]

    def _host_service(self, host: str, own: str) -> str | None:
        if host in ("0.0.0.0", "127.0.0.1", "localhost"):
            return own
        if host in self.active:
            return host
        for name in self.active:
            nets = self.compose["services"][name].get("networks") or {}
            for net in nets.values() if isinstance(nets, dict) else []:
                if host in ((net or {}).get("aliases") or []):
                    return name
        return None

    def rewrite(self, service: str, words: list[str]) -> list[str]:
        svc = self.compose["services"][service]
        mounts: dict[str, Path] = {}
        for vol in svc.get("volumes") or []:
            source, target = as_list([vol])[0].split(":")[:2]
            # a named volume gets a folder of its own; a bind mount is its host folder (from the project root)
            bind = source.startswith((".", "/"))
            mounts[target] = (
                Path(os.path.normpath(COMPOSE.parent / source)) if bind else self.volume_root / source
            )
        exe = sys.executable if words[0] == "python" else str(self.bin_dir / words[0])
        out = [exe]
        for prev, word in zip(words, words[1:], strict=False):
            m = _ENDPOINT.match(word)
            target = self._host_service(m["host"], service) if m else None
            if prev == "--host" and word == "0.0.0.0":
                out.append("127.0.0.1")
            elif prev == "--port":
                out.append(str(self.port(service, int(word))))
            elif m and target:
                out.append(f"{m['scheme'] or ''}127.0.0.1:{self.port(target, int(m['port']))}{m['rest']}")
            else:
                for mount, local in mounts.items():
                    if word == mount or word.startswith(mount + "/"):
                        word = str(local) + word[len(mount) :]
                out.append(word)
        return out

    def command(self, service: str) -> list[str]:
        return self.rewrite(service, as_list(self.compose["services"][service]["command"]))

    def healthcheck(self, service: str) -> list[str]:
        test = as_list(self.compose["services"][service]["healthcheck"]["test"])
        assert test[0] == "CMD", f"{service}: healthcheck should be an exec-form CMD"
        return self.rewrite(service, test[1:])

    def environment(self, service: str) -> dict[str, str]:
        env = dict(os.environ)
        raw = self.compose["services"][service].get("environment") or {}
        if isinstance(raw, list):
            raw = dict(item.split("=", 1) for item in raw)
        env.update({str(k): str(v) for k, v in raw.items()})
        return env


class Stack:
    """Started service processes, each in its own process group, stopped with SIGTERM then SIGKILL."""

    def __init__(self, local: LocalCompose, log_dir: Path) -> None:
        self.local = local
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, service: str) -> subprocess.Popen[bytes]:
        log = open(self.log_dir / f"{service}.log", "wb")  # noqa: SIM115 - lives as long as the process
        proc = subprocess.Popen(
            self.local.command(service),
            cwd=ROOT,
            env=self.local.environment(service),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self.procs[service] = proc
        return proc

    def log(self, service: str) -> str:
        path = self.log_dir / f"{service}.log"
        return path.read_text(errors="replace")[-3000:] if path.exists() else ""

    def wait_healthy(self, service: str, timeout_s: float = 30.0) -> float:
        """Run the compose health check until it passes while the process stays up."""
        start = time.monotonic()
        check = self.local.healthcheck(service)
        while True:
            code = self.procs[service].poll()
            assert code is None, f"{service} exited with code {code}:\n{self.log(service)}"
            if subprocess.run(check, cwd=ROOT, capture_output=True, timeout=10).returncode == 0:
                return time.monotonic() - start
            assert time.monotonic() - start < timeout_s, (
                f"{service} not healthy in {timeout_s} s:\n{self.log(service)}"
            )
            time.sleep(0.1)

    def stop(self) -> dict[str, int | None]:
        codes: dict[str, int | None] = {}
        for name, proc in reversed(list(self.procs.items())):
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(timeout=5)
            codes[name] = proc.returncode
        return codes


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return load_compose_yaml()


@pytest.fixture
def local_compose(compose: dict[str, Any], venv_bin: Path, tmp_path: Path) -> LocalCompose:
    return LocalCompose(compose, venv_bin, tmp_path / "volumes")


@pytest.fixture
def stack(local_compose: LocalCompose, tmp_path: Path) -> Iterator[Stack]:
    logs = tmp_path / "logs"
    logs.mkdir()
    s = Stack(local_compose, logs)
    try:
        yield s
    finally:
        s.stop()


FEMUR_PATH = ROOT / "registration_service" / "data" / "ProximalFemur.ply"


@pytest.fixture(scope="module")
def venv_bin_module() -> Path:
    """The console-script folder (module scope, for module-scoped stacks)."""
    return Path(sys.executable).parent
