"""The short version of the fault suite (``make faults`` runs the full one and writes BENCHMARKS.md).

One of each fault class against the real processes. What is behaviour is asserted: every run survived,
every rejected message was answered with a reason, no acknowledged point was lost, memory came back after
oversized inputs, the stream came back after each device fault, the well-behaved client kept receiving
during each client-side attack. The speed targets (recovery within 2 s, 95 % of the well-behaved client's
rate, GetStatus p99 within 100 ms) are numbers of a benchmark: here, on a machine shared with other work,
they are only reported; ``make faults`` holds them to their targets.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.faults.suite import QUICK, run_rows, targets

pytestmark = pytest.mark.timeout(400)


def test_quick_fault_suite(tmp_path: Path, igtl_peers: Path) -> None:
    rows = run_rows(QUICK, tmp_path, verbose=False)
    groups = {row.group for row in rows}
    assert groups == {"device", "client", "workflow", "commands"}, groups
    for name, measured, met in targets(rows):
        print(f"fault suite: {name}: {measured}{'' if met else ' (target not met; see make faults)'}")
    for row in rows:
        checks = row.checks()
        for key in ("survived", "answered", "lost", "rss"):
            assert checks.get(key, True), (row.test, key, row)
        if row.device_fault:
            assert row.recovery_s and None not in row.recovery_s, ("the stream never came back", row)
        if row.client_attack:
            assert row.during and row.during[-1] > 0, ("the well-behaved client got nothing", row)
