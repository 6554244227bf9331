"""The goal-centred fovea input: views (plain and turned to the light), cache, network, export,
and the chain to navigation."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from retnav.configs import load
from retnav.data.transforms import (
    fovea_pyramid,
    fovea_views,
    light_angle,
    light_geometry,
    std_to_robot,
    to_view_frame,
)
from retnav.errors import ConfigError, DataError
from retnav.model.config import ModelConfig

H, W = 480, 640


def _blob(u0: float, v0: float, sigma: float = 5.0) -> np.ndarray:
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    img = np.exp(-((uu - u0) ** 2 + (vv - v0) ** 2) / (2 * sigma**2))
    return np.repeat((img * 255 + 0.5).astype(np.uint8)[..., None], 3, axis=2)


def _centroid(a: np.ndarray) -> np.ndarray:
    a = a.astype(np.float64)
    y, x = np.mgrid[: a.shape[0], : a.shape[1]]
    return np.array([(a * x).sum(), (a * y).sum()]) / a.sum()


@pytest.mark.parametrize("goal", [(301.3, 217.8), (77.05, 401.6)])
def test_marker_at_the_goal_lands_at_the_view_centre_subpixel(goal) -> None:
    s = 48
    views = fovea_views(_blob(*goal), np.array([goal]), s, (1, 2, 4))
    assert views.shape == (1, 3, s, s, 3) and views.dtype == np.uint8
    for k in range(3):
        c = _centroid(views[0, k, :, :, 0])
        assert np.allclose(c, (s - 1) / 2, atol=0.02), (k, c)


def test_marker_off_the_goal_lands_at_its_offset_scaled_per_level() -> None:
    s, goal, off = 64, np.array([320.25, 240.5]), np.array([6.4, -4.8])
    views = fovea_views(_blob(*(goal + off)), goal[None], s, (1, 2, 4))
    for k, f in enumerate((1, 2, 4)):
        c = _centroid(views[0, k, :, :, 0]) - (s - 1) / 2
        assert np.allclose(c, off / f, atol=0.03), (f, c)


def test_pyramid_shares_levels_and_bad_factors_are_refused() -> None:
    frame = _blob(100.0, 100.0)
    pyr = fovea_pyramid(frame, (1, 2, 4))
    assert [p.shape[:2] for p in pyr] == [(480, 640), (240, 320), (120, 160)]
    g = np.array([[100.0, 100.0], [400.2, 300.7]])
    assert np.array_equal(fovea_views(pyr, g, 32, (1, 2, 4)), fovea_views(frame, g, 32))
    with pytest.raises(ConfigError, match="fovea_factors"):
        fovea_views(frame, g, 32, (2, 1))


def _rot(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


@pytest.mark.parametrize("angle", [0.0, 0.7, -2.0, math.pi])
def test_a_marker_lands_at_its_offset_turned_and_scaled(angle: float) -> None:
    s, goal, off = 48, np.array([300.3, 250.7]), np.array([12.0, -7.0])
    views = fovea_views(_blob(*(goal + off), sigma=2.0), goal[None], s, (1, 2), np.array([angle]))
    for k, f in enumerate((1, 2)):
        c = _centroid(views[0, k, :, :, 0]) - (s - 1) / 2
        assert np.allclose(c, _rot(-angle) @ off / f, atol=0.05), (angle, f, c)


def test_no_turn_is_the_plain_fovea() -> None:
    frame = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    g = np.array([[320.4, 240.6], [100.0, 400.25]])
    plain = fovea_views(frame, g, 32, (1, 2, 4)).astype(int)
    turned = fovea_views(frame, g, 32, (1, 2, 4), np.zeros(2)).astype(int)
    # warpAffine interpolates at 1/32 px, getRectSubPix exactly: a grey level or two apart
    assert np.abs(plain - turned).max() <= 3


def test_the_label_turns_with_the_image() -> None:
    """A point at robot-frame offset d_xy from the goal is drawn at image offset (d_x, -d_y)
    (v runs along -y); in the turned view it appears where the view-frame label says."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        a = rng.uniform(-math.pi, math.pi)
        d = rng.normal(size=(1, 3))
        dv = to_view_frame(d, np.array([a]))
        q = _rot(-a) @ np.array([d[0, 0], -d[0, 1]])  # where the view shows it (u, v)
        assert np.allclose(dv[0, :2], [q[0], -q[1]]) and dv[0, 2] == d[0, 2]
        assert np.allclose(to_view_frame(dv, np.array([a]), inverse=True), d)
        # lengths are kept, and so is the total variance
        sd = np.abs(rng.normal(size=(1, 3)))
        sr = std_to_robot(sd, np.array([a]))
        assert np.isclose((sr[0, :2] ** 2).sum(), (sd[0, :2] ** 2).sum())


def test_light_angle_points_from_the_light_to_the_goal_and_refuses_bad_input() -> None:
    a = light_angle(np.array([[10.0, 10.0], [-5.0, 0.0]]), np.array([0.0, 0.0]))
    assert np.allclose(a, [math.pi / 4, math.pi])
    with pytest.raises(ConfigError, match="light_px"):
        light_angle(np.array([[1.0, 1.0]]), np.array([np.nan, 0.0]))
    with pytest.raises(ConfigError, match="angle"):
        fovea_views(np.zeros((H, W, 3), np.uint8), np.array([[1.0, 1.0]]), 8, (1,),
                    np.zeros(2))


@pytest.mark.parametrize("kind,seed", [("open_sky", 5), ("intact", 7)])
def test_the_shadow_falls_along_the_light_angle_from_the_metadata(kind: str, seed: int) -> None:
    """Geometry: the light pipe's pixel recorded in a shard's metadata gives the direction in
    which the rendered tip's shadow lies from the tip, for a per-seed light pose; the
    navigation's calibrated light pixel (no error) is the same pixel."""
    from retnav.configs import load
    from retnav.data.cache import light_px_from_metadata
    from retnav.data.collect import shard_metadata
    from retnav.nav.sensors import Sensors
    from retnav.sim.world import World

    app = load("collect", [f"eye={kind}", f"eye.seed={seed}"])
    wcfg = app.world_config()
    world = World(wcfg)
    light_px = light_px_from_metadata(shard_metadata(world, wcfg, app.collect, "test"))
    assert np.allclose(light_px, world.project(world.eye.light_pos), atol=1e-6)
    assert np.allclose(Sensors(world).light_px(), light_px, atol=1e-9)
    for xy in ((0.0, 0.0), (1.0, -0.5), (-1.2, 0.8)):
        tip = world.default_tip(1.0, xy)
        world.reset(world.rcm_state(tip))
        shadow, ok = world.shadow_tip()
        assert ok
        tip_px = world.project(tip)
        d_px = world.project(shadow) - tip_px
        want = light_angle(tip_px[None], light_px)[0]
        diff = (math.atan2(d_px[1], d_px[0]) - want + math.pi) % (2 * math.pi) - math.pi
        assert abs(math.degrees(diff)) < 3.0, (xy, math.degrees(diff))
        # Similar triangles: the shadow lies on the ray from the pipe through the tip, so it
        # moves L / (H - z_tip) mm sideways per mm it lies below the tip, away from the pipe,
        # whatever the retina's shape (H: the pipe above the fundus, z = 0 of the eye)...
        horiz, height, log_s = light_geometry(tip[None], world.eye.light_pos)[0]
        lp = world.eye.light_pos
        assert np.isclose(horiz * 10, np.linalg.norm(tip[:2] - lp[:2]), atol=1e-5)
        assert np.isclose(height * 10, lp[2], atol=1e-5)
        assert np.isclose(math.exp(log_s), horiz / height, rtol=1e-5)
        drop = tip[2] - shadow[2]
        side = shadow[:2] - tip[:2]
        assert drop > 0.5
        assert np.isclose(np.linalg.norm(side) / drop, 10 * horiz / (10 * height - tip[2]),
                          rtol=1e-3)
        away = (tip[:2] - lp[:2]) / (10 * horiz)
        assert np.isclose(side @ away, np.linalg.norm(side), rtol=1e-6)
        # ... and the input does not tell the tip's height, which would be the answer itself
        high = tip + np.array([0.0, 0.0, 2.0])
        assert np.array_equal(light_geometry(high[None], lp), light_geometry(tip[None], lp))
    # the navigation's calibrated pipe is what light_px projects
    sensors = Sensors(world, light_error_mm=0.3, light_rng=np.random.default_rng(5))
    assert 0.0 < np.linalg.norm(sensors.light_mm() - world.eye.light_pos) <= 0.3 + 1e-9
    assert np.allclose(world.project(sensors.light_mm()), sensors.light_px(), atol=1e-9)
    # a calibration error moves the pixel by at most its size over the magnification there
    err = Sensors(world, light_error_mm=0.5, light_rng=np.random.default_rng(3)).light_px()
    mm_per_px = float(world.camera.mm_per_px_at(world.eye.light_pos[2] + 0.5))
    assert 0.0 < np.linalg.norm(err - light_px) * mm_per_px <= 0.5 + 1e-6


def test_fovea_net_uses_the_goal_position_planes() -> None:
    from retnav.model.net import build_net

    net = build_net(ModelConfig(fusion="fovea", input_size=32)).eval()
    views = torch.randint(0, 256, (2, 3, 32, 32, 3), dtype=torch.uint8)
    g = torch.tensor([[100.0, 100.0], [500.0, 400.0]])
    with torch.no_grad():
        a = net(views, g)
        b = net(views, g.flip(0))
    assert a[0].shape == (2, 854)
    # Same views, other goal positions: the position planes change the output.
    assert not torch.allclose(a[2], b[2])


def test_light_geometry_is_bounded_and_refuses_bad_input() -> None:
    tips = np.array([[0.0, 0.0, 1.0], [6.0, 8.0, 7.0], [-200.0, 0.0, 9.0]])
    g = light_geometry(tips, np.array([6.0, 8.0, 7.0]))
    assert g.dtype == np.float32 and g.shape == (3, 3)
    assert np.allclose(g[0], [1.0, 0.7, math.log(10 / 7)], atol=1e-6)
    assert np.isclose(g[1, 2], math.log(0.05))  # under the pipe: L / H clipped, finite
    assert np.isclose(g[2, 2], math.log(20.0))
    low = light_geometry(tips, np.array([6.0, 8.0, -3.0]))  # a pipe below the fundus
    assert np.allclose(low[:, 1], 0.1) and np.isfinite(low).all()
    with pytest.raises(ConfigError, match="light_mm"):
        light_geometry(tips, np.array([0.0, np.nan, 1.0]))
    with pytest.raises(DataError, match="not finite"):
        light_geometry(np.array([[0.0, np.inf, 1.0]]), np.zeros(3))


def test_light_conditioned_net_reads_its_planes_and_needs_them() -> None:
    from retnav.model.net import build_net

    with pytest.raises(ConfigError, match="light_cond"):
        ModelConfig(fusion="fovea", input_size=32, light_cond=True).validate()
    net = build_net(ModelConfig(fusion="fovea", input_size=32, fovea_align="light",
                                light_cond=True)).eval()
    views = torch.randint(0, 256, (2, 3, 32, 32, 3), dtype=torch.uint8)
    g = torch.tensor([[100.0, 100.0], [500.0, 400.0]])
    light = torch.tensor([[0.5, 0.6, 0.2], [0.9, 0.3, 1.1]])
    with torch.no_grad():
        a = net(views, g, light)
        b = net(views, g, light.flip(0))
        with pytest.raises(ValueError, match="light_cond"):
            net(views, g)
    assert not torch.allclose(a[2], b[2])


def test_shadow_plane_inverts_the_shadow_law_and_exports(tmp_path) -> None:
    """The tip views' height plane: a shadow s mm down +u of the tip means the height h with
    s = L h / (H - h), the plane rises monotonically with u, is flat along v, and the exported
    graphs carry it (parity) and read it (a light pose that changes only L moves the logits)."""
    from retnav.model.export import export_model, read_sidecar
    from retnav.model.module import RetNavModule
    from retnav.model.net import build_net

    with pytest.raises(ConfigError, match="shadow_plane_mm_per_px"):
        ModelConfig(fusion="fovea", input_size=32, fovea_align="light", light_cond=True,
                    shadow_plane_mm_per_px=0.025).validate()  # no tip views to draw it in
    with pytest.raises(ConfigError, match="shadow_plane_mm_per_px"):
        ModelConfig(fusion="fovea", input_size=32, fovea_align="light", light_cond=True,
                    fovea_tip_factors=[1], shadow_plane_mm_per_px=0.0).validate()
    cfg = ModelConfig(fusion="fovea", input_size=32, fovea_factors=[1, 2, 4],
                      fovea_align="light", light_cond=True, fovea_tip_factors=[1, 2],
                      shadow_plane_mm_per_px=0.025)
    net = build_net(cfg).eval()
    big_l, big_h = 5.0, 8.0
    light = torch.from_numpy(light_geometry(np.zeros((1, 3)), np.array([big_l, 0.0, big_h])))
    p = net._shadow_planes(light, 32)
    assert p.shape == (1, 2, 32, 32) and torch.equal(p[:, :, 0], p[:, :, 17])
    for k, f in enumerate((1, 2)):
        row = p[0, k, 0].double() * 2.0  # mm
        s_mm = (torch.arange(32, dtype=torch.float64) - 15.5) * (f * 0.025)
        ahead = s_mm > 0
        assert torch.allclose(big_l * row[ahead] / (big_h - row[ahead]), s_mm[ahead],
                              atol=1e-5)
        assert torch.allclose(row[~ahead], big_h * s_mm[~ahead] / big_l, atol=1e-5)
        assert bool((row.diff() > 0).all())
    module = RetNavModule(cfg).eval()
    art = export_model(module, tmp_path / "art", cache_manifest_hash=None)
    meta = read_sidecar(art)
    assert meta["model_config"]["shadow_plane_mm_per_px"] == 0.025
    assert max(meta["parity_max_abs"]["onnx"].values()) <= 1e-4
    views = torch.randint(0, 256, (2, 5, 32, 32, 3), dtype=torch.uint8)
    g = torch.tensor([[100.0, 100.0], [500.0, 400.0]])
    lt = torch.tensor([[0.5, 0.8, np.log(5 / 8)]] * 2)
    with torch.no_grad():
        a = net(views, g, lt)
        net.shadow_u_mm.mul_(2.0)  # the same inputs, a plane for twice the magnification
        b = net(views, g, lt)
    assert not torch.allclose(a[2], b[2])


def test_light_conditioned_artifact_reads_the_pipe_and_the_encoders_tip(tmp_path) -> None:
    from retnav.model.export import export_model, load_predictor, read_sidecar
    from retnav.model.module import RetNavModule

    cfg = ModelConfig(fusion="fovea", input_size=32, fovea_align="light", light_cond=True)
    module = RetNavModule(cfg).eval()
    art = export_model(module, tmp_path / "art", cache_manifest_hash=None)
    meta = read_sidecar(art)
    assert meta["fovea"]["light_cond"] is True and meta["inputs"]["light"] == ["n_goals", 3]
    assert max(meta["parity_max_abs"]["onnx"].values()) <= 1e-4
    frame = np.random.default_rng(1).integers(0, 256, (H, W, 3), dtype=np.uint8)
    goals = np.array([[320.0, 240.0], [100.5, 50.25]])
    pipe = np.array([5.0, 2.0, 7.0])
    tip = [np.array([0.0, 0.0, 3.0])]
    for backend in ("onnx", "torchscript"):
        pred = load_predictor(art, backend=backend)
        assert pred.needs_light and pred.needs_tip
        pred.set_light_px(np.array([600.0, 200.0]))
        with pytest.raises(DataError, match="set_light_mm"):
            pred.predict(frame, goals)
        pred.set_light_mm(pipe)
        pred.set_tip_source(lambda: tip[0])
        d, _ = pred.predict(frame, goals)
        a = light_angle(goals, pred.light_px)
        lt = torch.from_numpy(light_geometry(np.repeat(tip[0][None], 2, 0), pipe))
        with torch.no_grad():
            ref, _ = module.predict_mm(
                torch.from_numpy(fovea_views(frame, goals, 32, (1, 2, 4), a)),
                torch.from_numpy(goals).float(), lt)
        assert np.allclose(d, to_view_frame(ref.numpy(), a, inverse=True), atol=1e-4)
        tip[0] = np.array([1.0, -2.0, 5.5])  # the tip moved: the answer reads the new one
        assert not np.allclose(pred.predict(frame, goals)[0], d)
        tip[0] = np.array([0.0, 0.0, 3.0])
    with pytest.raises(ConfigError, match="light_mm"):
        pred.set_light_mm(np.array([1.0, 2.0]))
    # the pipe sits in the eye: moved with the tracked eye, the fovea's turn is unchanged for
    # the moved goals (a translation of both), and it is undone by a zero shift
    shift_px, shift_mm = np.array([30.0, -20.0]), np.array([0.66, -0.44, 0.0])
    pred.follow_eye(shift_px, shift_mm)
    assert np.allclose(pred.light_px, [630.0, 180.0]) and np.allclose(pred.light_mm,
                                                                      pipe + shift_mm)
    assert np.allclose(light_angle(goals + shift_px, pred.light_px),
                       light_angle(goals, np.array([600.0, 200.0])))
    pred.follow_eye(np.zeros(2), np.zeros(3))
    assert np.allclose(pred.light_px, [600.0, 200.0]) and np.allclose(pred.light_mm, pipe)


@pytest.mark.parametrize("angle", [0.0, 0.9])
def test_tip_views_centre_on_the_tip_subpixel_turned_as_the_goal_views(angle: float) -> None:
    from retnav.data.transforms import fovea_input

    s, goal, tip = 48, np.array([[320.25, 240.5]]), np.array([281.7, 263.35])
    frame = _blob(*tip)
    a = np.array([angle])
    views = fovea_input(frame, goal, s, (1, 2, 4), a, (1, 2), tip)
    assert views.shape == (1, 5, s, s, 3)
    assert np.array_equal(views[:, :3], fovea_views(frame, goal, s, (1, 2, 4), a))
    for k in (3, 4):  # the tip views: the marker at their centre, sub-pixel
        c = _centroid(views[0, k, :, :, 0])
        assert np.allclose(c, (s - 1) / 2, atol=0.03), (k, c)
    # the goal's finest view shows the tip at its offset turned by -angle
    q = tip - goal[0]
    co, si = math.cos(angle), math.sin(angle)
    want = np.array([co * q[0] + si * q[1], -si * q[0] + co * q[1]])
    c = _centroid(views[0, 2, :, :, 0]) - (s - 1) / 2
    assert np.allclose(c, want / 4, atol=0.05), c
    with pytest.raises(ConfigError, match="tip_factors"):
        fovea_input(frame, goal, s, (1, 2, 4), a, (1, 3), tip)
    with pytest.raises(DataError, match="tip_px"):
        fovea_input(frame, goal, s, (1, 2, 4), a, (1,), None)
    with pytest.raises(ConfigError, match="fovea_tip_factors"):
        ModelConfig(fusion="fovea", fovea_tip_factors=[8]).validate()
    with pytest.raises(ConfigError, match="fovea_tip_factors"):
        ModelConfig(fusion="early", fovea_factors=[1], fovea_tip_factors=[1]).validate()


def test_tip_view_artifact_reads_the_tip_pixel_source(tmp_path) -> None:
    from retnav.data.transforms import fovea_input
    from retnav.model.export import export_model, load_predictor, read_sidecar
    from retnav.model.module import RetNavModule

    cfg = ModelConfig(fusion="fovea", input_size=32, fovea_align="light",
                      fovea_tip_factors=[1, 2])
    module = RetNavModule(cfg).eval()
    art = export_model(module, tmp_path / "art", cache_manifest_hash=None)
    meta = read_sidecar(art)
    assert meta["fovea"]["tip_factors"] == [1, 2] and meta["inputs"]["image"][1] == 5
    assert max(meta["parity_max_abs"]["onnx"].values()) <= 1e-4
    frame = np.random.default_rng(2).integers(0, 256, (H, W, 3), dtype=np.uint8)
    goals = np.array([[320.0, 240.0], [100.5, 50.25]])
    tip = [np.array([330.5, 250.25])]
    pred = load_predictor(art)
    assert pred.needs_tip_px and pred.n_views == 5
    pred.set_light_px(np.array([600.0, 200.0]))
    with pytest.raises(DataError, match="set_tip_px_source"):
        pred.predict(frame, goals)
    pred.set_tip_px_source(lambda: tip[0])
    d, _ = pred.predict(frame, goals)
    a = light_angle(goals, pred.light_px)
    with torch.no_grad():
        ref, _ = module.predict_mm(
            torch.from_numpy(fovea_input(frame, goals, 32, (1, 2, 4), a, (1, 2), tip[0])),
            torch.from_numpy(goals).float())
    assert np.allclose(d, to_view_frame(ref.numpy(), a, inverse=True), atol=1e-4)
    tip[0] = np.array([200.0, 300.0])  # the tip moved: the answer reads the new pixel
    assert not np.allclose(pred.predict(frame, goals)[0], d)
    tip[0] = np.array([200.0, 300.0, 1.0])  # a 3-D point is not a pixel
    with pytest.raises(DataError, match=r"expected \(2,\) finite px"):
        pred.predict(frame, goals)


def test_fovea_export_parity_and_mismatched_artifacts(tmp_path) -> None:
    from retnav.model.export import export_model, load_predictor, read_sidecar
    from retnav.model.module import RetNavModule

    cfg = ModelConfig(fusion="fovea", input_size=32)
    module = RetNavModule(cfg).eval()
    art = export_model(module, tmp_path / "art", cache_manifest_hash=None)
    meta = read_sidecar(art)
    assert meta["fovea"] == {"factors": [1, 2, 4], "frame_hw": [480, 640], "align": "none",
                            "light_cond": False, "tip_factors": []}
    assert meta["inputs"]["image"] == ["n_goals", 3, 32, 32, 3]
    assert max(meta["parity_max_abs"]["onnx"].values()) <= 1e-4
    frame = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    goals = np.array([[320.0, 240.0], [100.5, 50.25], [600.0, 400.0]])
    views = fovea_views(frame, goals, 32)
    with torch.no_grad():
        ref, _ = module.predict_mm(torch.from_numpy(views), torch.from_numpy(goals).float())
    for backend in ("onnx", "torchscript"):
        pred = load_predictor(art, backend=backend)
        d, sd = pred.predict(frame, goals)
        assert d.shape == sd.shape == (3, 3)
        assert np.allclose(d, ref.numpy(), atol=1e-4)
    with pytest.raises(DataError, match="640x480"):
        pred.predict(frame[:240], np.array([[100.0, 100.0]]))
    # A sidecar whose factors disagree with the graph is refused at load.
    sc = art / "retnav_model.json"
    bad = json.loads(sc.read_text())
    bad["fovea"]["factors"] = [1, 2]
    sc.write_text(json.dumps(bad))
    with pytest.raises(DataError):
        load_predictor(art)


def test_light_aligned_artifact_turns_its_views_and_its_answer_back(tmp_path) -> None:
    from retnav.model.export import export_model, load_predictor
    from retnav.model.module import RetNavModule

    cfg = ModelConfig(fusion="fovea", input_size=32, fovea_align="light")
    module = RetNavModule(cfg).eval()
    art = export_model(module, tmp_path / "art", cache_manifest_hash=None)
    pred = load_predictor(art, backend="onnx")
    assert pred.needs_light
    frame = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    goals = np.array([[320.0, 240.0], [100.5, 50.25]])
    with pytest.raises(DataError, match="set_light_px"):
        pred.predict(frame, goals)
    light = np.array([600.0, 200.0])
    pred.set_light_px(light)
    d, sd = pred.predict(frame, goals)
    a = light_angle(goals, light)
    with torch.no_grad():
        ref, _ = module.predict_mm(torch.from_numpy(fovea_views(frame, goals, 32, (1, 2, 4), a)),
                                   torch.from_numpy(goals).float())
    assert np.allclose(d, to_view_frame(ref.numpy(), a, inverse=True), atol=1e-4)
    assert (sd > 0).all()
    with pytest.raises(ConfigError, match="fovea_align"):
        ModelConfig(fusion="early", fovea_align="light").validate()


@pytest.fixture(scope="module", params=["open_sky", "intact"])
def tiny_fovea_cache(request, tmp_path_factory):
    from retnav.data.cache import prepare_cache
    from retnav.data.collect import collect

    kind = request.param
    out = tmp_path_factory.mktemp(f"fovea_{kind}")
    # the intact kind's cache also holds a view centred on the tip (exactly: no jitter)
    tip = ["prepare.fovea_tip_factors=[1]", "prepare.tip_jitter_px=0"] if kind == "intact" \
        else []
    app = load("collect", [f"eye={kind}", "eye.seed=3", "collect.num_eyes=2",
                           "collect.trajectories_per_eye=3", "collect.workers=1",
                           "collect.progress=false", "collect.speed_mm_s=[3.0,5.0]",
                           "prepare.image_size=32", "prepare.progress=false",
                           "prepare.input=fovea", "prepare.far_stride=2",
                           "prepare.fovea_align=light", *tip])
    collect(app.world_config(), app.collect, str(out), app.eye.seed)
    manifest = prepare_cache(str(out / kind), str(out / "cache"), app.prepare)
    return kind, out / "cache", manifest


def test_fovea_cache_layout(tiny_fovea_cache) -> None:
    from retnav.data.cache import load_cache

    kind, path, manifest = tiny_fovea_cache
    tip = kind == "intact"
    assert manifest["input"] == {"kind": "fovea", "size": 32, "factors": [1, 2, 4],
                                 "align": "light", **({"tip_factors": [1]} if tip else {})}
    cache = load_cache(str(path), input_spec=manifest["input"])
    imgs, d = cache.arrays["images"], cache.arrays["d"]
    assert imgs.shape[1:] == (4 if tip else 3, 32, 32, 3)
    # far_stride=2 thinned the frames beyond 3 mm only.
    r = np.linalg.norm(d, axis=1)
    assert (r < 3.0).sum() > 0 and len(r) < sum(s["n_frames"] for s in manifest["sources"]) * 2
    # the labels were binned in each view's frame; d stays in the robot frame
    a = cache.arrays["angle"]
    assert a.shape == (len(d),) and np.isfinite(a).all()
    ok = cache.arrays["in_range"]
    y = cache.spec.to_index(to_view_frame(d, a))[0]
    assert np.array_equal(y[ok], cache.arrays["y"][ok])
    # the light input is the pipe relative to each sample's tip: goal - d for own-goal rows
    from retnav.data.cache import light_mm_from_metadata
    from retnav.data.mcap_io import read_recording

    src = manifest["sources"][0]
    rec = read_recording(src["path"], with_images=False)
    tips = np.array([st["tip_p"] for st in rec.states])
    light = cache.arrays["light"][:src["n_frames"]]
    want = light_geometry(tips, light_mm_from_metadata(rec.metadata))
    # every cached row is one of the recording's frames: its light row is that frame's
    dist = np.abs(light[:, None, :] - want[None, :, :]).max(axis=2).min(axis=1)
    assert light.shape == (src["n_frames"], 3) and dist.max() < 1e-6
    with pytest.raises(DataError, match="input"):
        load_cache(str(path), input_spec={"kind": "frame", "size": 32})
    if tip:  # the first row's views: the goal's, then one centred on the recorded tip
        import cv2

        from retnav.data.cache import _labels, _sample_plan
        from retnav.data.transforms import fovea_input

        rec = read_recording(src["path"], with_images=True)
        keep, _, goal = _sample_plan(_labels(src["path"], rec), load(
            "collect", ["prepare.fovea_tip_factors=[1]", "prepare.input=fovea"]).prepare, rec)
        rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(rec.images[keep[0]], np.uint8),
                                        cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        want = fovea_input(rgb, goal[:1], 32, (1, 2, 4), a[:1], (1,),
                           rec.states[keep[0]]["tip_px"])
        assert np.array_equal(imgs[0], want[0])


def test_tiny_fovea_train_export_evaluate_navigate(tiny_fovea_cache, tmp_path) -> None:
    """The whole chain on both eye kinds: a fovea network trains, exports, evaluates and
    drives a navigation trial (its accuracy is not the point at this size)."""
    from retnav.model.export import load_predictor
    from retnav.pipelines import train_export_evaluate

    kind, cache, _ = tiny_fovea_cache
    run = tmp_path / "run"
    # the intact kind's network also reads the light pipe's geometry (model.light_cond) and
    # a view centred on the tip
    light_cond = kind == "intact"
    app = load("train", [f"data.cache_dir={cache}", f"output_dir={run}", "model=resnet18_fovea",
                         "model.input_size=32", "model.fovea_align=light",
                         f"model.light_cond={str(light_cond).lower()}",
                         f"model.fovea_tip_factors={'[1]' if light_cond else '[]'}",
                         # and the tip view's height plane (its export parity is checked)
                         f"model.shadow_plane_mm_per_px={0.022 if light_cond else 'null'}",
                         "trainer.max_epochs=1",
                         "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false",
                         "data.batch_size=8", "eval_max_samples=20", "data.val_fraction=0.34"])
    s = train_export_evaluate(app)
    pred = load_predictor(s["artifact"])
    assert pred.fusion == "fovea" and pred.needs_tip == light_cond == pred.needs_tip_px
    if light_cond:  # a cache from before light.npy is refused before training, saying why
        import shutil

        old = tmp_path / "old_cache"
        shutil.copytree(cache, old, ignore=shutil.ignore_patterns("light.npy"))
        bad = load("train", [f"data.cache_dir={old}", f"output_dir={tmp_path / 'bad'}",
                             "model=resnet18_fovea", "model.input_size=32",
                             "model.fovea_align=light", "model.light_cond=true",
                             "model.fovea_tip_factors=[1]"])
        with pytest.raises(DataError, match="light.npy"):
            train_export_evaluate(bad)
    assert (run / "eval" / "errors.csv").is_file()
    frame = np.zeros((H, W, 3), np.uint8)
    pred.set_light_px(np.array([600.0, 240.0]))
    if light_cond:
        pred.set_light_mm(np.array([6.0, 2.0, 7.0]))
        pred.set_tip_source(lambda: np.array([0.0, 0.0, 3.0]))
        with pytest.raises(DataError, match="set_tip_px_source"):
            pred.predict(frame, np.array([[320.0, 240.0]]))
        pred.set_tip_px_source(lambda: np.array([300.0, 250.0]))
    d, _ = pred.predict(frame, np.array([[320.0, 240.0]]))
    assert d.shape == (1, 3) and np.isfinite(d).all()
    _check_int8(s["artifact"], cache, light_cond)
    from retnav.nav.runner import run_protocol

    protocol = "open_sky_no_cc" if kind == "open_sky" else "intact_no_cc"
    nav = load("navigate", [f"protocol={protocol}", "predictor=network",
                            f"predictor.path={s['artifact']}", "protocol.n_goals=1",
                            f"eye={kind}", "eye.seed=3", f"output_dir={tmp_path / 'nav'}",
                            "progress=false"])
    summary = run_protocol(nav)
    assert summary["n_goals"] == 1
    assert (tmp_path / "nav" / "trials.csv").is_file()
    # the run keeps its resolved config, and it loads back into the schema
    from retnav.nav.config import NavigateApp
    from retnav.runinfo import load_run_config

    assert summary["config_file"] == "config.yaml"
    back = load_run_config(tmp_path / "nav" / "config.yaml", NavigateApp)
    assert back.predictor.path == str(s["artifact"]) and back.eye.kind == kind


def _check_int8(artifact, cache, light_cond: bool) -> None:
    """The int8 graph (retnav-quantize): recorded with its hash, never picked by "auto",
    close to float32 on the cache, refused when corrupt; an int8 evaluation leaves the
    sidecar's variances alone."""
    from retnav.data.cache import load_cache
    from retnav.eval.config import EvaluateApp
    from retnav.eval.evaluate import run_evaluate
    from retnav.model import quantize
    from retnav.model.export import load_predictor, read_sidecar
    from retnav.model.quantize import INT8_FILE, quantize_artifact

    art = Path(artifact).parent if Path(artifact).suffix == ".json" else Path(artifact)
    with pytest.raises(DataError, match="retnav-quantize"):
        load_predictor(art, backend="onnx_int8")
    before = read_sidecar(art)
    entry = quantize_artifact(art, str(cache), n_calibration=16, n_check=12)
    after = read_sidecar(art)
    for fmt in ("torchscript", "onnx"):  # the float32 files and their variances untouched
        assert after["files"][fmt] == before["files"][fmt]
    assert after["sigma2_table"] == before["sigma2_table"]
    assert after["files"]["onnx_int8"]["path"] == INT8_FILE and after["quantization"] == entry
    assert entry["vs_float32"]["n_samples"] == 12

    c = load_cache(str(cache))
    idx = np.arange(min(len(c), 24))
    views = np.asarray(c.arrays["images"][idx])
    goals = np.asarray(c.arrays["goal_px"][idx], np.float64)
    angle = np.asarray(c.arrays["angle"][idx], np.float64)
    light = np.asarray(c.arrays["light"][idx]) if light_cond else None
    fp32 = load_predictor(art, backend="onnx")
    auto = load_predictor(art)
    q = load_predictor(art, backend="onnx_int8")
    d32, _ = fp32.predict_resized(views, goals, angle, light)
    da, _ = auto.predict_resized(views, goals, angle, light)
    d8, _ = q.predict_resized(views, goals, angle, light)
    np.testing.assert_array_equal(da, d32)  # "auto" is float32
    # int8 moves each axis by a small part of the bins' range (~16 mm): within 0.5 mm
    assert np.isfinite(d8).all() and np.abs(d8 - d32).max() < 0.5
    assert np.abs(d8 - d32).max() > 0  # it is another graph

    ev = EvaluateApp(artifact=str(art), backend="onnx_int8", max_samples=20,
                     output_dir=str(art.parent / "eval_int8"), progress=False).validate()
    text = (art / "retnav_model.json").read_text()
    summary = run_evaluate(ev)
    assert summary["sidecar_written"] is False and (art / "retnav_model.json").read_text() == text

    # a cache with other views is refused; a graph that reads non-finite d replaces nothing
    other = art.parent / "other_views_cache"
    shutil.copytree(cache, other)
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["input"]["factors"] = [*manifest["input"]["factors"], 16]
    (other / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match="input"):
        quantize_artifact(art, str(other), n_calibration=4, n_check=4)
    graph = (art / INT8_FILE).read_bytes()
    nan = {"n_samples": 4, **{k: [math.nan] * 3 for k in ("mean_abs_mm", "p99_abs_mm",
                                                           "max_abs_mm")}}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(quantize, "_parity", lambda *_: nan)
        with pytest.raises(DataError, match="non-finite"):
            quantize_artifact(art, str(cache), n_calibration=4, n_check=4)
    assert (art / INT8_FILE).read_bytes() == graph
    assert (art / "retnav_model.json").read_text() == text
    assert not [p.name for p in art.iterdir() if p.name.startswith(".")]

    (art / INT8_FILE).write_bytes((art / INT8_FILE).read_bytes()[:-16] + b"0" * 16)
    with pytest.raises(DataError, match="SHA-256"):
        load_predictor(art, backend="onnx_int8")
