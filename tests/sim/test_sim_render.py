import cv2
import numpy as np
import pytest
from simhelpers import make_world, place

from retnav.sim.render import disc_strip_coverage


def _gap_px(world, clearance, xy=(0.3, -0.2)):
    tip = place(world, clearance, xy)
    shadow, ok = world.shadow_tip()
    assert ok
    return float(np.linalg.norm(world.project(shadow) - world.project(tip)))


def test_shadow_gap_shrinks_monotonically_and_closes_at_contact(any_world):
    heights = [3.0, 2.0, 1.0, 0.5, 0.25, 0.1, 0.05, 0.02, 0.0]
    gaps = [_gap_px(any_world, h) for h in heights]
    assert all(a > b for a, b in zip(gaps, gaps[1:], strict=False)), gaps
    assert gaps[-1] <= 1.0
    assert gaps[0] > 40.0  # a useful cue at working height


def test_shadow_is_drawn_where_geometry_puts_it(any_world):
    """The rendered frame is darker than the background just behind the shadow tip."""
    w = any_world
    tip = place(w, 0.8)
    frame = w.render(noise=False).astype(float)
    bg = w.renderer.background(w.offset, w.minutes).image_u8.astype(float)
    shadow, _ = w.shadow_tip()
    s_px, t_px = w.project(shadow), w.project(tip)
    # Walk 6 px from the shadow tip up the shadow (away from the tip's image, along the
    # shaft's shadow direction, which is the projected direction of the shaft's shadow).
    up = w.renderer.shadow_points((tip - 1.0 * w.state.axis)[None], w.offset)[0][0]
    u_dir = w.project(up) - s_px
    u_dir /= np.linalg.norm(u_dir)
    u, v = np.round(s_px + 6 * u_dir).astype(int)
    darkening = bg[v - 1 : v + 2, u - 1 : u + 2].mean() - frame[v - 1 : v + 2, u - 1 : u + 2].mean()
    assert darkening > 8.0
    # and the needle occludes the retina at its own tip's image
    u, v = np.round(t_px + 4 * (w.project(tip - 0.5 * w.state.axis) - t_px) / np.linalg.norm(
        w.project(tip - 0.5 * w.state.axis) - t_px)).astype(int)
    assert np.abs(frame[v, u] - bg[v, u]).sum() > 20.0


def test_moving_the_light_moves_the_shadow_away_from_it():
    base = make_world("open_sky", seed=2)
    moved = make_world("open_sky", seed=2)
    moved.eye.light_pos = moved.eye.light_pos + np.array([1.0, 0.0, 0.0])
    for w in (base, moved):
        place(w, 1.0)
    s0, _ = base.shadow_tip()
    s1, _ = moved.shadow_tip()
    # The light sits at +x of the tip; moving it further +x (lower grazing) pushes the
    # shadow further toward -x.
    assert s1[0] < s0[0] - 0.02
    assert abs(s1[1] - s0[1]) < 0.05


def test_drift_moves_the_retina_by_the_expected_pixels():
    w = make_world("open_sky", seed=3)
    bg0 = w.renderer.background(np.zeros(3)).image
    d = np.array([0.2, -0.1, 0.0])
    bg1 = w.renderer.background(d).image
    g0 = cv2.cvtColor(bg0, cv2.COLOR_RGB2GRAY).astype(np.float64)
    g1 = cv2.cvtColor(bg1, cv2.COLOR_RGB2GRAY).astype(np.float64)
    win = cv2.createHanningWindow(g0.shape[::-1], cv2.CV_64F)
    (du, dv), _ = cv2.phaseCorrelate(g0, g1, win)
    mmpp = w.camera.mm_per_px_at(0.0)
    # u right = +x, v down = -y; the retina sits ~0-2 mm below z=0, so allow 2 % magnification.
    assert du == pytest.approx(d[0] / mmpp, rel=0.02, abs=0.15)
    assert dv == pytest.approx(-d[1] / mmpp, rel=0.02, abs=0.15)


def test_no_depth_leak_outside_the_needle_and_shadow(any_world):
    """Pixels far from needle and shadow are identical whatever the tip height."""
    w = any_world
    frames = []
    for h in (2.0, 0.3):
        place(w, h)
        frames.append(w.render(noise=False))
    diff = np.any(frames[0] != frames[1], axis=2)
    ys, xs = np.nonzero(diff)
    tip_px = w.project(w.state.p)
    assert diff.mean() < 0.05
    # everything that changed is near the tip or along the shaft/shadow lines, never in the
    # image corner opposite to both
    far = (xs > tip_px[0] + 250) & (ys < tip_px[1] - 180)
    assert not far.any()


def test_disc_strip_coverage_closed_form():
    # Sharp limit: inside = 1, outside = 0; wide disc: fraction ~ 4 r / (pi rho).
    assert disc_strip_coverage(np.array(0.0), np.array(1.0), np.array(1e-6)) == pytest.approx(1)
    assert disc_strip_coverage(np.array(2.0), np.array(1.0), np.array(1e-6)) == pytest.approx(0)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (200000, 2))
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) < 1] * 3.0  # disc of radius 3
    mc = np.mean(np.abs(pts[:, 0] + 0.7) < 0.4)
    assert disc_strip_coverage(np.array(0.7), np.array(0.4), np.array(3.0)) == pytest.approx(
        mc, abs=0.005
    )


def test_intact_view_is_distorted_and_hazier():
    o, i = make_world("open_sky", seed=1), make_world("intact", seed=1)
    # barrel distortion: a point near the corner projects closer to the centre than pinhole
    cam = i.camera
    p = np.array([6.0, 4.5, 0.0])
    K = cam.K
    pin = K[:2, :2] @ np.array([p[0], -p[1]]) / (cam.center[2] - p[2]) + K[:2, 2]
    assert np.linalg.norm(cam.project(p) - K[:2, 2]) < np.linalg.norm(pin - K[:2, 2]) - 5
    # lower contrast in the centre of the view
    c_o = o.renderer.background(np.zeros(3)).image[140:340, 200:440].std()
    c_i = i.renderer.background(np.zeros(3)).image[140:340, 200:440].std()
    assert c_i < c_o
    # haze grows with the minutes since preparation
    b20 = i.renderer.background(np.zeros(3), minutes=20.0).image[200:280, 280:360].std()
    b80 = i.renderer.background(np.zeros(3), minutes=80.0).image[200:280, 280:360].std()
    assert b80 < b20


def test_opencv_model_matches_projection():
    w = make_world("intact", seed=1)
    K, dist = w.camera.opencv_model()
    pts = np.array([[1.0, 2.0, 0.5], [-4.0, 3.0, 1.0], [5.0, -3.5, 0.0]])
    ours = w.camera.project(pts)
    cam_pts = w.camera.to_camera(pts)
    cv, _ = cv2.projectPoints(cam_pts, np.zeros(3), np.zeros(3), K, dist)
    assert np.allclose(ours, cv[:, 0, :], atol=1e-6)
    # and undistortion inverts projection
    rays = w.camera.pixel_rays(ours)
    d = pts - w.camera.center
    assert np.allclose(rays, d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-9)


@pytest.mark.parametrize("kind", ["open_sky", "intact"])
def test_a_reused_background_matches_a_rebuilt_one(kind):
    """camera.background_reuse_mm: a background resampled for an eye moved by up to 0.05 mm
    matches the one rebuilt for that offset (the intact eye's distortion included: its
    shift varies by 20 % over the view), and only full builds are ever resampled."""
    w = make_world(kind, seed=2, background_reuse_mm=0.05)
    r = w.renderer
    src = r.background(np.zeros(3))
    delta = np.array([0.04, -0.03, 0.002])
    moved = r.background(delta)
    assert moved is not src and len(r._sources) == 1  # resampled, not rebuilt
    exact = make_world(kind, seed=2, background_reuse_mm=0.0).renderer.background(delta)
    d = np.abs(moved.image_u8.astype(int) - exact.image_u8.astype(int))[20:-20, 20:-20]
    assert d.mean() < 1.0 and np.percentile(d, 99) <= 8  # DN; the sensor noise is 1.5
    np.testing.assert_allclose(moved.q[20:-20, 20:-20], exact.q[20:-20, 20:-20], atol=1e-3)
    # further than the reuse distance from every full build: rebuilt, and a source itself
    far = r.background(np.array([0.2, 0.0, 0.0]))
    assert len(r._sources) == 2 and r._sources[next(reversed(r._sources))][1] is far
    # never from a resampled one (no compounding): resampled backgrounds are no sources,
    # and a step near `src` is made from it, not built again
    assert all(bg is not moved for _, bg in r._sources.values())
    r.background(np.array([-0.02, 0.01, 0.0]))
    assert len(r._sources) == 2
    # off (0): every new offset is a full build
    w0 = make_world(kind, seed=2, background_reuse_mm=0.0)
    w0.renderer.background(np.zeros(3))
    w0.renderer.background(np.array([0.001, 0.0, 0.0]))
    assert len(w0.renderer._sources) == 2
