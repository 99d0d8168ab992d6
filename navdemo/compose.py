"""docker-compose.yml as the one definition of how the services are started.

navdemo (and tests/integration) run each compose service's ``command`` as a local process. The rewriting
from the container network to one host is:

1. the executable (first word) is taken from the project's console-script folder (``.venv/bin``);
   ``python`` becomes the running interpreter;
2. ``HOST:PORT``, alone or inside a URL (``socket://vicra-sim:8765``), where HOST is a compose service
   name or network alias, becomes ``127.0.0.1:<local port of that service's PORT>``; where HOST is
   ``0.0.0.0``/``127.0.0.1``/``localhost`` it is the service's own PORT;
3. the value after ``--host`` that is a wildcard/loopback address becomes ``127.0.0.1``; the value after
   ``--port`` becomes the service's own local port;
4. a path inside a named volume's mount point (``/var/lib/navreg/sessions/...``) moves to a local folder
   chosen for that volume; a path inside a bind mount's target (``/var/lib/navreg/inputs``) becomes the
   bind's host folder (``./inputs``: ``<project root>/inputs``);
5. relative paths (``configs/sim.yaml``) are left alone: the processes run in the project root (the
   folder with docker-compose.yml and configs/, as the image's WORKDIR /app is);
6. ``environment`` is added to the current environment;
7. ``${VAR}`` and ``${VAR:-default}`` are replaced from the environment, as compose does.

Each (service, container port) gets its own free ephemeral local port by default, or the same number
(``standard_ports``) so that Slicer can connect to a demo on 18944/18945 as on a cart.
"""

from __future__ import annotations

import os
import re
import shlex
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml


def find_project_root() -> Path:
    """The folder holding docker-compose.yml and configs/: the source tree this package lives in (an
    editable install), else the current folder (the image's WORKDIR /app, where the package is installed
    into site-packages)."""
    source = Path(__file__).resolve().parent.parent
    return source if (source / "docker-compose.yml").is_file() else Path.cwd()


PROJECT_ROOT = find_project_root()
COMPOSE_FILE = PROJECT_ROOT / "docker-compose.yml"
LOOPBACK = "127.0.0.1"
OWN_HOSTS = frozenset({"0.0.0.0", "127.0.0.1", "localhost", "::", "[::]"})
_ENDPOINT = re.compile(
    r"^(?P<scheme>[A-Za-z][A-Za-z0-9+.-]*://)?(?P<host>[A-Za-z0-9_.\-]+|\[::\]):(?P<port>\d{1,5})(?P<rest>[/?].*)?$"
)


class ComposeError(ValueError):
    """docker-compose.yml is missing, unreadable or lacks what navdemo needs; the message says what."""


@dataclass(frozen=True)
class Service:
    """One compose service, reduced to what a local run needs."""

    name: str
    command: tuple[str, ...]
    environment: Mapping[str, str]
    profiles: tuple[str, ...]
    healthcheck: tuple[str, ...]
    volumes: Mapping[str, str]  # mount point in the container -> named volume
    binds: Mapping[str, str]  # mount point in the container -> host folder (interpolated)
    aliases: tuple[str, ...]
    raw: Mapping[str, Any] = field(repr=False)

    def active(self, profiles: Sequence[str]) -> bool:
        return not self.profiles or any(p in self.profiles for p in profiles)


@dataclass(frozen=True)
class ComposeProject:
    path: Path
    services: Mapping[str, Service]
    volumes: tuple[str, ...]
    raw: Mapping[str, Any] = field(repr=False)

    def service(self, name: str) -> Service:
        try:
            return self.services[name]
        except KeyError:
            raise ComposeError(f"{self.path}: no service {name!r} (have {sorted(self.services)})") from None

    def resolve_host(self, host: str, profiles: Sequence[str]) -> str | None:
        """The active service reachable under this host name (service name first, then aliases)."""
        active = [s for s in self.services.values() if s.active(profiles)]
        for s in active:
            if s.name == host:
                return s.name
        for s in active:
            if host in s.aliases:
                return s.name
        return None


_VARIABLE = re.compile(r"\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?::-(?P<default>[^}]*))?\}")


def interpolate(text: str, env: Mapping[str, str] | None = None) -> str:
    """Compose's ``${VAR}`` / ``${VAR:-default}`` (the default also when VAR is empty)."""
    values = os.environ if env is None else env
    return _VARIABLE.sub(lambda m: values.get(m["name"]) or (m["default"] or ""), text)


def _as_command(value: Any, where: str) -> tuple[str, ...]:
    if isinstance(value, str):
        return tuple(interpolate(w) for w in shlex.split(value))
    if isinstance(value, list) and all(isinstance(v, (str, int, float)) for v in value):
        return tuple(interpolate(str(v)) for v in value)
    raise ComposeError(f"{where} must be a string or a list of strings")


def _as_environment(value: Any, where: str) -> dict[str, str]:
    if value is None:
        return {}
    if isinstance(value, dict):
        return {str(k): "" if v is None else str(v) for k, v in value.items()}
    if isinstance(value, list):
        env: dict[str, str] = {}
        for item in value:
            key, _, val = str(item).partition("=")
            env[key] = val
        return env
    raise ComposeError(f"{where} must be a mapping or a list of KEY=VALUE")


def _host_folder(source: str, compose_file: Path) -> str:
    """A bind mount's source as compose reads it: relative to the compose file's folder, ``~`` expanded."""
    return os.path.normpath(compose_file.resolve().parent / os.path.expanduser(source))


def _parse_service(name: str, raw: Any, path: Path) -> Service:
    if not isinstance(raw, dict):
        raise ComposeError(f"{path}: services.{name} must be a mapping")
    if "command" not in raw:
        raise ComposeError(f"{path}: services.{name} has no command")
    command = _as_command(raw["command"], f"{path}: services.{name}.command")
    health: tuple[str, ...] = ()
    if isinstance(raw.get("healthcheck"), dict) and "test" in raw["healthcheck"]:
        test = _as_command(raw["healthcheck"]["test"], f"{path}: services.{name}.healthcheck.test")
        if test and test[0] == "CMD":
            health = test[1:]
        elif test and test[0] == "CMD-SHELL":
            health = ("sh", "-c", " ".join(test[1:]))
        else:
            health = test
    volumes: dict[str, str] = {}
    binds: dict[str, str] = {}
    for entry in raw.get("volumes") or []:
        if isinstance(entry, str):
            parts = interpolate(entry).split(":")
            if len(parts) < 2:
                continue
            if parts[0].startswith((".", "/", "~")):
                binds[parts[1]] = _host_folder(parts[0], path)
            else:
                volumes[parts[1]] = parts[0]
        elif isinstance(entry, dict) and entry.get("source"):
            kind = entry.get("type", "volume")
            if kind == "volume":
                volumes[str(entry["target"])] = str(entry["source"])
            elif kind == "bind":
                binds[str(entry["target"])] = _host_folder(interpolate(str(entry["source"])), path)
    aliases: list[str] = []
    networks = raw.get("networks")
    if isinstance(networks, dict):
        for net in networks.values():
            if isinstance(net, dict):
                aliases.extend(str(a) for a in net.get("aliases") or [])
    profiles = tuple(str(p) for p in raw.get("profiles") or [])
    env = _as_environment(raw.get("environment"), f"{path}: services.{name}.environment")
    return Service(name, command, env, profiles, health, volumes, binds, tuple(aliases), raw)


def load_compose(path: Path | str = COMPOSE_FILE) -> ComposeProject:
    """Read docker-compose.yml; raises ComposeError naming the file and the problem."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ComposeError(f"cannot read {path}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise ComposeError(f"{path} is not valid YAML: {exc}") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("services"), dict):
        raise ComposeError(f"{path} has no services mapping")
    services = {str(n): _parse_service(str(n), s, path) for n, s in raw["services"].items()}
    volumes = tuple(str(v) for v in (raw.get("volumes") or {}))
    return ComposeProject(path, services, volumes, raw)


def free_local_port() -> int:
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def wait_for_port(port: int, proc: subprocess.Popen[Any] | None = None, timeout_s: float = 30.0) -> None:
    """Until something listens on 127.0.0.1:``port`` (it is connected to once); fails early if ``proc`` exits."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"process exited ({proc.returncode}) before listening on {port}")
        try:
            with socket.create_connection((LOOPBACK, port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"nothing listening on {LOOPBACK}:{port} after {timeout_s} s")


def stop_process(proc: subprocess.Popen[Any], timeout_s: float = 5.0) -> None:
    """SIGTERM, and SIGKILL if it has not ended within ``timeout_s``."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


class LocalNetwork:
    """Maps the compose network onto this host and rewrites service commands (rules in the module doc)."""

    def __init__(
        self,
        project: ComposeProject,
        *,
        profiles: Sequence[str] = ("sim",),
        bin_dir: Path | None = None,
        volume_dirs: Mapping[str, Path] | None = None,
        standard_ports: bool = False,
        allocate_port: Callable[[], int] = free_local_port,
    ) -> None:
        self.project = project
        self.profiles = tuple(profiles)
        self.bin_dir = bin_dir if bin_dir is not None else Path(sys.executable).parent
        self.volume_dirs = dict(volume_dirs or {})
        self.standard_ports = standard_ports
        self._allocate = allocate_port
        self.ports: dict[tuple[str, int], int] = {}

    def local_port(self, service: str, container_port: int) -> int:
        key = (service, container_port)
        if key not in self.ports:
            if self.standard_ports:
                port = container_port
            else:
                taken = set(self.ports.values())
                port = self._allocate()
                while port in taken:
                    port = self._allocate()
            self.ports[key] = port
        return self.ports[key]

    def endpoint(self, service: str, container_port: int) -> tuple[str, int]:
        return LOOPBACK, self.local_port(service, container_port)

    def _rewrite_endpoint(self, service: str, arg: str) -> str | None:
        m = _ENDPOINT.match(arg)
        if not m:
            return None
        host = m["host"]
        if host in OWN_HOSTS:
            target: str | None = service
        else:
            target = self.project.resolve_host(host, self.profiles)
        if target is None:
            return None
        port = self.local_port(target, int(m["port"]))
        return f"{m['scheme'] or ''}{LOOPBACK}:{port}{m['rest'] or ''}"

    def _rewrite_volume_path(self, service: Service, arg: str) -> str | None:
        for mount, volume in service.volumes.items():
            if volume in self.volume_dirs and _inside(arg, mount):
                return str(self.volume_dirs[volume]) + arg[len(mount.rstrip("/")) :]
        for mount, source in service.binds.items():
            if _inside(arg, mount):
                return source.rstrip("/") + arg[len(mount.rstrip("/")) :]
        return None

    def _executable(self, word: str) -> str:
        if word in ("python", "python3"):
            return sys.executable
        if "/" in word:
            return word
        return str(self.bin_dir / word)

    def rewrite(self, service_name: str, argv: Sequence[str]) -> list[str]:
        service = self.project.service(service_name)
        if not argv:
            raise ComposeError(f"services.{service_name}: empty command")
        out = [self._executable(argv[0])]
        for i in range(1, len(argv)):
            arg, prev = argv[i], argv[i - 1]
            if prev == "--host" and arg in OWN_HOSTS:
                out.append(LOOPBACK)
            elif prev == "--port" and arg.isdigit():
                out.append(str(self.local_port(service_name, int(arg))))
            else:
                new = self._rewrite_endpoint(service_name, arg)
                if new is None:
                    new = self._rewrite_volume_path(service, arg)
                out.append(arg if new is None else new)
        return out

    def command(self, service_name: str) -> list[str]:
        return self.rewrite(service_name, self.project.service(service_name).command)

    def healthcheck(self, service_name: str) -> list[str] | None:
        test = self.project.service(service_name).healthcheck
        return self.rewrite(service_name, test) if test else None

    def environment(self, service_name: str, base: Mapping[str, str]) -> dict[str, str]:
        env = dict(base)
        env.update(self.project.service(service_name).environment)
        return env


def _inside(path: str, mount: str) -> bool:
    return path == mount or path.startswith(mount.rstrip("/") + "/")


def with_option(argv: Sequence[str], option: str, value: str) -> list[str]:
    """argv with ``option value`` set: the existing value replaced, or the pair appended."""
    out = list(argv)
    for i, arg in enumerate(out[:-1]):
        if arg == option:
            out[i + 1] = value
            return out
    return [*out, option, value]


def option_value(argv: Sequence[str], option: str) -> str | None:
    for i, arg in enumerate(argv[:-1]):
        if arg == option:
            return argv[i + 1]
    return None
