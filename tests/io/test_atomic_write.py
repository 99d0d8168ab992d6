"""Atomic replacement keeps readers safe and leaves readable files."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from registration_service.io.atomic import atomic_write_bytes, atomic_write_text


def test_new_file_is_readable_by_others_and_replacement_keeps_mode(tmp_path: Path) -> None:
    path = tmp_path / "report.json"
    atomic_write_text(path, "one")
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    os.chmod(path, 0o600)
    atomic_write_bytes(path, b"two")
    assert path.read_bytes() == b"two" and stat.S_IMODE(path.stat().st_mode) == 0o600
    assert [p.name for p in tmp_path.iterdir()] == ["report.json"]


def test_failed_write_leaves_old_file_and_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "t.h5"
    atomic_write_bytes(path, b"old")

    with pytest.raises(TypeError):
        atomic_write_bytes(path, "not bytes")  # type: ignore[arg-type]
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["t.h5"]


def test_missing_folder_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        atomic_write_text(tmp_path / "absent" / "x.json", "{}")
