import json
import subprocess
import sys

import numpy as np
import pytest

from covphoto import Coverage, GaussianMixture, InputError, Region, grid_configuration, plan, random_configuration
from covphoto.files import save_density

SQUARE = Region.rectangle(0.0, 0.0, 1.5, 1.5)


def covphoto(*args, check=True):
    proc = subprocess.run([sys.executable, "-m", "covphoto.cli", *args], capture_output=True, text=True, timeout=600)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


@pytest.mark.slow
@pytest.mark.parametrize("name, n", [("phi1", 9), ("phi1", 16), ("phi2", 16), ("phi2", 20)])
def test_paper_scenarios_end_to_end(name, n, brute_force):
    out = json.loads(covphoto("plan", "--density", name, "--agents", str(n), "--radius", "0.5", "--seed", "1", "--json").stdout)
    assert set(out) >= {"region", "radius", "diameter", "beta", "density", "initial", "final", "steps",
                        "converged", "costs", "history", "baselines"}
    assert out["converged"] and len(out["final"]) == n
    P = np.array(out["final"])
    assert SQUARE.contains(P).all()
    # The reported costs agree with an independent brute-force integration.
    phi = GaussianMixture.from_dict(out["density"])
    Hh, Hg = brute_force(SQUARE, phi, 0.5, P, G=900)
    assert out["costs"]["H_h"] == pytest.approx(Hh, rel=0.01)
    assert out["costs"]["H_g"] == pytest.approx(Hg, rel=0.01)
    # Lemma 2 along the whole history.
    b2 = out["beta"] ** 2
    for hh, hg in zip(out["history"]["H_h"], out["history"]["H_g"]):
        assert hg <= hh < hg / b2
    assert out["history"]["H_h"][-1] == pytest.approx(out["costs"]["H_h"])
    # Beyond the paper: the refined configuration beats both baselines.
    assert out["costs"]["H_h"] < out["baselines"]["grid"]["H_h"]
    assert out["costs"]["H_h"] < out["baselines"]["random"]["H_h"]
    assert out["baselines"]["random"]["positions"] == out["initial"]


def test_paper_controller_descends_hg_and_refinement_descends_hh():
    cov = Coverage(SQUARE, GaussianMixture.preset("phi2"), 0.5, resolution=80)
    P0 = random_configuration(SQUARE, 10, seed=5)
    paper = plan(cov, P0, "paper", max_steps=400)
    assert (paper.stage == 0).all()
    # Euler steps of a gradient flow: H_g falls (up to the raster's resolution).
    assert np.all(np.diff(paper.H_g) <= 1e-6)
    refined = plan(cov, P0, "refined", max_steps=1500)
    s2 = refined.stage == 1
    assert s2.any()
    # The refinement stage only ever accepts lower H_h, and its moves respect the speed limit.
    first = np.flatnonzero(s2)[0]
    assert np.all(np.diff(refined.H_h[first - 1:]) < 0)
    steps = np.linalg.norm(np.diff(refined.positions, axis=0), axis=2)
    assert steps.max() <= 0.5 * refined.dt + 1e-12
    assert refined.H_h[-1] < paper.H_h[-1]


def test_plan_refuses_bad_input():
    cov = Coverage(SQUARE, GaussianMixture.preset("phi1"), 0.5, resolution=40)
    with pytest.raises(InputError, match="outside the region"):
        plan(cov, [[0.2, 0.2], [2.0, 0.2]])
    with pytest.raises(InputError, match="unknown controller"):
        plan(cov, [[0.2, 0.2], [1.0, 0.2]], "lloyd")
    with pytest.raises(InputError, match="gain \\* dt"):
        plan(cov, [[0.2, 0.2], [1.0, 0.2]], dt=1.0, gain=2.0)


def test_grid_baseline_shapes():
    for n, shape in [(9, (3, 3)), (16, (4, 4)), (20, None), (7, None)]:
        G = grid_configuration(SQUARE, n)
        assert G.shape == (n, 2) and SQUARE.contains(G).all()
        assert len(np.unique(G.round(9), axis=0)) == n
        if shape:
            assert len(np.unique(G[:, 0].round(9))) == shape[0]
    np.testing.assert_allclose(grid_configuration(SQUARE, 9)[0], [0.25, 0.25])
    hexagon = Region(np.c_[np.cos(np.arange(6) * np.pi / 3), np.sin(np.arange(6) * np.pi / 3)])
    assert hexagon.contains(grid_configuration(hexagon, 12)).all()


def test_random_baseline_is_seeded():
    a, b = random_configuration(SQUARE, 9, 3), random_configuration(SQUARE, 9, 3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, random_configuration(SQUARE, 9, 4))


@pytest.mark.parametrize(
    "args, words",
    [
        (["--agents", "1"], "--agents must be >= 2"),
        (["--radius", "0"], "--radius must be > 0"),
        (["--radius", "-1"], "--radius must be > 0"),
        (["--density", "phi9"], "unknown density 'phi9'"),
        (["--region", "0,0,-1,1"], "xmin < xmax"),
    ],
)
def test_cli_bad_input_one_line(args, words):
    proc = covphoto("plan", *args, "--json", check=False)
    assert proc.returncode == 2
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], proc.stderr


def test_cli_agent_outside_region_and_bad_density_file(tmp_path):
    init = tmp_path / "init.json"
    init.write_text(json.dumps([[0.2, 0.2], [0.5, 1.7], [1.0, 1.0]]))
    proc = covphoto("plan", "--initial", str(init), check=False)
    assert proc.returncode == 2 and "agent 1" in proc.stderr and "outside the region" in proc.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("floor = 0.1\n[[components]]\namplitude = 1.0\nmean = [0.5, 0.5]\nsigma = -0.2\n")
    proc = covphoto("plan", "--density", str(bad), check=False)
    assert proc.returncode == 2 and "components[0].sigma must be > 0" in proc.stderr
    neg = tmp_path / "neg.json"
    neg.write_text(json.dumps({"floor": 0.1, "components": [{"amplitude": -2, "mean": [0.5, 0.5], "sigma": 0.2}]}))
    proc = covphoto("plan", "--density", str(neg), check=False)
    assert proc.returncode == 2 and "components[0].amplitude must be >= 0" in proc.stderr


def test_cli_density_file_and_initial_round_trip(tmp_path):
    phi = GaussianMixture.preset("phi2")
    path = save_density(tmp_path / "phi.toml", phi)
    init = tmp_path / "init.csv"
    init.write_text("x,y\n0.2,0.2\n1.3,0.3\n0.7,1.2\n0.4,1.0\n")
    out = json.loads(covphoto("plan", "--density", str(path), "--initial", str(init), "--controller", "paper",
                              "--steps", "50", "--resolution", "60", "--json").stdout)
    assert out["density"] == phi.to_dict()
    assert out["initial"] == [[0.2, 0.2], [1.3, 0.3], [0.7, 1.2], [0.4, 1.0]]
    assert out["steps"] <= 50 and set(out["history"]["stage"]) == {0}
    text = covphoto("plan", "--initial", str(init), "--steps", "20", "--resolution", "60").stdout
    assert "uniform grid" in text and "H_g/beta^2" in text
