import numpy as np
import pytest

from covphoto import GaussianMixture, InputError


def test_presets_shape_and_values():
    phi1, phi2 = GaussianMixture.preset("phi1"), GaussianMixture.preset("phi2")
    assert phi1.components == 1 and phi2.components == 3
    peak = phi1.means[0]
    assert phi1([peak])[0] == pytest.approx(phi1.floor + phi1.amplitudes[0])
    # The floor is what is left far from every peak.
    assert phi2([[50.0, 50.0]])[0] == pytest.approx(phi2.floor)
    with pytest.raises(InputError, match="unknown density preset"):
        GaussianMixture.preset("phi3")


def test_round_trip_dict():
    phi = GaussianMixture.preset("phi2")
    again = GaussianMixture.from_dict(phi.to_dict())
    Q = np.random.default_rng(0).uniform(0, 1.5, (100, 2))
    np.testing.assert_array_equal(phi(Q), again(Q))


@pytest.mark.parametrize(
    "d, words",
    [
        ({"components": [{"amplitude": -1, "mean": [0, 0], "sigma": 1}]}, r"components\[0\].amplitude"),
        ({"components": [{"amplitude": 1, "mean": [0, 0], "sigma": 0}]}, r"components\[0\].sigma"),
        ({"components": [{"amplitude": 1, "mean": [0, 0]}]}, r"components\[0\].sigma is missing"),
        ({"components": [{"amplitude": 1, "mean": [0], "sigma": 1}]}, r"mean must be"),
        ({"floor": -1, "components": []}, "floor"),
        ({"floor": 0, "components": []}, "zero everywhere"),
        ({"flor": 0.1}, "unknown field"),
    ],
)
def test_bad_density_names_the_field(d, words):
    with pytest.raises(InputError, match=words):
        GaussianMixture.from_dict(d)


def _samples(phi, n_side=9, noise=0.0, seed=0):
    x = np.linspace(0.05, 1.45, n_side)
    X, Y = np.meshgrid(x, x)
    P = np.c_[X.ravel(), Y.ravel()]
    rng = np.random.default_rng(seed)
    v = phi(P) * 400.0  # feature counts
    return P, np.maximum(v + noise * rng.standard_normal(len(v)), 0)


def test_fit_recovers_three_peaks_and_chooses_k():
    truth = GaussianMixture.preset("phi2")
    P, v = _samples(truth, noise=4.0)
    fit = GaussianMixture.fit(P, v)  # k chosen by BIC
    assert fit.components == 3
    # Match each true peak to its nearest fitted centre.
    d = np.linalg.norm(truth.means[:, None] - fit.means[None], axis=2)
    assert d.min(axis=1).max() < 0.03
    order = d.argmin(axis=1)
    np.testing.assert_allclose(fit.sigmas[order], truth.sigmas, rtol=0.1)
    np.testing.assert_allclose(fit.amplitudes[order] / 400.0, truth.amplitudes, rtol=0.1)


def test_fit_one_peak():
    truth = GaussianMixture.preset("phi1")
    P, v = _samples(truth, noise=2.0, seed=3)
    fit = GaussianMixture.fit(P, v)
    assert fit.components == 1
    assert np.linalg.norm(fit.means[0] - truth.means[0]) < 0.02


def test_fit_refuses_bad_input():
    with pytest.raises(InputError, match="too few"):
        GaussianMixture.fit([[0, 0], [1, 1], [0, 1]], [1, 2, 3], components=1)
    with pytest.raises(InputError, match=">= 0"):
        GaussianMixture.fit(np.eye(2).repeat(5, 0), -np.ones(10))
    with pytest.raises(InputError, match="span an area"):
        GaussianMixture.fit(np.c_[np.arange(10.0), np.zeros(10)], np.ones(10))


def test_auto_k_is_not_fooled_by_non_gaussian_groups():
    # Object groups are not Gaussians: flat-topped bumps at phi2's centres.  BIC alone
    # keeps adding peaks to fit their shape; the automatic choice must still find three.
    truth = GaussianMixture.preset("phi2")
    x = np.linspace(0.05, 1.45, 8)
    X, Y = np.meshgrid(x, x)
    P = np.c_[X.ravel(), Y.ravel()]
    v = np.full(len(P), 20.0)
    for A, mu, s in zip(truth.amplitudes, truth.means, truth.sigmas):
        r = np.linalg.norm(P - mu, axis=1) / (1.5 * s)
        v += 1000 * A / (1 + r**6)
    fit = GaussianMixture.fit(P, v)
    assert fit.components == 3
    d = np.linalg.norm(truth.means[:, None] - fit.means[None], axis=2)
    assert d.min(axis=1).max() < 0.05
