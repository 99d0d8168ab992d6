"""docker-compose.yml and Dockerfile checked against the code: services, profiles, ports, commands, configs."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path
from typing import Any

import pytest
import tomllib
import yaml

from navdemo.compose import LocalNetwork, load_compose
from navdemo.workflow import DemoOptions, service_commands

from .conftest import ROOT, LocalCompose, as_list

ALL_SERVICES = (
    "vicra-sim",
    "tracker-server",
    "tracker-server-hw",
    "registration-service",
    "registration-service-hw",
)
SESSIONS_MOUNT = "/var/lib/navreg/sessions"


def _console_scripts() -> set[str]:
    data = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    return set(data["project"]["scripts"])


def _options(words: list[str]) -> list[str]:
    return [w for w in words if w.startswith("--")]


def _value(words: list[str], option: str) -> str:
    assert option in words, f"{option} missing from {words}"
    return words[words.index(option) + 1]


def test_services_and_profiles(compose: dict[str, Any]) -> None:
    services = compose["services"]
    assert set(ALL_SERVICES) <= set(services)
    assert services["vicra-sim"]["profiles"] == ["sim"]
    assert services["tracker-server"]["profiles"] == ["sim"]
    assert services["tracker-server-hw"]["profiles"] == ["hardware"]
    assert services["registration-service"]["profiles"] == ["sim"]
    assert services["registration-service-hw"]["profiles"] == ["hardware"]
    # registration-service reaches either tracker variant under the same name
    aliases = services["tracker-server-hw"]["networks"]["default"]["aliases"]
    assert "tracker-server" in aliases


def test_published_ports(compose: dict[str, Any]) -> None:
    services = compose["services"]
    assert "18944:18944" in services["tracker-server"]["ports"]
    assert "18944:18944" in services["tracker-server-hw"]["ports"]
    for name in ("registration-service", "registration-service-hw"):
        assert "18945:18945" in services[name]["ports"]
        assert _value(as_list(services[name]["command"]), "--port") == "18945"
    for name in ("tracker-server", "tracker-server-hw"):
        assert _value(as_list(services[name]["command"]), "--port") == "18944"


def test_services_bind_all_interfaces_in_the_container(compose: dict[str, Any]) -> None:
    services = compose["services"]
    for name in ("tracker-server", "tracker-server-hw", "registration-service", "registration-service-hw"):
        assert _value(as_list(services[name]["command"]), "--host") == "0.0.0.0", name
    sim = as_list(services["vicra-sim"]["command"])
    assert _value(sim, "--tcp") == "0.0.0.0:8765"
    assert _value(sim, "--control").startswith("0.0.0.0:")


def test_tracker_reaches_simulator_over_tcp(compose: dict[str, Any]) -> None:
    services = compose["services"]
    assert _value(as_list(services["tracker-server"]["command"]), "--device") == "socket://vicra-sim:8765"
    assert _value(as_list(services["registration-service"]["command"]), "--tracker") == "tracker-server:18944"


def test_commands_are_console_scripts_and_configs_exist(compose: dict[str, Any], venv_bin: Path) -> None:
    scripts = _console_scripts()
    for name in ALL_SERVICES:
        words = as_list(compose["services"][name]["command"])
        assert words[0] in scripts, f"{name}: {words[0]} is not a console script of the project"
        assert (venv_bin / words[0]).is_file(), f"{name}: {venv_bin / words[0]} is not installed"
        if "--config" in words:
            config = ROOT / _value(words, "--config")
            assert config.is_file(), f"{name}: config {config} does not exist"


def test_command_options_are_known_to_each_program(compose: dict[str, Any], venv_bin: Path) -> None:
    """Every option a compose command uses appears in that program's --help (a typo would exit with 2)."""
    for name in ALL_SERVICES:
        words = as_list(compose["services"][name]["command"])
        result = subprocess.run(
            [str(venv_bin / words[0]), "--help"], capture_output=True, text=True, timeout=60, cwd=ROOT
        )
        assert result.returncode == 0, f"{words[0]} --help failed: {result.stderr}"
        for option in _options(words):
            assert re.search(rf"{re.escape(option)}\b", result.stdout), f"{name}: {words[0]} has no {option}"


def test_hardware_variant(compose: dict[str, Any]) -> None:
    hw = compose["services"]["tracker-server-hw"]
    assert "/dev/ttyUSB0:/dev/ttyUSB0" in hw["devices"]
    assert "dialout" in hw["group_add"]
    words = as_list(hw["command"])
    assert _value(words, "--config") == "configs/vicra.yaml"
    assert _value(words, "--device").startswith("serial:///dev/ttyUSB0")
    # the user's NDI tool files, which configs/vicra.yaml names, come from the host
    mount = "./configs/roms/ndi:/app/configs/roms/ndi:ro"
    assert mount in hw["volumes"]
    assert (ROOT / "configs" / "roms" / "ndi").is_dir()
    # and registration on the cart carries no simulator tip: collection waits for a pivot calibration
    reg = as_list(compose["services"]["registration-service-hw"]["command"])
    assert _value(reg, "--config") == "configs/registration-cart.yaml"
    assert _value(reg, "--tracker") == "tracker-server:18944"
    cart = yaml.safe_load((ROOT / "configs" / "registration-cart.yaml").read_text(encoding="utf-8"))
    assert "tip_calibration" not in cart


def test_health_checks_restart_and_sessions_volume(compose: dict[str, Any]) -> None:
    for name in ALL_SERVICES:
        svc = compose["services"][name]
        test = as_list(svc["healthcheck"]["test"])
        assert test[:4] == ["CMD", "python", "-m", "navdemo.healthcheck"], name
        assert svc["restart"] == "unless-stopped", name
    assert "sessions" in compose["volumes"]
    for name in ("registration-service", "registration-service-hw"):
        reg = compose["services"][name]
        assert f"sessions:{SESSIONS_MOUNT}" in reg["volumes"], name
        assert _value(as_list(reg["command"]), "--session-dir") == SESSIONS_MOUNT, name


def test_health_check_ports_match_the_served_ports(compose: dict[str, Any]) -> None:
    expected = {
        "vicra-sim": "8766",
        "tracker-server": "18944",
        "tracker-server-hw": "18944",
        "registration-service": "18945",
        "registration-service-hw": "18945",
    }
    for name, port in expected.items():
        endpoint = as_list(compose["services"][name]["healthcheck"]["test"])[-1]
        assert endpoint == f"127.0.0.1:{port}", name
    assert _value(as_list(compose["services"]["vicra-sim"]["command"]), "--control") == "0.0.0.0:8766"


def test_navdemo_runs_exactly_the_compose_commands(
    compose: dict[str, Any], venv_bin: Path, tmp_path: Path
) -> None:
    """navdemo's local commands = this test's own rewriting of docker-compose.yml, except the documented
    overrides (--seed for the simulator)."""
    project = load_compose(ROOT / "docker-compose.yml")
    out = tmp_path / "out"
    options = DemoOptions(model=None, landmarks=None, surface_points=10, seed=7, out=out)
    network = LocalNetwork(project, bin_dir=venv_bin, volume_dirs={"sessions": out})
    theirs = service_commands(project, network, options)
    local = LocalCompose(compose, venv_bin, tmp_path / "volumes")
    # use navdemo's port choices so the two rewritings can be compared word for word
    local.ports = dict(network.ports)
    for name in ("vicra-sim", "tracker-server", "registration-service"):
        ours = local.command(name)
        if name == "vicra-sim":
            i = ours.index("--seed")
            ours[i + 1] = "7"
        if name == "registration-service":
            ours[ours.index("--session-dir") + 1] = str(out)
        assert theirs[name] == ours, name


def test_dockerfile() -> None:
    text = (ROOT / "Dockerfile").read_text(encoding="utf-8")
    assert re.search(r"^FROM python:3\.11-slim\b", text, re.M)
    for package in ("libgomp1", "libusb-1.0-0"):
        assert package in text
    assert '".[registration]"' in text
    user = re.findall(r"^USER (\S+)", text, re.M)
    assert user and user[-1] not in ("root", "0")
    assert re.search(r"useradd .*--groups dialout", text)
    assert "COPY configs" in text
    ignore = (ROOT / ".dockerignore").read_text(encoding="utf-8").split()
    assert ".venv" in ignore and ".git" in ignore


@pytest.mark.parametrize("service", ["vicra-sim", "tracker-server", "registration-service"])
def test_every_compose_word_survives_rewriting(
    compose: dict[str, Any], venv_bin: Path, tmp_path: Path, service: str
) -> None:
    """No container host name or volume path is left in a local command."""
    local = LocalCompose(compose, venv_bin, tmp_path / "volumes")
    words = local.command(service)
    text = " ".join(words)
    for host in ("vicra-sim:", "tracker-server:", "0.0.0.0", SESSIONS_MOUNT):
        assert host not in text, f"{service}: {host} left in {words}"
