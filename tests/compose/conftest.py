"""docker-compose.yml run for real: the image built from the Dockerfile, the stack under Docker.

These tests need a Docker engine and a compose CLI (``docker-compose`` 1.29 and/or ``docker compose`` v2).
Without them they are skipped with the reason, except when the environment variable ``CI`` is set: CI
must run them, so there they fail. Each test runs its own compose project (``-p navreg-test-…``) on free
ephemeral host ports and removes it with ``down -v``, checking that nothing is left behind.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest

from navdemo.cart import ComposeStack, compose_generations, docker_available
from navdemo.compose import PROJECT_ROOT

BASE_IMAGE = "python:3.11-slim"
#: pytest's terminal reporter, so that the tests can print what they measured into CI's log.
TERMINAL: dict[str, Any] = {}


_DURATIONS: list[float] = []
_STARTED: list[float] = []


@pytest.fixture(autouse=True)
def _terminal(pytestconfig: pytest.Config) -> Iterator[None]:
    TERMINAL["reporter"] = pytestconfig.pluginmanager.get_plugin("terminalreporter")
    TERMINAL["capture"] = pytestconfig.pluginmanager.get_plugin("capturemanager")
    started = time.monotonic()
    yield
    _DURATIONS.append(time.monotonic() - started)
    _STARTED[1:] = [time.monotonic()]


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if _DURATIONS and _STARTED:
        terminalreporter.write_line(
            f"[compose] {len(_DURATIONS)} compose tests: {sum(_DURATIONS):.0f} s in the tests, "
            f"{_STARTED[-1] - _STARTED[0]:.0f} s from the first one's set-up (the image build) to the last one's end"
        )


def _unavailable(reason: str) -> None:
    if os.environ.get("CI"):
        pytest.fail(f"CI is set but the compose tests cannot run: {reason}", pytrace=False)
    pytest.skip(f"compose test cannot run here: {reason}")


@pytest.fixture(scope="session")
def generations() -> dict[str, list[str]]:
    _STARTED.append(time.monotonic())
    reason = docker_available()
    if reason is not None:
        _unavailable(reason)
    found = compose_generations()
    if not found:
        _unavailable("neither docker-compose (1.x) nor docker compose (v2) is installed")
    if os.environ.get("CI") and len(found) < 2:
        pytest.fail(f"CI runs both compose generations; found only {sorted(found)}", pytrace=False)
    return found


@pytest.fixture(scope="session")
def image(generations: dict[str, list[str]]) -> str:
    """The image built from this checkout's Dockerfile under a tag of this checkout's own (Docker's layer
    cache makes it quick after CI's build of navreg:latest), so that test runs of two checkouts on one
    machine never start each other's code."""
    tag = f"navreg:test-{hashlib.sha1(str(PROJECT_ROOT).encode()).hexdigest()[:10]}"
    if subprocess.run(["docker", "image", "inspect", BASE_IMAGE], capture_output=True).returncode != 0:
        # pulls it, or builds the Debian stand-in where Docker Hub cannot be reached
        subprocess.run(["bash", str(PROJECT_ROOT / ".ci" / "python-base-image.sh")], check=True, timeout=1200)
    done = subprocess.run(
        ["docker", "build", "-q", "-t", tag, str(PROJECT_ROOT)],
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert done.returncode == 0, f"docker build failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return tag


StackFactory = Callable[..., ComposeStack]


@pytest.fixture
def make_stack(
    image: str, generations: dict[str, list[str]], request: pytest.FixtureRequest
) -> Iterator[StackFactory]:
    """``make_stack(generation, overrides=(), **env)``: a compose project of its own (docker-compose.yml plus
    the ``overrides`` files); ``down -v`` at the end, and nothing of it may be left behind."""
    stacks: list[ComposeStack] = []

    def make(generation: str = "v2", overrides: Sequence[Path] = (), **env: str) -> ComposeStack:
        if generation not in generations:
            generation = next(iter(generations))
        name = f"navreg-test-{request.node.name[:20].strip('_-').lower()}-{uuid.uuid4().hex[:6]}"
        name = "".join(c if c.isalnum() or c == "-" else "-" for c in name)
        stack = ComposeStack.with_free_ports(generations[generation], name, {"NAVREG_IMAGE": image, **env})
        stack.files = (*stack.files, *overrides)
        stacks.append(stack)
        return stack

    yield make
    problems = []
    for stack in stacks:
        try:
            stack.down()
        except Exception as exc:  # report, and still check the others
            problems.append(f"{stack.project}: down -v failed: {exc}")
        deadline = time.monotonic() + 20
        while (left := stack.leftovers()) and time.monotonic() < deadline:
            time.sleep(0.5)
        if left:
            problems.append(f"{stack.project}: down -v left {left}")
    assert not problems, problems
