"""The machine, shared among pytest-xdist workers: a fleet test has it to itself while it flies.

A fleet test (marker ``machine``) flies real processes in real time (PX4 SITL, agents, MAVProxy), whose timing
is what it tests; a real autopilot never shares its processor with the ground's work.  So under xdist every
test holds one lock file shared and a fleet test holds it exclusive: the other worker waits between its
tests while a fleet flies.  A turnstile taken first keeps the worker that asks for the machine whole
from being starved by the other's back-to-back shared holds.

The lock files live in a folder the controlling pytest process makes before it starts its workers (they
inherit its name in ``COVPHOTO_TEST_LOCKS``) and removes at its end.  Without xdist nothing is locked.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

ENV = "COVPHOTO_TEST_LOCKS"
_OWN = ENV not in os.environ
if _OWN:
    os.environ[ENV] = tempfile.mkdtemp(prefix="covphoto-test-locks-")


@contextlib.contextmanager
def machine_lock(exclusive: bool, folder: str | os.PathLike[str] | None = None) -> Iterator[None]:
    """Hold the machine shared with the other workers' tests, or whole (``exclusive``)."""
    base = Path(folder if folder is not None else os.environ[ENV])
    with open(base / "turnstile", "a+b") as gate, open(base / "machine", "a+b") as machine:
        fcntl.flock(gate, fcntl.LOCK_EX)
        try:
            fcntl.flock(machine, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        finally:
            if not exclusive:  # a shared holder lets the next one through; an exclusive one holds the gate
                fcntl.flock(gate, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(machine, fcntl.LOCK_UN)
            if exclusive:
                fcntl.flock(gate, fcntl.LOCK_UN)


@pytest.hookimpl(tryfirst=True, wrapper=True)  # outside pytest-timeout's timer: the wait is not the test's time
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        return (yield)
    with machine_lock(exclusive=item.get_closest_marker("machine") is not None):
        return (yield)


def pytest_unconfigure(config: pytest.Config) -> None:
    if _OWN and not hasattr(config, "workerinput"):
        shutil.rmtree(os.environ[ENV], ignore_errors=True)
