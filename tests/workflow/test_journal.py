"""Journal durability: records survive, a torn last line is dropped, damage elsewhere is an error."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from registration_service.journal import Journal, JournalError, read_journal


def test_append_and_reopen_returns_records_in_order(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    journal, existing = Journal.open(path)
    assert existing == []
    for i in range(5):
        journal.append({"type": "x", "i": i})
    journal.close()
    reopened, records = Journal.open(path)
    reopened.close()
    assert [r["i"] for r in records] == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("cut", [1, 5, 11, 17])
def test_truncated_last_line_is_dropped_and_file_repaired(tmp_path: Path, cut: int) -> None:
    path = tmp_path / "j.jsonl"
    journal, _ = Journal.open(path)
    journal.append({"type": "a", "value": 1})
    journal.append({"type": "b", "value": [1.5, 2.5, 3.5]})
    journal.close()
    data = path.read_bytes()
    first_len = data.index(b"\n") + 1
    path.write_bytes(data[: first_len + cut])  # kill -9 in the middle of the second write

    contents = read_journal(path)
    assert contents.dropped_tail
    assert [r["type"] for r in contents.records] == ["a"]

    journal, records = Journal.open(path)
    assert [r["type"] for r in records] == ["a"]
    journal.append({"type": "c"})
    journal.close()
    lines = path.read_bytes().splitlines()
    assert [json.loads(line)["type"] for line in lines] == ["a", "c"]


def test_complete_object_without_newline_is_not_trusted(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    path.write_bytes(b'{"type":"a"}\n{"type":"b"}')
    contents = read_journal(path)
    assert [r["type"] for r in contents.records] == ["a"]
    assert contents.dropped_tail


def test_corruption_before_the_end_raises(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    path.write_bytes(b'{"type":"a"}\n{"ty\n{"type":"c"}\n')
    with pytest.raises(JournalError, match="corrupt record"):
        read_journal(path)


def test_nan_is_refused_and_file_unchanged(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    journal, _ = Journal.open(path)
    journal.append({"type": "a"})
    before = path.read_bytes()
    with pytest.raises(ValueError):
        journal.append({"type": "b", "value": float("nan")})
    journal.close()
    assert path.read_bytes() == before
