"""The oracle predictor and its distance-dependent error model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from retnav.errors import ConfigError, DataError
from retnav.model import ErrorModel, OraclePredictor, Predictor

EDGES = (0.0, 0.5, 1.0, 2.0, 4.0, math.inf)


def _truth(scale: float = 0.01):
    # A stand-in world: d grows linearly with the goal pixel (u, v) -> mm.
    def fn(g: np.ndarray) -> np.ndarray:
        return np.stack([g[:, 0] * scale, g[:, 1] * scale, -np.hypot(*g.T) * scale], axis=1)

    return fn


def test_zero_model_returns_the_truth() -> None:
    o = OraclePredictor(_truth(), ErrorModel.zero(), seed=1)
    assert isinstance(o, Predictor)
    g = np.array([[10.0, 20.0], [300.0, 5.5]])
    d, s = o.predict(None, g)
    np.testing.assert_array_equal(d, _truth()(g))
    np.testing.assert_array_equal(s, np.zeros((2, 3)))
    # With a floor on the reported std, the values are still the truth.
    d2, s2 = OraclePredictor(_truth(), None, min_std_mm=0.01).predict(None, g)
    np.testing.assert_array_equal(d2, _truth()(g))
    np.testing.assert_array_equal(s2, np.full((2, 3), 0.01))


def test_table_fit_interpolates_between_group_knots() -> None:
    mean = np.array([[0.0, 0.0, 0.01], [0.0, 0.0, 0.02], [0.0, 0.0, 0.03], [0.0, 0.0, 0.04],
                     [0.0, 0.0, 0.05]])
    std = np.array([[0.01] * 3, [0.02] * 3, [0.04] * 3, [0.08] * 3, [0.16] * 3])
    em = ErrorModel.from_table(EDGES, mean, std)
    np.testing.assert_allclose(em.distance_mm, [0.25, 0.75, 1.5, 3.0, 5.0])
    bias, sd = em.at(np.array([0.0, 0.25, 0.5, 1.5, 2.25, 5.0, 50.0]))
    np.testing.assert_allclose(sd[:, 0], [0.01, 0.01, 0.015, 0.04, 0.06, 0.16, 0.16])
    np.testing.assert_allclose(bias[:, 2], [0.01, 0.01, 0.015, 0.03, 0.035, 0.05, 0.05])
    # Monotone table -> monotone in distance.
    _, s = em.at(np.linspace(0, 8, 200))
    assert (np.diff(s, axis=0) >= 0).all()
    back = ErrorModel.from_dict(em.to_dict())
    np.testing.assert_array_equal(back.std_mm, em.std_mm)


def test_noise_std_and_bias_grow_with_distance_monte_carlo() -> None:
    em = ErrorModel.linear(std_at_0_mm=(0.01, 0.01, 0.02), std_per_mm=(0.02, 0.01, 0.03),
                           bias_per_mm=(0.0, 0.0, 0.01))
    n = 20000
    results = []
    for r in (0.2, 1.0, 4.0):
        # Every goal pixel maps to the same true vector of length r.
        true = np.array([r / math.sqrt(3)] * 3)
        o = OraclePredictor(lambda g, t=true: np.tile(t, (len(g), 1)), em, seed=7)
        d, s = o.predict(None, np.zeros((n, 2)))
        err = d - true
        want_std = np.array([0.01, 0.01, 0.02]) + np.array([0.02, 0.01, 0.03]) * r
        np.testing.assert_allclose(s[0], want_std, rtol=1e-12)
        # Sample std within 4 standard errors (std of a sample std = sigma / sqrt(2n)).
        assert (np.abs(err.std(axis=0) - want_std) < 4 * want_std / math.sqrt(2 * n)).all()
        bias = np.array([0.0, 0.0, 0.01 * r])
        assert (np.abs(err.mean(axis=0) - bias) < 4 * want_std / math.sqrt(n)).all()
        results.append(err.std(axis=0))
    assert (np.diff(np.array(results), axis=0) > 0).all()


def test_seeded_and_reproducible() -> None:
    em = ErrorModel.from_mae(EDGES, np.full((5, 3), 0.05))
    np.testing.assert_allclose(em.std_mm, 0.05 * math.sqrt(math.pi / 2))
    g = np.random.default_rng(0).uniform(0, 100, (50, 2))
    a = OraclePredictor(_truth(), em, seed=3).predict(None, g)[0]
    b = OraclePredictor(_truth(), em, seed=3).predict(None, g)[0]
    c = OraclePredictor(_truth(), em, seed=4).predict(None, g)[0]
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    o = OraclePredictor(_truth(), em, seed=3)
    first = o.predict(None, g)[0]
    o.reset()
    np.testing.assert_array_equal(o.predict(None, g)[0], first)
    # MAE of the Gaussian with that std is the table's MAE.
    big = OraclePredictor(lambda q: np.zeros((len(q), 3)), em, seed=0)
    err = big.predict(None, np.zeros((40000, 2)))[0]
    assert abs(np.abs(err).mean() - 0.05) < 0.002


def test_bad_inputs_raise() -> None:
    with pytest.raises(ConfigError, match="distance_mm"):
        ErrorModel(np.array([1.0, 0.5]), np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ConfigError, match="std_mm"):
        ErrorModel.from_table(EDGES, np.zeros((5, 3)), -np.ones((5, 3)))
    with pytest.raises(ConfigError, match="edges_mm"):
        ErrorModel.from_table((0.0, math.inf, 1.0), np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(DataError, match="truth_fn returned"):
        OraclePredictor(lambda g: np.zeros((len(g), 2))).predict(None, np.zeros((3, 2)))
    with pytest.raises(ConfigError, match="goal_px"):
        OraclePredictor(_truth()).predict(None, np.array([[np.nan, 1.0]]))
    frame = np.zeros((10, 20, 3), np.uint8)
    with pytest.raises(ConfigError, match="inside the 20x10 frame"):
        OraclePredictor(_truth()).predict(frame, np.array([[25.0, 1.0]]))


def test_group_sigma2_lookup_by_distance_group() -> None:
    from retnav.model.predictor import group_sigma2

    table = {"edges_mm": [0, 0.5, 1, 2, 4, "inf"],
             "sigma2_mm2": [[1.0, 1.0, 1.0], [2.0, 2, 2], [3.0, 3, 3], [4.0, 4, 4], [5.0, 5, 5]]}
    r = np.array([0.0, 0.49, 0.5, 1.99, 2.0, 3.9, 4.0, 100.0])
    np.testing.assert_array_equal(group_sigma2(table, r)[:, 0], [1, 1, 2, 3, 4, 4, 5, 5])
    with pytest.raises(DataError, match="sigma2_table"):
        group_sigma2({"edges_mm": [0, 1], "sigma2_mm2": [[1.0, 1.0]]}, r)
