"""Progress: counts of the real work, a status line off a terminal, a live bar on one, COLMAP quiet unless -v."""

from __future__ import annotations

import io
import os
import re
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from covphoto import GaussianMixture, progress
from covphoto.photogrammetry import reconstruct
from sim.world.camera import Camera, capture_set, make_renderer
from sim.world.scene import generate_world

CAM = Camera(width=400, height=400)
GLOG = re.compile(r"^[IWEF]\d{8} ", re.M)  # a glog line: I20261215 19:39:10.463029 ...


def run(*args: str, interval: float = 0.2, check: bool = True) -> subprocess.CompletedProcess:
    env = dict(os.environ, COVPHOTO_PROGRESS_INTERVAL=str(interval))
    proc = subprocess.run([sys.executable, "-m", "covphoto.cli", *args], capture_output=True, text=True,
                          timeout=600, env=env)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="module")
def image_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six overlapping nadir images around phi1's peak."""
    phi = GaussianMixture.preset("phi1")
    world = generate_world(phi, seed=0)
    P = np.asarray(phi.means[0]) + np.array([[-0.15, -0.1], [0.0, -0.12], [0.15, -0.1],
                                              [-0.15, 0.1], [0.0, 0.12], [0.15, 0.1]])
    d = tmp_path_factory.mktemp("set")
    capture_set(make_renderer(world, CAM), P, str(d))
    return d


def wait_for(pred, timeout: float = 30.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_task_prints_periodic_status_and_a_last_line_off_a_terminal(monkeypatch) -> None:
    monkeypatch.setenv("COVPHOTO_PROGRESS_INTERVAL", "0.05")
    out = io.StringIO()
    t = progress.Task("work", total=10, unit="items", stream=out, enabled=True)
    t.advance(3)
    t.status("H_h=0.5")
    # the status line comes from the clock, not from advance(): a blocking call in between still shows
    assert wait_for(lambda: "work, 3/10 items (30 %)" in out.getvalue())
    assert "H_h=0.5" in out.getvalue()
    t.phase("matching", total=4, unit="pairs")
    t.set(2)
    assert wait_for(lambda: "work: matching, 2/4 pairs (50 %)" in out.getvalue())
    t.close()
    last = out.getvalue().strip().splitlines()[-1]
    assert last.startswith("work: done (2/4 pairs (50 %)"), last
    n = len(out.getvalue())
    time.sleep(0.2)
    assert len(out.getvalue()) == n  # nothing after close


def test_quiet_task_prints_nothing() -> None:
    out = io.StringIO()
    old = progress.verbosity()
    progress.configure(progress.QUIET)
    try:
        with progress.Task("work", total=3, stream=out) as t:
            t.advance(3)
    finally:
        progress.configure(old)
    assert out.getvalue() == ""


def test_reconstruct_reports_the_real_work_of_each_phase(image_set: Path, tmp_path: Path) -> None:
    calls: list[tuple[str, int, int | None]] = []
    res = reconstruct(image_set, tmp_path / "w", camera_params=CAM.colmap_params,
                      progress=lambda phase, done, total: calls.append((phase, done, total)))
    phases = [c[0] for c in calls]
    assert phases.index("features") < phases.index("matching") < phases.index("mapping")
    last = {p: (d, t) for p, d, t in calls}
    n = res.images
    assert last["features"] == (n, n)
    assert last["matching"] == (n * (n - 1) // 2, n * (n - 1) // 2)
    assert max(d for p, d, _ in calls if p == "mapping") == res.registered
    for p, d, t in calls:  # counts never run past their totals
        assert 0 <= d <= t


def test_reconstruct_keeps_colmap_logs_out_unless_verbose(image_set: Path, tmp_path: Path) -> None:
    quiet = run("reconstruct", str(image_set), "--work-dir", str(tmp_path / "a"), "--no-rrd")
    assert not GLOG.search(quiet.stderr), quiet.stderr[:2000]
    assert "reconstruct" in quiet.stderr and ": done (" in quiet.stderr
    loud = run("-v", "reconstruct", str(image_set), "--work-dir", str(tmp_path / "b"), "--no-rrd")
    assert len(GLOG.findall(loud.stderr)) > 10


def test_plan_in_a_pipe_shows_status_lines_and_quiet_shows_none() -> None:
    # 300 steps once took 0.2 s in CI, within the first 0.2 s interval: no status line before "done"
    proc = run("plan", "--steps", "2000", "--no-rrd", interval=0.05)
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("plan")]
    counts = [int(m.group(1)) for ln in lines if (m := re.match(r"plan, (\d+)/2000 steps", ln))]
    assert counts and counts == sorted(counts), proc.stderr
    assert lines[-1].startswith("plan: done ("), lines
    assert "agents, r = " in proc.stdout and "plan" not in proc.stdout.splitlines()[0]
    q = run("-q", "plan", "--steps", "50", "--no-rrd")
    assert q.stderr == "" and "agents, r = " in q.stdout


def test_compare_in_a_pipe_names_every_stage_with_its_real_count(tmp_path: Path) -> None:
    proc = run("compare", "--agents", "4", "--size", "300", "--steps", "100", "--out", str(tmp_path), "--no-rrd",
               interval=60)
    done = [ln for ln in proc.stderr.splitlines() if ": done (" in ln]
    assert [ln.split(":")[0] for ln in done] == ["plan", "world", "render", "reconstruct random",
                                                  "reconstruct grid", "reconstruct coverage"], proc.stderr
    assert "render: done (12/12 images (100 %)" in proc.stderr
    assert not GLOG.search(proc.stderr)


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs a pseudo-terminal")
def test_plan_on_a_terminal_draws_a_live_bar() -> None:
    import fcntl
    import struct
    import termios

    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    proc = subprocess.Popen([sys.executable, "-m", "covphoto.cli", "plan", "--steps", "200", "--no-rrd"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=slave)
    os.close(slave)
    chunks = []
    while True:
        r, _, _ = select.select([master], [], [], 1.0)
        if r:
            try:
                data = os.read(master, 65536)
            except OSError:
                break
            if not data:
                break
            chunks.append(data)
        elif proc.poll() is not None:
            break
    proc.wait(timeout=300)
    os.close(master)
    screen = b"".join(chunks).decode(errors="replace")
    frames = [f for f in screen.split("\r") if "plan:" in f]
    assert proc.returncode == 0
    assert any(re.search(r"\d+/200", f) for f in frames), screen[-500:]
    assert "|" in screen and "steps/s" in screen  # a tqdm bar with its rate, not status lines
