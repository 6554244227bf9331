import numpy as np
import pytest
from simhelpers import make_world, place

from retnav.configs import load
from retnav.errors import ConfigError
from retnav.sim.config import EyeConfig, intact_eye_config
from retnav.sim.eye import Eye


def test_same_seed_same_eye_bit_for_bit():
    a, b = Eye(EyeConfig(seed=7)), Eye(EyeConfig(seed=7))
    assert a.height.tobytes() == b.height.tobytes()
    assert a.albedo.tobytes() == b.albedo.tobytes()
    assert np.array_equal(a.incision, b.incision)


def test_other_seed_other_eye():
    a, b = Eye(EyeConfig(seed=7)), Eye(EyeConfig(seed=8))
    assert not np.allclose(a.semi_axes, b.semi_axes)
    assert np.abs(a.albedo - b.albedo).mean() > 0.02


def test_same_seed_same_frame_bytes():
    frames = []
    for _ in range(2):
        w = make_world("intact", seed=4)
        place(w, 0.7)
        frames.append(w.render(noise=True))
    assert frames[0].tobytes() == frames[1].tobytes()


def test_eye_geometry_is_porcine_sized():
    eye = Eye(EyeConfig(seed=2))
    assert np.all((eye.semi_axes >= 10.5) & (eye.semi_axes <= 12.5))
    # The incision lies on the globe, pars plana: a few mm behind the limbus, well above the retina.
    r = np.linalg.norm(eye.incision - np.array([0, 0, eye.globe_radius]))
    assert r == pytest.approx(eye.globe_radius, abs=1e-9)
    assert 17.0 < eye.incision[2] < 22.0


def test_bumps_make_the_retina_not_an_ellipsoid_but_close():
    eye = Eye(EyeConfig(seed=3))
    gx, gy = eye.height_grid.coords()
    dev = eye.height - eye._ellipsoid_z(gx, gy)
    assert 0.03 < np.abs(dev).max() <= 0.1 + 1e-9


def test_height_grid_matches_analytic_surface():
    eye = Eye(EyeConfig(seed=5))
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-6, 6, 200), rng.uniform(-5, 5, 200)
    assert np.max(np.abs(eye.surface_z(x, y) - eye.surface_z_exact(x, y))) < 2e-4


def test_ray_intersection_lands_on_surface():
    eye = Eye(EyeConfig(seed=5))
    rng = np.random.default_rng(1)
    o = np.column_stack([rng.uniform(-3, 3, 50), rng.uniform(-3, 3, 50), np.full(50, 8.0)])
    d = np.column_stack([rng.uniform(-0.5, 0.5, 50), rng.uniform(-0.5, 0.5, 50), -np.ones(50)])
    p, ok = eye.intersect(o, d)
    assert ok.all()
    assert np.max(np.abs(p[:, 2] - eye.surface_z(p[:, 0], p[:, 1]))) < 1e-7
    # and the hit is on the ray
    t = (p - o) / d
    assert np.allclose(t[:, 0], t[:, 2]) and np.allclose(t[:, 1], t[:, 2])


def test_clearance_sign():
    eye = Eye(EyeConfig(seed=1))
    z = float(eye.surface_z(np.array([0.5]), np.array([0.2]))[0])
    above = eye.clearance(np.array([[0.5, 0.2, z + 0.3]]))[0]
    below = eye.clearance(np.array([[0.5, 0.2, z - 0.2]]))[0]
    assert above == pytest.approx(0.3, rel=0.02) and above > 0
    assert below == pytest.approx(-0.2, rel=0.02) and below < 0


@pytest.mark.parametrize(
    "field,value",
    [("semi_axes_mm", [-1.0, 12.0]), ("kind", "closed_sky"), ("seed", -3), ("bump_height_mm", 2.0)],
)
def test_bad_eye_values_name_the_field(field, value):
    cfg = EyeConfig()
    setattr(cfg, field, value)
    with pytest.raises(ConfigError) as err:
        cfg.validate()
    assert f"eye.{field}" in str(err.value) and repr(value) in str(err.value)


def test_intact_defaults_are_valid_and_match_the_yaml():
    cfg = intact_eye_config()
    cfg.validate()  # raises on a bad value
    yaml_eye = load("render", ["eye=intact"]).eye
    assert cfg.kind == yaml_eye.kind == "intact"
    assert cfg.optics == yaml_eye.optics
    assert cfg.incision_azimuth_deg == yaml_eye.incision_azimuth_deg
    assert (cfg.light.intensity, cfg.light.ambient) == (yaml_eye.light.intensity,
                                                        yaml_eye.light.ambient)
