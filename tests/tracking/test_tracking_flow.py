import cv2
import numpy as np
import pytest

from retnav.configs import load
from retnav.errors import ConfigError
from retnav.sim.world import World
from retnav.tracking.flow import FlowConfig, GoalTracker, estimate_shift


def _texture(seed=0, hw=(480, 640)):
    rng = np.random.default_rng(seed)
    img = rng.normal(0, 1, hw).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 2.0)
    return np.clip(128 + 60 * img / img.std(), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("shift", [(0.0, 0.0), (3.3, -1.7), (-7.25, 4.5), (12.0, 9.0)])
def test_recovers_synthetic_translations(shift):
    ref = _texture()
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    cur = cv2.warpAffine(ref, M, ref.shape[::-1], flags=cv2.INTER_CUBIC)
    s = estimate_shift(ref, cur, np.array([320.0, 240.0]))
    assert s.ok and np.allclose(s.shift_px, shift, atol=0.05)


def test_ignores_a_moving_needle_like_occluder():
    ref = _texture(1)
    cur = cv2.warpAffine(ref, np.float32([[1, 0, 2.0], [0, 1, -1.0]]), ref.shape[::-1],
                         flags=cv2.INTER_CUBIC)
    cv2.line(ref, (250, 300), (330, 240), 230, 4)
    cv2.line(cur, (262, 300), (342, 236), 230, 4)  # moves differently from the eye
    s = estimate_shift(ref, cur, np.array([320.0, 240.0]))
    assert np.allclose(s.shift_px, [2.0, -1.0], atol=0.08)


@pytest.fixture(scope="module", params=["open_sky", "intact"])
def world(request):
    w = World(load("render", [f"eye={request.param}", "eye.seed=2"]).world_config())
    w.reset(w.rcm_state(w.default_tip(1.0, (0.5, -0.4))))
    return w


def _render(w, offset=(0.0, 0.0, 0.0)):
    return w.renderer.render(w.state.p, w.state.axis, np.asarray(offset, float), None,
                             w.camera_rng)


def _tracker_at(w, goal):
    tracker = GoalTracker()
    tracker.reset(_render(w), goal)
    return tracker


def _true_shift(w, goal_px, offset):
    g0, _ = w.retina_at_pixels(goal_px[None])
    return w.camera.project(g0[0] + offset) - w.camera.project(g0[0])


def test_rendered_drift_snapshots_within_half_a_pixel(world):
    """The paper's use: one frame before, one after a +-0.25 mm stage move."""
    w = world
    goal = np.array([330.0, 235.0])
    ref = w.renderer.render(w.state.p, w.state.axis, np.zeros(3), None, w.camera_rng)
    rng = np.random.default_rng(5)
    errs = []
    for _ in range(10):
        off = np.r_[rng.uniform(-0.25, 0.25, 2), 0.0]
        cur = w.renderer.render(w.state.p, w.state.axis, off, None, w.camera_rng)
        s = estimate_shift(ref, cur, goal)
        errs.append(np.linalg.norm(s.shift_px - _true_shift(w, goal, off)))
    assert np.median(errs) <= 0.5 and max(errs) < 1.5


def test_continuous_tracking_through_a_1mm_drift(world):
    """Beyond the paper: camera-rate tracking through a smooth 1 mm move, needle in view."""
    w = world
    goal = np.array([330.0, 235.0])
    tracker = _tracker_at(w, goal)
    target = np.array([0.7, -0.7, 0.0])
    errs = []
    for s in np.linspace(0, 1, 25)[1:]:
        off = target * (s**3 * (10 - 15 * s + 6 * s * s))
        frame = w.renderer.render(w.state.p, w.state.axis, off, None, w.camera_rng)
        tracker.update(frame)
        errs.append(np.linalg.norm(tracker.goal_px - goal - _true_shift(w, goal, off)))
    assert np.median(errs) <= 0.5 and errs[-1] <= 0.5


def test_update_before_reset_is_an_error():
    with pytest.raises(ConfigError, match="reset"):
        GoalTracker().update(_texture())


def test_displacement_in_mm_uses_the_mapping():
    ref = _texture(2)
    cur = cv2.warpAffine(ref, np.float32([[1, 0, 4.0], [0, 1, 2.0]]), ref.shape[::-1],
                         flags=cv2.INTER_CUBIC)
    t = GoalTracker(px_to_mm=lambda uv: np.column_stack([uv[:, 0] * 0.025, -uv[:, 1] * 0.025]))
    t.reset(ref, np.array([320.0, 240.0]))
    t.update(cur)
    assert np.allclose(t.displacement_mm(), [0.1, -0.05], atol=0.002)


@pytest.mark.parametrize("angle", [0.0, 1.0, 2.5, 4.0])
def test_reacquires_a_sudden_1500um_jump_within_a_pixel(world, angle):
    """A saccade-like jump: Lucas-Kanade's answer jumps, the global registration against the
    click frame verifies it, and the goal is found again to within 1 px."""
    w = world
    goal = np.array([330.0, 235.0])
    tracker = _tracker_at(w, goal)
    off = 1.5 * np.array([np.cos(angle), np.sin(angle), 0.0])
    tracker.update(_render(w, off))
    assert tracker.locked and tracker.n_reacquired == 1
    assert np.linalg.norm(tracker.goal_px - goal - _true_shift(w, goal, off)) <= 1.0


def test_the_lock_is_lost_on_a_blank_frame_and_regained_after(world):
    w = world
    goal = np.array([330.0, 235.0])
    tracker = _tracker_at(w, goal)
    blank = np.full((w.camera.height, w.camera.width, 3), 90, np.uint8)  # e.g. a bubble
    tracker.update(blank)
    assert not tracker.locked
    np.testing.assert_allclose(tracker.goal_px, goal)  # held where it was last seen
    off = np.array([-0.9, 0.8, 0.0])
    tracker.update(_render(w, off))
    assert tracker.locked
    assert np.linalg.norm(tracker.goal_px - goal - _true_shift(w, goal, off)) <= 1.0




@pytest.mark.parametrize("off_px, regained", [(0.0, True), (7.3, True), (25.0, False)])
def test_reacquisition_accepts_a_registration_a_few_percent_off_the_goals_motion(
        monkeypatch, off_px, regained):
    """After a 118 px jump the global registration answers the mean motion of its window,
    which an intact eye's optics move unevenly: on eye 102 it was 7.3 px from the motion
    near the goal, where Lucas-Kanade refines it, and a fixed 6 px agreement test lost the
    lock for good. Agreement within 6 px + 10 % of the shift holds; 25 px off is refused."""
    import retnav.tracking.flow as flow

    ref = _texture(3)
    goal, t = np.array([320.0, 240.0]), np.array([-108.0, 47.0])
    cur = cv2.warpAffine(ref, np.float32([[1, 0, t[0]], [0, 1, t[1]]]), ref.shape[::-1],
                         flags=cv2.INTER_CUBIC)
    monkeypatch.setattr(flow, "register_global",
                        lambda *a, **k: (t + np.array([off_px, 0.0]), 0.5))
    # no change mask: on this texture a guess 7 px off marks every pixel as changed
    tracker = GoalTracker(FlowConfig(change_threshold=0.0))
    tracker.reset(ref, goal)
    tracker.update(cur)
    assert tracker.n_reacquired == 1 and tracker.locked == regained
    if regained:
        assert np.linalg.norm(tracker.goal_px - goal - t) <= 0.1
