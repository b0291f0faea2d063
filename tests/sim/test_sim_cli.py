"""``covphoto sim``: endpoints printed, bad input reported in one line with status 2."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from covphoto.cli import main


def covphoto(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "covphoto.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_json_endpoints_then_exits_after_duration(tmp_path):
    layout = tmp_path / "layout.txt"
    layout.write_text("# east north\n0 0\n5.5 1\n")
    r = covphoto("sim", "--vehicles", "2", "--free-ports", "--duration", "0.5", "--layout", str(layout), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    vs = out["vehicles"]
    assert [v["sysid"] for v in vs] == [1, 2] and vs[1]["start"] == [5.5, 1.0]
    assert vs[0]["mavsdk_url"].startswith("udpin://0.0.0.0:")


@pytest.mark.parametrize("args,word", [
    (["--vehicles", "0"], "--vehicles"),
    (["--home", "47.3"], "--home"),
    (["--param", "MIS_TAKEOFF_ALT"], "--param"),
    (["--param", "NOT_A_PARAM=1"], "NOT_A_PARAM"),
    (["--layout", "/nonexistent/layout.txt"], "--layout"),
    (["--loss", "2"], "--loss"),
])
def test_bad_input_is_one_line_and_status_2(args, word, capsys):
    assert main(["sim", "--free-ports", "--duration", "0", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and word in err[0]


def test_help_documents_the_options():
    r = covphoto("sim", "--help")
    for opt in ("--vehicles", "--layout", "--seed", "--home", "--signing-key-file", "--speed-limit", "--loss",
                "--latency", "--cut-at", "--die-at", "--battery-drain"):
        assert opt in r.stdout
