"""The xdist machine lock (tests/machine_lock.py): while a ``machine`` test runs, no other test does."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).parent

SUITE = '''
import json, os, time
import pytest

def _run(name, seconds):
    t0 = time.monotonic()
    time.sleep(seconds)
    with open(os.environ["INTERVALS"], "a") as f:
        f.write(json.dumps([name, os.environ.get("PYTEST_XDIST_WORKER"), t0, time.monotonic()]) + "\\n")

@pytest.mark.machine
def test_fleet():
    _run("fleet", 1.5)

@pytest.mark.parametrize("k", range(8))
def test_other(k):
    _run(f"other{k}", 0.4)
'''


def _intervals(tmp_path: Path, conftest: str) -> list[list]:
    (tmp_path / "conftest.py").write_text(conftest)
    (tmp_path / "test_suite.py").write_text(SUITE)
    out = tmp_path / "intervals.jsonl"
    # a clean environment: the outer run's xdist worker and its lock folder must not leak into this one
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("PYTEST_", "COVPHOTO_TEST_LOCKS"))}
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env.update(INTERVALS=str(out), TMPDIR=str(tmp), PYTHONPATH=os.pathsep.join([str(HERE), env.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-m", "pytest", "-n", "2", "-p", "no:cacheprovider", "-q",
                        "-W", "ignore::pytest.PytestUnknownMarkWarning"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    return [json.loads(line) for line in out.read_text().splitlines()]


def _overlapping(rows: list[list]) -> list[str]:
    fleet = next(r for r in rows if r[0] == "fleet")
    return [r[0] for r in rows if r[0] != "fleet" and r[2] < fleet[3] and r[3] > fleet[2]]


@pytest.mark.timeout(240)
def test_no_test_runs_beside_a_machine_test(tmp_path):
    rows = _intervals(tmp_path, "from machine_lock import pytest_runtest_protocol, pytest_unconfigure\n")
    assert len(rows) == 9 and len({r[1] for r in rows}) == 2, rows  # both workers ran tests
    assert _overlapping(rows) == [], rows
    assert list((tmp_path / "tmp").glob("covphoto-test-locks-*")) == []  # the lock folder goes with the run


@pytest.mark.timeout(240)
def test_without_the_lock_the_other_worker_runs_beside_it(tmp_path):
    """The check above can fail: with no lock, the other worker's tests run while the fleet test sleeps."""
    rows = _intervals(tmp_path, "")
    assert _overlapping(rows), rows
