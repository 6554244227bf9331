"""The goal-patch probe: it recovers a known, distance-dependent depth bias."""

from __future__ import annotations

import numpy as np
import pytest

from retnav.configs import load
from retnav.errors import ConfigError
from retnav.nav.probe import probe_trials, run_probe
from retnav.nav.runner import Navigator


def _nav(tmp_path):
    return Navigator(load("navigate", ["protocol=intact_mpc_300um", "predictor=oracle",
                                       "protocol.n_goals=1", "progress=false",
                                       f"output_dir={tmp_path}"]))


def test_the_probe_finds_a_bias_where_it_was_put(tmp_path, far_biased) -> None:
    nav = _nav(tmp_path)
    plain = probe_trials(nav, 1, marks_mm=(3.0, 1.0))
    biased = probe_trials(nav, 1, marks_mm=(3.0, 1.0), predictor=far_biased)
    for df in (plain, biased):
        assert list(df["mark_mm"]) == [3.0, 1.0]
        assert (df["distance_mm"] <= df["mark_mm"] + 1e-9).all()
    # the oracle's own modelled error is small and unbiased at both distances
    assert np.abs(plain["bias_z_mm"]).max() < 0.1
    far, near = biased.set_index("mark_mm")["bias_z_mm"].loc[[3.0, 1.0]]
    assert far > 0.6 - 0.1 - abs(plain["bias_z_mm"].iloc[0]) and abs(near) < 0.1


class FrameTimed:
    """The oracle as a network is: its answer about a frame is fixed when the frame is taken.
    The loop predicts the goal pixel alone from each period's frame before the period's
    command moves the tip; asked about more pixels later in that period (the probe, the
    geometry step), this answers for the tip where it was at that prediction."""

    def __init__(self, inner, world) -> None:
        self.inner, self.world, self.tip = inner, world, None

    def predict(self, image, goal_px):
        if len(goal_px) == 1 or self.tip is None:  # the period's goal prediction
            self.tip = self.world.state.p.copy()
        d, s = self.inner.predict(image, goal_px)  # the oracle reads the world's tip now
        return d + (self.world.state.p - self.tip), s


def test_the_probe_scores_a_frame_against_the_world_it_showed(tmp_path) -> None:
    """Through an image-timed oracle the probe reads only the oracle's own small error at
    each mark. Scored against the tip after the period's command, it read the tip's fall in
    one period as a bias: -0.09, -0.09 and -0.03 mm at these marks here, at 15 Hz."""
    nav = _nav(tmp_path)
    df = probe_trials(nav, 1, marks_mm=(2.0, 1.5, 1.0),
                      predictor=lambda inner: FrameTimed(inner, nav.world))
    assert list(df["mark_mm"]) == [2.0, 1.5, 1.0]
    assert np.abs(df["bias_z_mm"]).max() < 0.012, df


def test_marks_must_decrease(tmp_path) -> None:
    with pytest.raises(ConfigError, match="marks_mm"):
        probe_trials(_nav(tmp_path), 1, marks_mm=(1.0, 2.0))


def test_the_probe_writes_a_table_and_a_plot(tmp_path) -> None:
    s = run_probe(load("navigate", ["protocol=intact_mpc_300um", "predictor=oracle",
                                    "protocol.n_goals=1", f"output_dir={tmp_path}",
                                    "progress=false"]))
    assert s["trials"] == 1 and "3" in s["by_mark_mm"]
    assert (tmp_path / "probe.csv").stat().st_size > 0
    assert (tmp_path / "probe.png").read_bytes()[:4] == b"\x89PNG"
