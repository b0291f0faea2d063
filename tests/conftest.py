"""Suite-wide settings and fixtures.

- Recordings that commands write by default go to a temporary folder, not the checkout.
- ``px4_sitl``: real PX4 SITL instances (``tests/px4sitl.py``), skipped with the reason where PX4 is absent;
  the tests that use them (and the six-agent flights) share one pytest-xdist worker, and each has the
  machine to itself while it flies (marker ``machine``, ``tests/machine_lock.py``).
"""

import os
import tempfile

import pytest

from machine_lock import pytest_runtest_protocol, pytest_unconfigure  # noqa: F401 (hooks of this conftest)
from px4sitl import Px4Sitl, px4_dir, skip_reason

# made by the controlling pytest process before it starts its xdist workers, which inherit it
if "COVPHOTO_RUNS_DIR" not in os.environ:
    os.environ["COVPHOTO_RUNS_DIR"] = tempfile.mkdtemp(prefix="covphoto-test-runs-")


def pytest_collection_modifyitems(config, items):
    """The PX4 SITL tests and the six-agent flights run one after another on one pytest-xdist worker
    (``--dist loadgroup``): PX4 locks its instance numbers machine-wide, and each of these flies a fleet of
    real processes in real time, so two at once would fight for the instances and the cores; and while one
    flies, the other worker waits (marker ``machine``)."""
    for item in items:
        if (item.get_closest_marker("px4") is not None or item.get_closest_marker("agents6") is not None
                or "px4_sitl" in getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.xdist_group("fleets"))
            item.add_marker(pytest.mark.machine)


@pytest.fixture
def px4_sitl():
    """A factory ``px4_sitl(n, ready=True, **start_sh_env) -> Px4Sitl`` of started PX4 fleets (ready to arm
    unless ``ready=False``), stopped after the test.

    Only one fleet runs at a time on a machine (PX4 locks per instance number): start one per test.
    """
    if px4_dir() is None:
        pytest.skip(skip_reason())
    started: list[Px4Sitl] = []

    def start(n: int, ready: bool = True, **kw) -> Px4Sitl:
        px4 = Px4Sitl(n, **kw)
        px4.start(wait=ready)  # ready=False: return at once, before the pre-arm checks pass
        started.append(px4)
        return px4

    yield start
    for px4 in reversed(started):
        px4.stop()


@pytest.fixture
def mavproxy():
    """A factory ``mavproxy(masters, outs) -> MavProxy`` of started MAVProxy routers (``tests/mavproxy.py``):
    vehicle ports it listens on, agent ports it sends to; each stopped by its PID after the test."""
    from mavproxy import MavProxy, mavproxy_command

    if mavproxy_command() is None:
        pytest.skip("mavproxy.py not installed (it is in the test extra: pip install -e \".[test]\")")
    started = []

    def start(masters, outs, **kw):
        mp = MavProxy(masters, outs, **kw).start()
        started.append(mp)
        return mp

    yield start
    for mp in reversed(started):
        mp.stop()
