import numpy as np
import pytest

from retnav.data.bins import BinSpec
from retnav.data.labels import bin_labels, goal_image, trajectory_labels
from retnav.errors import DataError


def test_labels_by_hand():
    p = np.array([[1.0, 2.0, 3.0], [1.5, 2.0, 2.0], [2.0, 1.0, 0.5]])
    d = trajectory_labels(p)
    assert np.allclose(d, [[1.0, -1.0, -2.5], [0.5, -1.0, -1.5], [0.0, 0.0, 0.0]])


def test_labels_reject_nan():
    with pytest.raises(DataError, match="NaN"):
        trajectory_labels(np.array([[0, 0, np.nan], [0, 0, 0.0]]))


def test_out_of_range_labels_are_counted_not_clipped():
    spec = BinSpec()
    d = np.array([[0.0, 0.0, -1.0], [9.0, 0.0, -1.0], [0.0, -9.0, 0.5], [0.0, 0.0, -7.0]])
    idx, ok, rep = bin_labels(d, spec)
    assert ok.tolist() == [True, False, False, True]
    assert (rep.out_x, rep.out_y, rep.out_z, rep.out_any) == (1, 1, 1, 2)
    assert np.all(idx[~ok] == -1)
    # z = -7.0 is the lower edge of bin 0 exactly
    assert idx[3, 2] == 0
    # centres of in-range labels are within half a bin of the value
    centres = spec.from_index(idx[ok])
    assert np.all(np.abs(centres - d[ok]) <= spec.width_mm / 2 + 1e-12)


def test_goal_image_is_binary_and_centred():
    g = goal_image(np.array([10.0, 5.0]), (20, 30), radius_px=1.5)
    assert g.dtype == np.uint8 and set(np.unique(g)) == {0, 1}
    ys, xs = np.nonzero(g)
    assert xs.mean() == pytest.approx(10.0) and ys.mean() == pytest.approx(5.0)
