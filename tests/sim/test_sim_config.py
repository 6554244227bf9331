import pytest
from hydra.errors import MissingConfigException

from retnav.configs import load
from retnav.errors import ConfigError


def test_real_configs_compose_for_both_eye_kinds():
    for kind in ("open_sky", "intact"):
        app = load("render", [f"eye={kind}", "eye.seed=3", "tip.clearance_mm=0.5"])
        assert app.eye.kind == kind and app.eye.seed == 3
        assert app.world_config().eye.optics.mm_per_px > 0


def test_unknown_eye_option_lists_the_valid_ones():
    with pytest.raises(MissingConfigException) as err:
        load("render", ["eye=closed_sky"])
    assert "open_sky" in str(err.value) and "intact" in str(err.value)


def test_unknown_eye_kind_value_is_a_config_error():
    with pytest.raises(ConfigError, match=r"eye.kind='foo'.*'open_sky', 'intact'"):
        load("render", ["eye.kind=foo"])


def test_negative_radius_is_a_config_error():
    with pytest.raises(ConfigError, match="eye.semi_axes_mm"):
        load("render", ["eye.semi_axes_mm=[-2.0,11.0]"])
    with pytest.raises(ConfigError, match="robot.needle_radius_mm"):
        load("render", ["robot.needle_radius_mm=-0.05"])


@pytest.mark.parametrize("name, override, key", [
    ("navigate", "+protocol.bogus=1", "protocol.bogus"),
    ("collect", "+eye.light.colour=3", "eye.light.colour"),
    ("train", "+model.depth=34", "model.depth"),
])
def test_a_force_added_key_the_schema_lacks_is_refused_by_name(name, override, key):
    from retnav.configs import load

    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load(name, [override])


@pytest.mark.parametrize("schema, prefix", [
    ("retnav.sim.config:CameraConfig", "camera."),
    ("retnav.sim.config:RobotConfig", "robot."),
    ("retnav.tracking.config:FlowConfig", "tracking."),
])
def test_every_declared_field_rule_names_its_field_and_refuses_a_bool(schema, prefix):
    # Fields declared with retnav.validate.spec carry their rule: the defaults pass, and a
    # bool (which Python counts as an int) or a huge negative value fails naming the field.
    import dataclasses
    import importlib

    mod, _, name = schema.partition(":")
    cls = getattr(importlib.import_module(mod), name)
    cls().validate(prefix)
    ruled = [f.name for f in dataclasses.fields(cls) if "rule" in f.metadata]
    assert len(ruled) == len(dataclasses.fields(cls))  # every field has its rule
    for field in ruled:
        for bad in (True, -1e9):
            with pytest.raises(ConfigError, match=rf"{prefix}{field}\b"):
                cls(**{field: bad}).validate(prefix)


def test_the_control_rate_may_not_exceed_the_simulation_rate():
    from retnav.sim.config import RobotConfig

    RobotConfig(control_rate_hz=1000.0, sim_rate_hz=1000.0).validate()
    with pytest.raises(ConfigError, match=r"robot.control_rate_hz=2000.*robot.sim_rate_hz"):
        RobotConfig(control_rate_hz=2000.0, sim_rate_hz=1000.0).validate()
