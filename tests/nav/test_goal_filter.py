"""The belief's Kalman filter (``belief.process_noise_mm``): its algebra, and the stop it buys
against a predictor with frame-to-frame depth noise."""

from __future__ import annotations

import numpy as np
import pytest

from retnav.configs import load
from retnav.geometry.sampling import Sigma2Table
from retnav.nav.loop import GoalFilter, last_command
from retnav.nav.runner import Navigator, TrialResult, TrialTrace, protocol_goals


def test_without_process_noise_it_is_the_inverse_variance_weighted_mean() -> None:
    rng = np.random.default_rng(0)
    goals = rng.normal(size=(40, 3))
    var = rng.uniform(0.01, 1.0, size=(40, 3))
    f = GoalFilter(lambda d: var[int(d)], q_mm=0.0)
    for k, g in enumerate(goals):
        out = f.update(g, float(k))
    w = 1.0 / var
    np.testing.assert_allclose(out, (w * goals).sum(0) / w.sum(0), rtol=1e-10)
    np.testing.assert_allclose(f.P, 1.0 / w.sum(0), rtol=1e-10)


def test_its_variance_settles_on_the_riccati_fixed_point() -> None:
    q, r = 0.03, 0.13 ** 2
    f = GoalFilter(lambda d: np.full(3, r), q_mm=q)
    for _ in range(300):
        f.update(np.zeros(3), 0.5)
    # P = (P + q^2) r / (P + q^2 + r)  <=>  P^2 + q^2 P - q^2 r = 0
    p_ss = (-q ** 2 + np.sqrt(q ** 4 + 4 * q ** 2 * r)) / 2
    np.testing.assert_allclose(f.P, p_ss, rtol=1e-9)


def test_it_averages_white_noise_down_and_follows_a_moved_goal() -> None:
    rng = np.random.default_rng(1)
    sigma, q = 0.1, 0.02
    f = GoalFilter(lambda d: np.full(3, sigma ** 2), q_mm=q)
    out = np.array([f.update(rng.normal(0.0, sigma, 3), 0.5) for _ in range(2000)])
    # the steady state's gain K gives a spread of sigma sqrt(K / (2 - K)) for white noise
    p_ss = (-q ** 2 + np.sqrt(q ** 4 + 4 * q ** 2 * sigma ** 2)) / 2
    k = (p_ss + q ** 2) / (p_ss + q ** 2 + sigma ** 2)
    assert np.std(out[100:], axis=0) == pytest.approx(
        np.full(3, sigma * np.sqrt(k / (2 - k))), rel=0.15)
    assert np.all(np.std(out[100:], axis=0) < 0.4 * sigma)
    # a goal that moves 1 mm is followed within a few memory lengths
    for _ in range(int(10 / k)):
        g = f.update(np.array([0.0, 0.0, 1.0]), 0.5)
    assert g[2] == pytest.approx(1.0, abs=0.01)


def test_a_far_noisy_frame_moves_it_less_than_a_near_one() -> None:
    var = {0: np.full(3, 0.01), 1: np.full(3, 0.4)}
    moved = {}
    for group in (0, 1):
        f = GoalFilter(lambda d: var[int(d)], q_mm=0.02)
        f.update(np.zeros(3), 0.0)
        moved[group] = f.update(np.ones(3), float(group))[2]
    assert 0.0 < moved[1] < 0.2 * moved[0]


class _DepthNoise:
    """The oracle's goal with independent Gaussian noise in Z per frame (sigma mm): the
    network's frame-to-frame spread near the goal (docs/perception.md)."""

    def __init__(self, inner, sigma: float, seed: int) -> None:
        self.inner, self.sigma = inner, sigma
        self.rng = np.random.default_rng(seed)

    def predict(self, image, goal_px):
        d, s = self.inner.predict(image, goal_px)
        if len(goal_px) == 1:
            d = d.copy()
            d[:, 2] += self.rng.normal(0.0, self.sigma)
        return d, s


@pytest.mark.parametrize("protocol", ["intact_mpc_300um"])
def test_the_filter_stops_the_tip_nearer_the_stop_height_under_depth_noise(tmp_path,
                                                                          protocol) -> None:
    """The stop rule fires on the first frame that reads under 0.3 mm: with 0.1 mm of noise
    per frame that is, frame by frame, well before the tip is there (it stops high, by about
    the noise); the filtered belief stops it nearer 0.3 mm."""
    sigma = 0.1
    err = {}
    for q in ("null", "0.03"):
        app = load("navigate", [f"protocol={protocol}", "predictor=oracle", "protocol.n_goals=3",
                                f"output_dir={tmp_path / q}", "progress=false",
                                f"belief.process_noise_mm={q}"])
        nav = Navigator(app)
        nav.sigma2 = Sigma2Table.constant(np.array([1e-4, 1e-4, sigma ** 2]))
        e = []
        for i, g in enumerate(protocol_goals(app.protocol, nav.world.camera)[:3]):
            res, tr = TrialResult(protocol, i, *g), TrialTrace(goal_px=g)
            pred = _DepthNoise(nav.predictor_for_trial(i), sigma, seed=i)
            run = nav.begin(i, g, res, tr, predictor=pred)
            nav.finish(run, last_command(run.periods))
            assert res.status == "reached" and not res.hit, res
            e.append(res.final_clearance_mm - app.protocol.stop_height_mm)
        err[q] = np.abs(e)
    assert np.mean(err["null"]) > 0.06, err          # the first passage: stopped high
    assert np.mean(err["0.03"]) < 0.5 * np.mean(err["null"]), err


def test_a_bad_process_noise_is_refused(tmp_path) -> None:
    from retnav.errors import ConfigError

    with pytest.raises(ConfigError, match="belief.process_noise_mm"):
        load("navigate", ["belief.process_noise_mm=-0.1", f"output_dir={tmp_path}"])


class _Predictor:
    def __init__(self, d: np.ndarray) -> None:
        self.d = np.asarray(d, float)

    def predict(self, image, goal_px):
        return self.d[None].copy(), None


class _Tracker:
    locked = True


def test_while_the_lock_is_lost_the_filter_keeps_its_goal() -> None:
    """The goal pixel of a lost lock shows where the eye was: its reading (here 1 mm off)
    must not enter the filter, whose memory would carry it past the re-acquisition."""
    from retnav.nav.loop import LoopState, _predict_goal

    f = GoalFilter(lambda d: np.full(3, 0.01), q_mm=0.01)
    tracker = _Tracker()
    loop = LoopState(_Predictor([0.0, 0.0, -1.0]), None, tracker, np.zeros(3), goal_filter=f)
    tip, frame, g_px, disp = np.array([0.0, 0.0, 2.0]), np.zeros((4, 4, 3)), np.zeros(2), \
        np.array([0.2, -0.1])
    for _ in range(5):
        before = _predict_goal(loop, frame, g_px, tip, 0.0, disp)
    np.testing.assert_allclose(before, [0.0, 0.0, 1.0], atol=1e-12)
    tracker.locked = False
    loop.predictor = _Predictor([1.0, 0.0, -1.0])
    for _ in range(5):
        held = _predict_goal(loop, frame, g_px, tip, 0.0, disp)
    np.testing.assert_allclose(held, before, atol=1e-12)
    tracker.locked = True  # regained: the readings count again
    assert _predict_goal(loop, frame, g_px, tip, 0.0, disp)[0] > before[0] + 0.1
