"""The first hour's small rough edges: each one's command, as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from covphoto import Coverage, GaussianMixture, Region, random_configuration
from covphoto.cli import main


def test_reconstruct_of_an_empty_folder_says_no_model_not_nan(tmp_path: Path, capsys) -> None:
    assert main(["reconstruct", str(tmp_path), "--no-rrd"]) == 0
    out = capsys.readouterr().out
    assert "nan" not in out.lower() and "no model (no images in" in out, out


def test_density_fit_refuses_an_output_it_cannot_write_as_that_format(tmp_path: Path, capsys) -> None:
    for name in ("x.yaml", "x"):
        out = tmp_path / name
        assert main(["density", "fit", str(tmp_path), "-o", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--output" in err[0] and ".toml or .json" in err[0], err
        assert not out.exists()


def test_sim_tello_exit_summary_is_for_a_person() -> None:
    proc = subprocess.run([sys.executable, "-m", "covphoto.cli", "sim-tello", "--drones", "2", "--duration", "0.3",
                           "--camera", "none"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.strip().splitlines()[-2:]
    assert [ln.split(":")[0] for ln in lines] == ["tello1", "tello2"], proc.stderr
    assert all("take-off(s)" in ln and "battery 100 %" in ln and "{" not in ln for ln in lines), lines
    js = subprocess.run([sys.executable, "-m", "covphoto.cli", "sim-tello", "--drones", "1", "--duration", "0.3",
                         "--camera", "none", "--json"], capture_output=True, text=True, timeout=120)
    assert json.loads(js.stderr.strip().splitlines()[-1])["summary"][0]["name"] == "tello1"


def test_coverage_cells_keys_are_plain_ints() -> None:
    cov = Coverage(Region.rectangle(0, 0, 1.5, 1.5), GaussianMixture.preset("phi1"), 0.5)
    cells = cov.cells(random_configuration(cov.region, 9, seed=3))
    assert cells and all(type(i) is int and type(j) is int for i, j in cells), {type(k) for p in cells for k in p}
    assert all(isinstance(v, np.ndarray) for v in cells.values())


MATHS = ("scipy", "numba", "shapely")


def test_the_maths_is_loaded_only_by_what_uses_it() -> None:
    # ``import covphoto`` names its classes lazily: the console script and ``covphoto sim`` start without
    # scipy, numba and shapely (1.2 s of imports), and the names still resolve to the same objects
    code = ("import sys, covphoto, covphoto.cli, sim.cli; loaded = [m for m in %r if m in sys.modules]; "
            "assert not loaded, loaded; from covphoto import Region; from covphoto.region import Region as R; "
            "assert Region is R and 'shapely' in sys.modules; assert 'plan' in dir(covphoto); "
            "import pytest; pytest.raises(AttributeError, getattr, covphoto, 'nothing')" % (MATHS,))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
