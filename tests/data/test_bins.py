"""BinSpec: edges, range flags, round trips, serialisation and coverage."""

from __future__ import annotations

import numpy as np
import pytest

from retnav.data.bins import OUT_OF_RANGE_INDEX, BinSpec
from retnav.errors import ConfigError, DataError


def test_default_spec_is_the_papers_and_covers_the_stated_ranges() -> None:
    spec = BinSpec()
    assert spec.n_bins == (854, 887, 360)
    assert spec.width_mm == 0.02
    np.testing.assert_allclose(spec.lo_mm, (-8.54, -8.87, -7.0))
    np.testing.assert_allclose(spec.hi_mm, (8.54, 8.87, 0.2), atol=1e-12)
    for a in range(3):
        c = spec.centers(a)
        assert c.shape == (spec.n_bins[a],)
        np.testing.assert_allclose(np.diff(c), 0.02, atol=1e-12)
        np.testing.assert_allclose(c[0], spec.lo_mm[a] + 0.01, atol=1e-12)


def test_values_exactly_on_an_edge_go_to_the_upper_bin() -> None:
    spec = BinSpec()
    for a in range(3):
        edges = spec.edges(a)[:-1]  # every lower edge of every bin
        d = np.zeros((edges.size, 3))
        d[:, a] = edges
        # Other axes at a bin centre, safely inside.
        for b in range(3):
            if b != a:
                d[:, b] = spec.centers(b)[spec.n_bins[b] // 2]
        idx, ok = spec.to_index(d)
        assert ok.all()
        np.testing.assert_array_equal(idx[:, a], np.arange(edges.size))
        # Just below an edge is the bin below.
        d2 = d.copy()
        d2[1:, a] = np.nextafter(edges[1:], -np.inf)
        idx2, _ = spec.to_index(d2[1:])
        np.testing.assert_array_equal(idx2[:, a], np.arange(edges.size - 1))


def test_out_of_range_is_flagged_not_clipped() -> None:
    spec = BinSpec()
    hi = np.array(spec.hi_mm)
    lo = np.array(spec.lo_mm)
    d = np.array([
        [0.0, 0.0, -1.0],                 # inside
        [hi[0], 0.0, -1.0],               # the upper edge itself is excluded
        [0.0, lo[1] - 1e-9, -1.0],        # just below the lower edge
        [0.0, 0.0, 0.5],                  # above the retina range
        [np.nan, 0.0, -1.0],              # NaN is never "in range"
        [0.0, np.inf, -1.0],
    ])
    idx, ok = spec.to_index(d)
    np.testing.assert_array_equal(ok, [True, False, False, False, False, False])
    assert (idx[1:] == OUT_OF_RANGE_INDEX).all()
    assert (idx[0] >= 0).all()
    with pytest.raises(DataError, match="row 0"):
        spec.from_index(idx[1:2])


def test_round_trip_index_centre_index_and_centre_error_bound() -> None:
    spec = BinSpec()
    rng = np.random.default_rng(0)
    idx = np.stack([rng.integers(0, n, 5000) for n in spec.n_bins], axis=1)
    centres = spec.from_index(idx)
    back, ok = spec.to_index(centres)
    assert ok.all()
    np.testing.assert_array_equal(back, idx)
    # Any in-range value is within half a bin of its bin centre.
    lo, hi = np.array(spec.lo_mm), np.array(spec.hi_mm)
    d = lo + rng.random((5000, 3)) * (hi - lo)
    k, ok = spec.to_index(d)
    assert ok.all()
    assert np.abs(spec.from_index(k) - d).max() <= 0.01 + 1e-12


def test_validate_rejects_bad_specs() -> None:
    with pytest.raises(ConfigError, match="width_mm"):
        BinSpec(width_mm=0.0)
    with pytest.raises(ConfigError, match="width_mm"):
        BinSpec(width_mm=-0.02)
    with pytest.raises(ConfigError, match="n_bins"):
        BinSpec(n_bins=(10, 0, 10))
    with pytest.raises(ConfigError, match="n_bins"):
        BinSpec(n_bins=(10, 2.5, 10))
    with pytest.raises(ConfigError, match="lo_mm"):
        BinSpec(lo_mm=(0.0, float("nan"), 0.0))
    with pytest.raises(DataError, match=r"\(N, 3\)"):
        BinSpec().to_index(np.zeros((4, 2)))


def test_dict_round_trip_and_stable_digest() -> None:
    spec = BinSpec(lo_mm=(-1.0, -2.0, -3.0), width_mm=0.05, n_bins=(40, 80, 61))
    again = BinSpec.from_dict(spec.to_dict())
    assert again == spec and again.digest() == spec.digest()
    # Lists (as from JSON) give the same, hashable spec.
    assert BinSpec(lo_mm=[-1.0, -2.0, -3.0], width_mm=0.05, n_bins=[40, 80, 61]) == spec
    assert len(spec.digest()) == 16
    assert BinSpec().digest() != spec.digest()
    assert BinSpec(n_bins=(854, 887, 361)).digest() != BinSpec().digest()
    # The digest is a pure function of the values (pinned so it stays stable across runs).
    assert BinSpec().digest() == BinSpec(lo_mm=(-8.54, -8.87, -7.0)).digest()
    with pytest.raises(DataError, match="missing"):
        BinSpec.from_dict({"lo_mm": [0, 0, 0], "width_mm": 0.02})


def test_covering_contains_all_data_with_margin_and_aligned_edges() -> None:
    rng = np.random.default_rng(1)
    d = rng.normal(0.0, 2.0, (2000, 3))
    d[0] = [0.4, -0.2, 0.0]  # a value exactly on a grid edge (0.0 = 0 * w)
    spec = BinSpec.covering(d, width_mm=0.02, margin_mm=0.1)
    _, ok = spec.to_index(d)
    assert ok.all()
    lo, hi = np.array(spec.lo_mm), np.array(spec.hi_mm)
    assert (lo <= d.min(0) - 0.1 + 1e-9).all() and (hi >= d.max(0) + 0.1 - 1e-9).all()
    # Minimal: one bin less on either side would lose the margin.
    assert (lo > d.min(0) - 0.1 - 0.02 - 1e-9).all()
    assert (hi <= d.max(0) + 0.1 + 0.02 + 1e-9).all()
    np.testing.assert_allclose(np.array(spec.lo_mm) / 0.02, np.round(np.array(spec.lo_mm) / 0.02),
                               atol=1e-9)
    # Zero margin with the maximum exactly on an edge still covers it (half-open range).
    e = np.array([[0.0, 0.0, 0.0], [0.2, 0.4, 0.1]])
    assert BinSpec.covering(e, margin_mm=0.0).to_index(e)[1].all()
    with pytest.raises(DataError, match="not finite"):
        BinSpec.covering(np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(ConfigError):
        BinSpec.covering(d, width_mm=0.0)
