"""Shared by the navigation tests: a predictor with the network's measured far-depth bias."""

from __future__ import annotations

import numpy as np
import pytest


class FarBiased:
    """A predictor plus +``bias`` mm in Z (retina too high) wherever the predicted |d|
    exceeds ``far_mm``: the shape of the network's bias at the geometry step's distance
    (docs/perception.md, "The geometry step again")."""

    def __init__(self, inner, bias: float = 0.6, far_mm: float = 2.5) -> None:
        self.inner, self.bias, self.far_mm = inner, bias, far_mm

    def predict(self, image, goal_px):
        d, s = self.inner.predict(image, goal_px)
        d = d.copy()
        d[:, 2] += np.where(np.linalg.norm(d, axis=1) > self.far_mm, self.bias, 0.0)
        return d, s


@pytest.fixture
def far_biased() -> type[FarBiased]:
    """The :class:`FarBiased` wrapper class (call it with the inner predictor)."""
    return FarBiased
