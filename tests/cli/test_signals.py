"""covphoto.signals: a stop signal sets the event, from a watcher thread, even while the main thread waits on it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

from covphoto.signals import event_on_signals

# Each round: the main thread polls a fresh event with Event.wait(0) (so it is often inside Event.wait, with
# the event's lock held, when the signal lands) and another thread sends SIGHUP after a random few hundred
# microseconds.  With ``event.set()`` in the handler, the first round or the second hung.
ROUNDS = """
import os, random, signal, sys, threading, time
from covphoto.signals import event_on_signals
for k in range(200):
    stop = threading.Event()
    with event_on_signals(stop, [signal.SIGHUP]) as got:
        threading.Timer(random.uniform(0, 5e-4), os.kill, (os.getpid(), signal.SIGHUP)).start()
        while not stop.is_set():
            stop.wait(0)
    assert got == ["SIGHUP"], (k, got)
print("rounds", k + 1)
"""


def test_a_signal_while_the_main_thread_waits_on_the_event_never_hangs():
    out = subprocess.run([sys.executable, "-c", ROUNDS], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "rounds 200" in out.stdout, out.stderr[-2000:]


def test_the_signal_is_named_said_and_the_old_handler_put_back():
    stop = threading.Event()
    said: list[str] = []
    before = signal.getsignal(signal.SIGHUP)
    with event_on_signals(stop, [signal.SIGHUP, signal.SIGTERM], on_signal=said.append) as got:
        assert signal.getsignal(signal.SIGHUP) is not before
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(10.0)
        os.kill(os.getpid(), signal.SIGHUP)
        deadline = time.monotonic() + 10.0
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
    assert got == ["SIGTERM", "SIGHUP"] and said == got
    assert signal.getsignal(signal.SIGHUP) is before and signal.getsignal(signal.SIGTERM) is not None


def test_off_the_main_thread_it_catches_nothing():
    stop = threading.Event()
    before = signal.getsignal(signal.SIGHUP)
    seen: list[object] = []

    def other() -> None:
        with event_on_signals(stop, [signal.SIGHUP]) as got:
            seen.extend([signal.getsignal(signal.SIGHUP), got])

    t = threading.Thread(target=other)
    t.start()
    t.join()
    assert seen == [before, []] and not stop.is_set()


def test_sigterm_while_an_agent_waits_for_its_vehicle_stops_it_at_once():
    """``covphoto agent`` with nothing on its link: SIGTERM ends the wait for the first heartbeat there and
    then (it used to take effect only at the 20 s connect timeout); exit 130, nothing flew."""
    import json

    from sim import free_udp_ports

    port, = free_udp_ports(1)
    proc = subprocess.Popen(
        [sys.executable, "-m", "covphoto.cli", "agent", "--connect", f"udpin://127.0.0.1:{port}", "--system-id", "1",
         "--region", "0,0,6,6", "--radius", "2", "--origin", "47.397742,8.545594,488", "--json", "--no-rrd"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    seen = ""
    while "waiting for heartbeat on" not in seen:
        line = proc.stderr.readline()
        if not line:
            break
        seen += line
    assert "waiting for heartbeat on" in seen, seen
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, (proc.returncode, err[-2000:])
    res = json.loads(out.strip().splitlines()[-1])
    assert res["outcome"] == "aborted" and res["reason"] == "interrupted", res
    # the stop ended the wait (a wait that ran out would say "no heartbeat within 20 s")
    assert any("stopped while waiting for its heartbeat" in e for e in res["events"]), res["events"]
    assert "Traceback" not in err
