"""``covphoto fly --sim --density learn``: phi learned in flight from real SIFT on the world camera's images.

One short flight (four PX4-like vehicles on the 6 m square, 200 px images: the density samples need the
features' density, not their detail): the learner starts flat, the fleet ends converged over the world's peak
with a settled estimate, the final image set is one image per vehicle, and the recording holds the estimate
as it evolved.  The long measurement flights (phi1 n = 9, phi2 n = 16, 800 px) are bench/bench_learn.py's.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parents[1] / "mission"))
from flying import FAST, PHI1_6M, SQUARE_6M, fast_mission_file  # noqa: E402

from covphoto import Coverage, GaussianMixture, Region, grid_configuration  # noqa: E402
from covphoto.cli import main  # noqa: E402


@pytest.mark.slow
def test_fly_sim_learns_phi_from_sift_and_gathers_over_the_world_peak(capsys, tmp_path):
    rrd = tmp_path / "learn.rrd"
    rc = main(["fly", fast_mission_file(tmp_path / "m.toml"), "--sim", "4", "--density", "learn",
               "--image-size", "200", "--image-dir", str(tmp_path / "images"), "--timeout", "150", "--json",
               "--save", str(rrd)])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["outcome"] == "converged", out["reason"]
    assert out["mission"]["density"] == "learn"
    lr = out["learning"]
    assert lr["settled"] and lr["fits"] >= 3 and lr["failed_images"] == 0
    assert out["samples"] == lr["samples"] == 16 * lr["images"] and lr["images"] >= 4 * 5
    # the world's peak (the mission file's phi1, which the fleet never saw) is where the learned one is
    learned = GaussianMixture.from_dict(out["learned_density"])
    truth = GaussianMixture.from_dict(PHI1_6M)
    assert np.min(np.linalg.norm(learned.means - truth.means[0], axis=1)) < 0.5  # r = 2 m
    # gathered: under the true phi the final configuration beats the uniform grid of four
    square = Region(SQUARE_6M)
    cov = Coverage(square, truth, radius=FAST["radius"])
    assert cov.evaluate(np.array(out["final"])).H_h < cov.evaluate(grid_configuration(square, 4)).H_h
    # the image folder holds the final set, one per vehicle; the learning images are set aside beside it
    caps = out["captures"]
    assert len(caps) == 4 and {c["vehicle"] for c in caps} == set(out["vehicles"])
    folder = Path(out["image_folders"][0])
    assert len(list(folder.glob("*.png"))) == 4
    assert len(list(Path(lr["image_folders"][0]).glob("*.png"))) == lr["images"]
    # the recording holds the estimate over the map as it evolved: flat first, then the learned shape
    from rerun.chunk import RrdReader

    chunks = [c for c in RrdReader(rrd).stream().filter(content="/world/density").to_chunks()
              if c.entity_path == "/world/density"]
    assert chunks and not any(c.is_static for c in chunks)
    colours = [np.array(x) for c in chunks for x in c.to_record_batch().column("Mesh3D:vertex_colors").to_pylist()]
    assert len(colours) >= 3
    assert np.ptp(colours[0], axis=0).max() == 0 and np.ptp(colours[-1], axis=0).max() > 0
