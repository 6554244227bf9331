"""ModelConfig / TrainerConfig validation and the Hydra config groups."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from retnav.data.bins import BinSpec
from retnav.errors import ConfigError
from retnav.model.config import ModelConfig, TrainerConfig, register_configs

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("arch", "resnet50", "model.arch"),
        ("input_size", 16, "model.input_size"),
        ("fusion", "middle", "model.fusion"),
        ("mask", "disc", "model.mask"),
        ("mask_sigma_px", 0.0, "model.mask_sigma_px"),
        ("std", [0.2, 0.0, 0.2], "model.std"),
        ("mean", [0.5, 0.5], "model.mean"),
        ("bin_width_mm", -0.02, "model.bin_width_mm"),
        ("n_bins", [854, 0, 360], "model.n_bins"),
        ("lr", 0.0, "model.lr"),
        ("lr", float("nan"), "model.lr"),
        ("schedule", "step", "model.schedule"),
        ("warmup_frac", 0.9, "model.warmup_frac"),
        ("decode", "median", "model.decode"),
        ("label_sigma_bins", -1.0, "model.label_sigma_bins"),
    ],
)
def test_model_config_rejects_bad_values(field: str, value, match: str) -> None:
    cfg = ModelConfig(**{field: value})
    with pytest.raises(ConfigError, match=match) as exc:
        cfg.validate()
    assert exc.value.valid  # says what would be valid


def test_model_config_defaults_are_the_papers() -> None:
    cfg = ModelConfig().validate()
    assert cfg.bin_spec() == BinSpec()
    assert cfg.input_size == 128 and cfg.fusion == "early" and cfg.mask == "gaussian"
    assert ModelConfig.from_any(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="fields among"):
        ModelConfig.from_any({"input_sise": 64})


@pytest.mark.parametrize(
    ("field", "value"),
    [("accelerator", "quantum"), ("devices", 0), ("devices", "two"), ("precision", "8-bit"),
     ("max_steps", -5), ("num_nodes", 0), ("process_group_backend", "ucc"),
     ("limit_val_batches", 1.5), ("gradient_clip_val", -1.0)],
)
def test_trainer_config_rejects_bad_values(field: str, value) -> None:
    with pytest.raises(ConfigError, match=f"trainer.{field}"):
        TrainerConfig(**{field: value}).validate()


def test_trainer_kwargs_build_a_gloo_ddp_strategy() -> None:
    from lightning.pytorch.strategies import DDPStrategy

    kw = TrainerConfig(accelerator="cpu", devices=2, strategy="ddp",
                       process_group_backend="gloo").trainer_kwargs()
    assert isinstance(kw["strategy"], DDPStrategy)
    assert kw["strategy"]._process_group_backend == "gloo"
    assert "gradient_clip_val" not in kw
    assert TrainerConfig().trainer_kwargs()["strategy"] == "auto"


def test_hydra_groups_compose_validate_and_type_check_overrides() -> None:
    register_configs(ConfigStore.instance())
    with initialize_config_dir(config_dir=str(CONFIGS), version_base=None):
        for model in ("resnet18", "resnet18_late"):
            for trainer in ("cpu", "gpu", "ddp_cpu"):
                cfg = compose(overrides=[f"+model={model}", f"+trainer={trainer}",
                                         "model.input_size=224", "trainer.max_epochs=3"])
                mc = OmegaConf.to_object(cfg.model)
                tc = OmegaConf.to_object(cfg.trainer)
                assert isinstance(mc, ModelConfig) and isinstance(tc, TrainerConfig)
                mc.validate()
                tc.validate()
                assert mc.input_size == 224 and tc.max_epochs == 3
                assert mc.fusion == ("late" if model.endswith("late") else "early")
                # The YAML mirrors the dataclass defaults (except the fusion of the variant).
                assert {k: v for k, v in mc.to_dict().items() if k not in ("input_size",
                        "fusion")} == {k: v for k, v in ModelConfig().to_dict().items()
                                       if k not in ("input_size", "fusion")}
        with pytest.raises(ConfigCompositionException):
            compose(overrides=["+model=resnet18", "model.input_size=abc"])
        with pytest.raises(ConfigCompositionException):
            compose(overrides=["+model=resnet18", "model.no_such_field=1"])
        ddp = OmegaConf.to_object(compose(overrides=["+trainer=ddp_cpu"]).trainer)
        assert ddp.devices == 2 and ddp.strategy == "ddp" and ddp.process_group_backend == "gloo"



def _makefile_prep(name: str) -> list[str]:
    """The CPU recipe's ``PREP_<KIND> :=`` overrides, as make hands them to the shell."""
    import shlex

    text = (CONFIGS.parent / "Makefile").read_text().replace("\\\n", " ")
    var = {ln.split(":=", 1)[0].strip(): ln.split(":=", 1)[1] for ln in text.splitlines()
           if ln.startswith("PREP")}
    line = var[name].replace("$(PREP)", var["PREP"])
    return [a for a in shlex.split(line) if a != "prepare.progress=false"]


@pytest.mark.parametrize(("experiment", "prep", "tip_views"),
                         [("cpu_small", "PREP_OPEN_SKY", 2),
                          ("cpu_small_intact", "PREP_INTACT", 0)])
def test_recipe_cache_and_network_inputs_agree(experiment: str, prep: str, tip_views: int
                                               ) -> None:
    """The Makefile prepares the cache the recipe's network reads, and the demo likewise:
    a mismatch would only surface after collection, at the start of training."""
    from retnav.configs import load
    from retnav.demo import DEMO_MODEL, DEMO_PREPARE

    model = load("train", [f"+experiment={experiment}"]).model
    assert load("prepare", _makefile_prep(prep)).prepare.input_spec() == model.input_spec()
    assert len(model.fovea_tip_factors) == tip_views and model.n_views == 4 + tip_views
    demo = load("train", ["model=resnet18_fovea", *DEMO_MODEL]).model
    assert load("prepare", list(DEMO_PREPARE)).prepare.input_spec() == demo.input_spec()
    # and the check can fail: the other kind's cache does not fit this network
    other = "PREP_INTACT" if prep == "PREP_OPEN_SKY" else "PREP_OPEN_SKY"
    assert load("prepare", _makefile_prep(other)).prepare.input_spec() != model.input_spec()


@pytest.mark.parametrize(("native", "accelerator", "expected"),
                         [(True, "cpu", "bf16-mixed"), (False, "cpu", "32-true"),
                          (True, "gpu", "bf16-mixed"), (False, "gpu", "16-mixed")])
def test_auto_precision_takes_bf16_only_where_the_hardware_has_it(monkeypatch, native,
                                                                  accelerator, expected) -> None:
    """Emulated bf16 is ~10x slower than fp32 on an AVX2 CPU: the recipe's ``auto`` must not
    pick it there; explicit values pass through untouched."""
    from retnav.model import config as mc

    monkeypatch.setattr(mc, "bf16_is_native", lambda acc: native)
    assert mc.resolve_precision("auto", accelerator) == expected
    for explicit in ("32-true", "bf16-mixed", "16-mixed"):
        assert mc.resolve_precision(explicit, accelerator) == explicit
    kw = TrainerConfig(accelerator=accelerator, precision="auto").trainer_kwargs()
    assert kw["precision"] == expected


def _cpu_flags() -> set[str] | None:
    """The x86 CPU's feature flags from /proc/cpuinfo (None where there is none to read)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return None


def test_the_recipes_precision_resolves_on_this_machine() -> None:
    """Both recipes ask for ``auto``. Checked against the kernel's CPU flags, not the
    oneDNN call the code itself makes: with AMX or AVX-512 bf16 it becomes bf16, and on a
    CPU without AVX-512 (emulated bf16, measured 10x slower on an AVX2 EPYC) it stays fp32."""
    import torch

    from retnav.configs import load

    flags = _cpu_flags()
    if flags is None or torch.cuda.is_available():
        pytest.skip("no x86 /proc/cpuinfo flags to check against, or a GPU takes auto")
    if flags & {"amx_bf16", "avx512_bf16"}:
        expected = "bf16-mixed"
    elif not any(f.startswith("avx512") for f in flags):
        expected = "32-true"
    else:
        pytest.skip("AVX-512 without bf16: oneDNN's choice is its own, not fixed by the flags")
    for exp in ("cpu_small", "cpu_small_intact"):
        tr = load("train", [f"+experiment={exp}"]).trainer
        assert tr.precision == "auto"
        assert tr.trainer_kwargs()["precision"] == expected


@pytest.mark.parametrize("override, field", [
    ("n_calibration=0", "n_calibration"), ("n_check=-1", "n_check"), ("seed=-2", "seed"),
    ("cache_dir=/no/such/cache", "cache_dir"), ("artifact=''", "artifact"),
])
def test_quantize_config_composes_and_names_the_bad_field(override: str, field: str) -> None:
    from retnav.configs import load
    from retnav.model.config import QuantizeApp

    ok = load("quantize", ["artifact=data/runs/x/artifact"])
    assert isinstance(ok, QuantizeApp) and ok.n_calibration == 512 and ok.cache_dir is None
    with pytest.raises(ConfigError, match=field):
        load("quantize", [override])


def test_every_backend_is_accepted_where_a_predictor_is_configured() -> None:
    from retnav.configs import load
    from retnav.model.config import BACKENDS

    for b in BACKENDS:
        assert load("evaluate", [f"backend={b}"]).backend == b
        nav = load("navigate", ["predictor=network", "predictor.path=x", f"predictor.backend={b}"])
        assert nav.predictor.backend == b
    for cmd, key in (("evaluate", "backend"), ("navigate", "predictor.backend")):
        extra = ["predictor=network", "predictor.path=x"] if cmd == "navigate" else []
        with pytest.raises(ConfigError, match="onnx_int8"):
            load(cmd, [*extra, f"{key}=int4"])
