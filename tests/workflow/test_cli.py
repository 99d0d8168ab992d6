"""Console scripts: --help, --version, exit code 2 naming what is wrong, port in use."""

from __future__ import annotations

import socket
import subprocess
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(60)


def run(exe: Path, *args: str, timeout: float = 30) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=timeout, check=False)


@pytest.mark.parametrize("script", ["registration-service", "regctl"])
def test_help_and_version(venv_bin: Path, script: str) -> None:
    assert run(venv_bin / script, "--help").returncode == 0
    done = run(venv_bin / script, "--version")
    assert done.returncode == 0 and "0." in done.stdout


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--config", "/nonexistent/registration.yaml"], "--config"),
        (["--tracker", "host:notaport"], "--tracker"),
        (["--port", "70000"], "--port"),
    ],
)
def test_service_bad_configuration_exits_2(
    venv_bin: Path, tmp_path: Path, args: list[str], named: str
) -> None:
    done = run(venv_bin / "registration-service", *args, "--session-dir", str(tmp_path))
    assert done.returncode == 2
    assert named in done.stderr


def test_service_bad_config_key_exits_2(venv_bin: Path, tmp_path: Path) -> None:
    config = tmp_path / "c.yaml"
    config.write_text("collection:\n  max_spread_mm: zero\n")
    done = run(venv_bin / "registration-service", "--config", str(config))
    assert done.returncode == 2 and "collection.max_spread_mm" in done.stderr


@pytest.mark.parametrize("problem", ["missing", "empty"])
def test_service_bad_secret_file_exits_2_with_one_line(venv_bin: Path, tmp_path: Path, problem: str) -> None:
    secret = tmp_path / "secret"
    if problem == "empty":
        secret.write_text("\n")
    done = run(
        venv_bin / "registration-service", "--secret-file", str(secret), "--tracker", "127.0.0.1:1",
        "--port", "0", "--panel", "127.0.0.1:0", "--session-dir", str(tmp_path / "sessions"),
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert lines[0].startswith("registration-service: ") and "secret_file" in lines[0], lines
    assert str(secret) in lines[0] and problem.replace("missing", "cannot read") in lines[0], lines


def test_service_port_in_use_exits_1(venv_bin: Path, tmp_path: Path) -> None:
    config = tmp_path / "no-model.yaml"
    config.write_text("model: null\n")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        done = run(
            venv_bin / "registration-service",
            "--config",
            str(config),
            "--port",
            str(port),
            "--tracker",
            "127.0.0.1:1",
            "--session-dir",
            str(tmp_path),
        )
    assert done.returncode == 1 and "cannot serve" in done.stderr


@pytest.mark.parametrize(
    "args",
    [
        ["CollectLandmark", "Index"],
        ["--port", "0", "GetStatus"],
        ["--timeout", "-1", "GetStatus"],
        ["GetStatus", "Name=X"],
    ],
)
def test_regctl_bad_usage_exits_2(venv_bin: Path, args: list[str]) -> None:
    assert run(venv_bin / "regctl", *args).returncode == 2


def test_regctl_without_a_server_exits_3(venv_bin: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    done = run(venv_bin / "regctl", "--port", str(port), "--timeout", "0.5", "--json", "GetStatus")
    assert done.returncode == 3
    assert "cannot connect" in done.stderr
    assert '"NO_REPLY"' in done.stdout


def test_a_second_service_on_the_same_session_dir_exits_2(venv_bin: Path, tmp_path: Path) -> None:
    config = tmp_path / "no-model.yaml"
    config.write_text("model: null\n")
    args = ["--config", str(config), "--port", "0", "--session-dir", str(tmp_path / "sessions")]
    first = subprocess.Popen(
        [str(venv_bin / "registration-service"), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert first.stdout is not None
        assert "listening" in first.stdout.readline()  # the first holds the folder
        second = run(venv_bin / "registration-service", *args)
        assert second.returncode == 2 and "in use by another registration-service" in second.stderr
        assert first.poll() is None
    finally:
        first.terminate()
        first.wait(10)
