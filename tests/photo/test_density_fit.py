"""`covphoto density fit` recovers the world's true peaks from SIFT counts, as the paper builds phi."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from covphoto import GaussianMixture
from covphoto.cli import main


def _survey(tmp: Path, density: str) -> Path:
    out = tmp / f"survey-{density}"
    assert main(["density", "survey", "--density", density, "--grid", "8", "--altitude", "0.4", "--size", "400",
                 "--out", str(out), "--json"]) == 0
    return out


@pytest.mark.slow
@pytest.mark.parametrize("density, k", [("phi1", 1), ("phi2", 3)])
def test_fit_recovers_the_true_peaks(density: str, k: int, tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                     ) -> None:
    survey = _survey(tmp_path, density)
    capsys.readouterr()
    dens = tmp_path / "density.json"
    assert main(["density", "fit", str(survey), "--components", str(k), "-o", str(dens), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["samples"]) == 64 and out["components"] == k
    fitted = GaussianMixture.from_dict(json.loads(dens.read_text()))
    truth = GaussianMixture.preset(density)
    for mu in np.asarray(truth.means):
        err = np.hypot(*(np.asarray(fitted.means) - mu).T).min()
        assert err < 0.04, f"peak {mu} recovered {err * 100:.1f} cm off"
    # plain floor gives (almost) no features: the counts far from every peak are small
    counts = np.array([s["features"] for s in out["samples"]])
    assert counts.max() > 500 and np.sort(counts)[:8].max() <= 10
    # left to choose k itself, the fit finds the world's number of object groups
    P = np.array([[s["east"], s["north"]] for s in out["samples"]])
    assert GaussianMixture.fit(P, counts).components == k


def test_fit_reads_capture_records_and_rejects_missing_geotags(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    survey = tmp_path / "s"
    assert main(["density", "survey", "--density", "phi1", "--grid", "4", "--altitude", "0.6", "--size", "160",
                 "--out", str(survey)]) == 0
    with open(survey / "positions.csv") as fh:
        rows = list(csv.DictReader(fh))
    records = [{"file_url": (survey / r["image"]).resolve().as_uri(), "position": [float(r["east"]),
                float(r["north"])]} for r in rows]
    rec_file = tmp_path / "captures.json"
    rec_file.write_text(json.dumps({"captures": records}))
    capsys.readouterr()
    assert main(["density", "fit", str(survey), "--positions", str(rec_file), "--components", "1",
                 "-o", str(tmp_path / "d.json"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["components"] == 1

    lone = tmp_path / "lone"
    lone.mkdir()
    shutil.copy(survey / rows[0]["image"], lone / "x.png")
    assert main(["density", "fit", str(lone), "-o", str(tmp_path / "e.json")]) == 2
    assert "geotag" in capsys.readouterr().err
    assert main(["density", "fit", str(tmp_path / "nothing-here")]) == 2
