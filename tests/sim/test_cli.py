"""vicra-sim command line: --help, --version, exit 2 with a message naming what is wrong."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest


def run(venv_bin: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(venv_bin / "vicra-sim"), *args], capture_output=True, text=True, timeout=30)


def test_help_and_version(venv_bin: Path) -> None:
    out = run(venv_bin, "--help")
    assert out.returncode == 0 and "--control" in out.stdout and "--freeze-tag" in out.stdout
    out = run(venv_bin, "--version")
    assert out.returncode == 0 and out.stdout.startswith("vicra-sim ")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((), "--pty"),
        (("--pty", "--tcp", "127.0.0.1:0"), "not allowed"),
        (("--pty", "--model", "/nonexistent.ply"), "/nonexistent.ply"),
        (("--pty", "--rate-hz", "0"), "--rate-hz"),
        (("--pty", "--noise-mm", "-1"), "--noise-mm"),
        (("--tcp", "localhost:notaport"), "--tcp"),
        (("--pty", "--control", "127.0.0.1:99999"), "--control"),
        (("--pty", "--freeze-tag", "a\nb"), "--freeze-tag"),
    ],
)
def test_bad_usage_exits_2(venv_bin: Path, args: tuple[str, ...], message: str) -> None:
    out = run(venv_bin, *args)
    assert out.returncode == 2
    assert message in out.stderr


def test_bad_model_file_exits_2(venv_bin: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.ply"
    bad.write_text("solid nothing\n")
    out = run(venv_bin, "--pty", "--model", str(bad))
    assert out.returncode == 2 and "bad.ply" in out.stderr


def test_cli_default_freeze_tag_matches_the_engine() -> None:
    from vicra_sim import cli, engine

    assert cli.DEFAULT_FREEZE_TAG == engine.DEFAULT_FREEZE_TAG
