"""Configuration dataclasses of the network and of the Lightning trainer.

:class:`ModelConfig` and :class:`TrainerConfig` back the Hydra config groups ``model`` and
``trainer`` (``configs/model/*.yaml``, ``configs/trainer/*.yaml``); :func:`register_configs`
stores them in a ConfigStore as the schemas ``model/model_schema`` and
``trainer/trainer_schema`` that those YAML files name in their defaults lists. Every value
is checked by ``validate()``, which raises :class:`ConfigError` naming the field, the value
and what would be valid.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field
from typing import Any

from retnav import validate as check
from retnav.data.bins import BinSpec
from retnav.data.config import FOVEA_ALIGNS, DataConfig
from retnav.errors import ConfigError

ARCHS = ("resnet18",)
FUSIONS = ("early", "late", "fovea")
MASKS = ("gaussian", "binary")
SCHEDULES = ("cosine", "onecycle", "constant", "time_cosine")
DECODES = ("expectation", "argmax")
# How load_predictor runs an artifact (retnav.model.export): "onnx_int8" is the int8 graph
# that retnav.model.quantize adds; "auto" never picks it.
BACKENDS = ("auto", "torchscript", "onnx", "onnx_int8")
PRECISIONS = (
    "auto", "32-true", "32", "16-mixed", "16", "bf16-mixed", "bf16", "64-true", "64",
    "transformer-engine", "16-true", "bf16-true",
)

ACCELERATORS = ("auto", "cpu", "gpu", "cuda", "mps", "tpu")


def _on_cuda(accelerator: str) -> bool:
    """Whether ``accelerator`` trains on a CUDA device (``auto`` takes one when present)."""
    import torch

    return accelerator in ("gpu", "cuda") or (accelerator == "auto" and torch.cuda.is_available())


def bf16_is_native(accelerator: str) -> bool:
    """True when ``accelerator``'s device computes bf16 in hardware: on a CPU, AVX-512 bf16
    or AMX (oneDNN's own check); on CUDA, Ampere or newer. Elsewhere bf16 is emulated, and
    on an AVX2-only CPU a bf16-mixed ResNet-18 step measured 10x slower than fp32 (8.2 s
    against 0.79 s for 64 fovea samples, 2 threads)."""
    import torch

    if _on_cuda(accelerator):
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if accelerator not in ("auto", "cpu"):
        return False
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def resolve_precision(precision: str, accelerator: str) -> str:
    """``precision`` as Lightning takes it: ``auto`` is ``bf16-mixed`` where the device
    computes bf16 natively (:func:`bf16_is_native`), else ``32-true`` on a CPU and
    ``16-mixed`` on an older GPU; any other value is returned as given."""
    if precision != "auto":
        return precision
    if bf16_is_native(accelerator):
        return "bf16-mixed"
    return "16-mixed" if _on_cuda(accelerator) else "32-true"


#: Per-channel mean / std of RGB in [0, 1] (ImageNet's, a neutral choice with weights=None).
DEFAULT_MEAN = (0.485, 0.456, 0.406)
DEFAULT_STD = (0.229, 0.224, 0.225)


def _from_any(cls: Any, cfg: Any, group: str) -> Any:
    """``cls`` from an instance, None (defaults), a dict or a DictConfig; validated."""
    if isinstance(cfg, cls):
        return cfg.validate()
    if cfg is None:
        return cls().validate()
    from omegaconf import DictConfig, OmegaConf

    if isinstance(cfg, DictConfig):
        cfg = OmegaConf.to_container(cfg, resolve=True)
    if not isinstance(cfg, dict):
        raise ConfigError(group, cfg, f"a {cls.__name__}, a dict or a DictConfig")
    known = set(cls.__dataclass_fields__)
    unknown = sorted(set(cfg) - known)
    if unknown:
        raise ConfigError(group, unknown, f"fields among {sorted(known)}")
    return cls(**{k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.items()}).validate()


@dataclass
class ModelConfig:
    """The goal-conditioned ResNet-18 and its optimisation (Hydra group ``model``).

    Attributes:
        arch: backbone; only ``"resnet18"`` (torchvision, ``weights=None``).
        input_size: side of the square network input (px); frames are resized to it.
        fusion: ``"early"`` = the paper's 4-channel input (RGB + goal layer), one full forward
            per goal; ``"late"`` = image features computed once per frame, the goal enters
            the heads (fast for the ~200 goals of the geometry step); ``"fovea"`` =
            goal-centred views at the shrink factors ``fovea_factors`` (native resolution
            around the goal, coarser context around it; see
            :func:`retnav.data.transforms.fovea_views`), stacked as channels with the goal's
            normalised position in the ``frame_hw`` frame, one forward per goal.
        fovea_align: ``"none"``, or ``"light"``: views turned so that the light falls along
            +u and d predicted in the views' frame (the predictor turns it back; it needs the
            light pipe's calibrated pose). Must match the cache's ``prepare.fovea_align``.
        light_cond: light-aligned fovea only: three more constant input planes holding where
            the light pipe is relative to the tip (:func:`retnav.data.transforms.
            light_geometry`: its horizontal distance, its height, and the shadow's scale
            between them), so the network need not guess how far the shadow moves per mm
            of height. Training reads the cache's ``light`` array; navigation computes it
            from the encoders' tip and the pipe's calibrated pose.
        fovea_tip_factors: fovea only: views also centred on the tip's pixel at these
            factors (a subset of ``fovea_factors``), after the goal's
            (:func:`retnav.data.transforms.fovea_input`): the tip-shadow gap at native scale
            wherever the tip is. Training reads them from the cache
            (``prepare.fovea_tip_factors``); navigation projects the encoders' tip with the
            calibrated camera.
        shadow_plane_mm_per_px: null, or the frame's magnification (mm per native px at the
            retina, the eye's ``optics.mm_per_px``): with light conditioning and tip views,
            one more input plane per tip view holds, at each pixel, the height above the
            retina that the tip would have if its shadow ended there (the pipe at horizontal
            distance L and height H throws the shadow s = L h / (H - h) down +u of the
            light-aligned view, so h = H s / (L + s)). The network then reads the height
            where it finds the shadow's end instead of learning the scale s / h per eye.
        mask: goal layer of the early-fusion input, ``"gaussian"`` (default: a soft spot
            whose intensities keep the sub-pixel goal position) or ``"binary"`` (the paper's
            binary disc; the goal is quantised to whole pixels of the resized input).
        mask_sigma_px: Gaussian sigma, or disc radius for ``"binary"`` (resized px).
        mean, std: per-channel RGB normalisation of values in [0, 1].
        bin_lo_mm, bin_width_mm, n_bins: the :class:`BinSpec` of the three heads.
        late_channels: width of the late-fusion goal-conditioned head.
        late_fourier: number of Fourier frequencies of the late-fusion goal encoding.
        decode: ``"expectation"`` (softmax mean: sub-bin precision) or ``"argmax"``.
        label_sigma_bins: 0 = the paper's one-hot cross-entropy; > 0 = a Gaussian soft target
            of that many bins' sigma centred on the continuous label d.
        loss_weights: weights of the X, Y and Z cross-entropies in the training loss (the
            paper sums them: [1, 1, 1]). The heads are separate, so a weight shifts only the
            shared backbone's effort between the axes (and the loss's scale, which AdamW
            mostly undoes); the validation loss stays the plain sum.
        lr: peak learning rate of AdamW.
        weight_decay: AdamW decoupled weight decay (not applied to norms and biases).
        schedule: ``"cosine"`` (linear warm-up then cosine), ``"onecycle"``, ``"constant"``, or
            ``"time_cosine"``: warm-up and cosine over the wall-clock budget ``max_time_min``
            of the training (:mod:`retnav.model.schedule`), for recipes measured in minutes.
        warmup_frac: fraction of the optimiser steps spent warming up (cosine and one-cycle).
        min_lr_frac: final learning rate as a fraction of ``lr`` (cosine).
        last_mm: validation metrics ``val/mae_last{last_mm}mm_*`` use rows with |d| < last_mm.
        channels_last: run the convolutions in NHWC memory layout (same numbers). Together
            with bf16 mixed precision it trained about 3x faster than fp32 NCHW on this
            2-core CPU (a noisy A/B under load); alone, in fp32, no clear gain was measured.
    """

    arch: str = "resnet18"
    input_size: int = 128
    fusion: str = "early"
    mask: str = "gaussian"
    mask_sigma_px: float = 1.0
    mean: list[float] = field(default_factory=lambda: list(DEFAULT_MEAN))
    std: list[float] = field(default_factory=lambda: list(DEFAULT_STD))
    bin_lo_mm: list[float] = field(default_factory=lambda: list(BinSpec().lo_mm))
    bin_width_mm: float = 0.02
    n_bins: list[int] = field(default_factory=lambda: list(BinSpec().n_bins))
    late_channels: int = 256
    late_fourier: int = 4
    decode: str = "expectation"
    label_sigma_bins: float = 0.0
    loss_weights: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])
    lr: float = 1e-3
    weight_decay: float = 1e-4
    schedule: str = "cosine"
    warmup_frac: float = 0.02
    min_lr_frac: float = 0.01
    last_mm: float = 2.0
    channels_last: bool = True
    fovea_factors: list[int] = field(default_factory=lambda: [1, 2, 4])
    fovea_align: str = "none"
    light_cond: bool = False
    fovea_tip_factors: list[int] = field(default_factory=list)
    shadow_plane_mm_per_px: float | None = None
    frame_hw: list[int] = field(default_factory=lambda: [480, 640])

    def input_spec(self) -> dict[str, Any]:
        """The training cache input this model reads (see ``PrepareConfig.input_spec``)."""
        from retnav.data.config import input_spec

        return input_spec("fovea" if self.fusion == "fovea" else "frame", self.input_size,
                          self.fovea_factors, self.fovea_align, self.fovea_tip_factors)

    @property
    def n_views(self) -> int:
        """Views per goal of a fovea network: the goal's and the tip's."""
        return len(self.fovea_factors) + len(self.fovea_tip_factors)

    def validate(self) -> ModelConfig:
        """Check every field; raise :class:`ConfigError` on the first bad one. Returns self."""
        check.choice("model.arch", self.arch, ARCHS)
        # ResNet-18 downsamples by 32; below 32 px its last stage would see less than 1 px.
        check.integer("model.input_size", self.input_size, lo=32)
        check.choice("model.fusion", self.fusion, FUSIONS)
        check.choice("model.mask", self.mask, MASKS)
        check.positive("model.mask_sigma_px", self.mask_sigma_px, " px")
        for name, vals, positive in (("model.mean", self.mean, False),
                                     ("model.std", self.std, True)):
            if len(vals) != 3:
                raise ConfigError(name, list(vals), "three numbers (R, G, B)")
            for v in vals:
                (check.positive if positive else check.number)(name, v)
        self.bin_spec()  # BinSpec validates lo/width/n_bins itself
        check.integer("model.late_channels", self.late_channels, lo=8)
        check.integer("model.late_fourier", self.late_fourier, lo=0)
        check.choice("model.decode", self.decode, DECODES)
        check.nonneg("model.label_sigma_bins", self.label_sigma_bins, " bins (0 = one-hot)")
        for w in check.vector("model.loss_weights", self.loss_weights, 3, " (X, Y, Z)"):
            check.number("model.loss_weights", w, 0.0, 100.0, lo_open=True)
        check.positive("model.lr", self.lr)
        check.nonneg("model.weight_decay", self.weight_decay)
        check.choice("model.schedule", self.schedule, SCHEDULES)
        check.number("model.warmup_frac", self.warmup_frac, 0.0, 0.5)
        if self.schedule == "onecycle" and self.warmup_frac <= 0.0:
            raise ConfigError("model.warmup_frac", self.warmup_frac,
                              "a fraction in (0, 0.5] for schedule='onecycle'")
        check.number("model.min_lr_frac", self.min_lr_frac, 0.0, 1.0)
        check.boolean("model.channels_last", self.channels_last)
        check.positive("model.last_mm", self.last_mm, " mm")
        check.factors("model.fovea_factors", self.fovea_factors)
        check.choice("model.fovea_align", self.fovea_align, FOVEA_ALIGNS)
        if self.fovea_align != "none" and self.fusion != "fovea":
            raise ConfigError("model.fovea_align", self.fovea_align,
                              "'none' unless model.fusion='fovea'")
        check.boolean("model.light_cond", self.light_cond)
        if self.light_cond and self.fovea_align != "light":
            raise ConfigError("model.light_cond", self.light_cond,
                              "false unless model.fovea_align='light' (fusion 'fovea')")
        check.tip_factors("model.fovea_tip_factors", self.fovea_tip_factors,
                          self.fovea_factors)
        if len(self.fovea_tip_factors) and self.fusion != "fovea":
            raise ConfigError("model.fovea_tip_factors", self.fovea_tip_factors,
                              "[] unless model.fusion='fovea'")
        check.optional("model.shadow_plane_mm_per_px", self.shadow_plane_mm_per_px,
                       check.number, 1e-4, 1.0, lo_open=True, unit=" mm/px, or null (no plane)")
        if self.shadow_plane_mm_per_px is not None and not (
                self.light_cond and len(self.fovea_tip_factors)):
            raise ConfigError("model.shadow_plane_mm_per_px", self.shadow_plane_mm_per_px,
                              "null unless model.light_cond=true and model.fovea_tip_factors "
                              "is not empty (the plane is drawn around the tip, from the "
                              "light's pose)")
        hw = list(self.frame_hw)
        if len(hw) != 2 or not all(check.is_number(v) and isinstance(v, int) and v >= 16
                                   for v in hw):
            raise ConfigError("model.frame_hw", self.frame_hw,
                              "[height, width] of the camera frame in px, e.g. [480, 640]")
        return self

    def bin_spec(self) -> BinSpec:
        """The :class:`BinSpec` of the heads; raises :class:`ConfigError` if invalid."""
        try:
            return BinSpec(lo_mm=tuple(self.bin_lo_mm), width_mm=self.bin_width_mm,
                           n_bins=tuple(self.n_bins))
        except ConfigError as exc:
            raise ConfigError("model." + exc.field.replace("bins.", "bin_").replace(
                "bin_n_bins", "n_bins"), exc.value, exc.valid) from None

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of the fields (lists, not tuples)."""
        return {k: (list(v) if isinstance(v, list | tuple) else v)
                for k, v in asdict(self).items()}

    @classmethod
    def from_any(cls, cfg: Any) -> ModelConfig:
        """Build from a ModelConfig, a dict or an OmegaConf node, and validate."""
        return _from_any(cls, cfg, "model")

@dataclass
class TrainerConfig:
    """Arguments of ``lightning.Trainer`` (Hydra group ``trainer``).

    ``accelerator``/``devices``/``strategy``/``num_nodes`` select the hardware with no code
    change: ``trainer.devices=4 trainer.strategy=ddp`` trains on 4 GPUs; on CPU, ``ddp`` uses
    the gloo backend. ``precision`` selects mixed precision (``16-mixed`` / ``bf16-mixed``);
    ``auto`` takes bf16 mixed precision only where the hardware computes bf16
    (:func:`resolve_precision`), since emulated bf16 is ~10x slower than fp32.
    """

    max_epochs: int = 30
    max_steps: int = -1
    accelerator: str = "auto"
    devices: Any = "auto"
    num_nodes: int = 1
    strategy: str = "auto"
    process_group_backend: Any = None
    precision: str = "32-true"
    gradient_clip_val: Any = None
    accumulate_grad_batches: int = 1
    log_every_n_steps: int = 50
    check_val_every_n_epoch: int = 1
    val_check_interval: Any = None
    limit_train_batches: Any = None
    limit_val_batches: Any = None
    num_sanity_val_steps: int = 2
    deterministic: bool = False
    benchmark: Any = None
    enable_progress_bar: bool = True
    enable_model_summary: bool = True

    def validate(self) -> TrainerConfig:
        """Check every field; raise :class:`ConfigError` on the first bad one. Returns self."""
        check.integer("trainer.max_epochs", self.max_epochs, lo=-1)
        check.integer("trainer.max_steps", self.max_steps, lo=-1)  # -1 = no limit
        if self.max_epochs == 0 and self.max_steps in (-1, 0):
            raise ConfigError("trainer.max_epochs", self.max_epochs,
                              "a positive number of epochs or trainer.max_steps > 0")
        check.choice("trainer.accelerator", self.accelerator, ACCELERATORS)
        d = self.devices
        ok_devices = (
            d == "auto"
            or (isinstance(d, int) and not isinstance(d, bool) and (d >= 1 or d == -1))
            or (isinstance(d, list | tuple) and d and all(isinstance(i, int) and i >= 0
                                                          for i in d))
            or (isinstance(d, str) and d.replace(",", "").strip().isdigit())
        )
        if not ok_devices:
            raise ConfigError("trainer.devices", d,
                              "'auto', a positive integer, -1 (all) or a list of device ids")
        check.integer("trainer.num_nodes", self.num_nodes, lo=1)
        if not isinstance(self.strategy, str) or not self.strategy:
            raise ConfigError("trainer.strategy", self.strategy,
                              "a Lightning strategy name such as 'auto', 'ddp', 'ddp_spawn'")
        if self.process_group_backend not in (None, "gloo", "nccl", "mpi"):
            raise ConfigError("trainer.process_group_backend", self.process_group_backend,
                              "null (Lightning's choice), 'gloo', 'nccl' or 'mpi'")
        if self.process_group_backend is not None and not self.strategy.startswith("ddp"):
            raise ConfigError("trainer.process_group_backend", self.process_group_backend,
                              "null unless trainer.strategy is a ddp strategy")
        check.choice("trainer.precision", str(self.precision), PRECISIONS)
        if self.gradient_clip_val is not None:
            check.positive("trainer.gradient_clip_val", self.gradient_clip_val)
        check.integer("trainer.accumulate_grad_batches", self.accumulate_grad_batches, lo=1)
        check.integer("trainer.log_every_n_steps", self.log_every_n_steps, lo=1)
        check.integer("trainer.check_val_every_n_epoch", self.check_val_every_n_epoch, lo=1)
        for name in ("val_check_interval", "limit_train_batches", "limit_val_batches"):
            v = getattr(self, name)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or v < 0 or (
                isinstance(v, float) and (not math.isfinite(v) or v > 1.0)
            ):
                raise ConfigError("trainer." + name, v,
                                  "null, a fraction in [0, 1] or a non-negative integer count")
        check.integer("trainer.num_sanity_val_steps", self.num_sanity_val_steps, lo=-1)
        for name in ("deterministic", "enable_progress_bar", "enable_model_summary"):
            check.boolean("trainer." + name, getattr(self, name))
        if self.benchmark not in (None, True, False):
            raise ConfigError("trainer.benchmark", self.benchmark, "null, true or false")
        return self

    def trainer_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``lightning.Trainer`` (loggers/callbacks are the caller's).

        A ``process_group_backend`` turns the strategy name into a ``DDPStrategy`` object
        with that backend; unset options are left out so Lightning's defaults apply.
        """
        self.validate()
        kw: dict[str, Any] = {
            "max_epochs": self.max_epochs,
            "max_steps": self.max_steps,
            "accelerator": self.accelerator,
            "devices": list(self.devices) if isinstance(self.devices, list | tuple)
            else self.devices,
            "num_nodes": self.num_nodes,
            "strategy": self.strategy,
            "precision": resolve_precision(str(self.precision), self.accelerator),
            "accumulate_grad_batches": self.accumulate_grad_batches,
            "log_every_n_steps": self.log_every_n_steps,
            "check_val_every_n_epoch": self.check_val_every_n_epoch,
            "num_sanity_val_steps": self.num_sanity_val_steps,
            "deterministic": self.deterministic,
            "benchmark": self.benchmark,
            "enable_progress_bar": self.enable_progress_bar,
            "enable_model_summary": self.enable_model_summary,
        }
        for name in ("gradient_clip_val", "val_check_interval", "limit_train_batches",
                     "limit_val_batches"):
            if getattr(self, name) is not None:
                kw[name] = getattr(self, name)
        if self.process_group_backend is not None:
            from lightning.pytorch.strategies import DDPStrategy

            start = "spawn" if self.strategy.startswith("ddp_spawn") else "popen"
            kw["strategy"] = DDPStrategy(process_group_backend=self.process_group_backend,
                                         start_method=start)
        return kw

    @classmethod
    def from_any(cls, cfg: Any) -> TrainerConfig:
        """Build from a TrainerConfig, a dict or an OmegaConf node, and validate."""
        return _from_any(cls, cfg, "trainer")

def register_configs(cs: Any) -> None:
    """Store the schemas in a Hydra ``ConfigStore``.

    Registers ``ModelConfig`` as ``model/model_schema`` and ``TrainerConfig`` as
    ``trainer/trainer_schema``; ``configs/model/*.yaml`` and ``configs/trainer/*.yaml`` list
    these in their defaults so Hydra type-checks every override against the dataclasses.
    """
    cs.store(group="model", name="model_schema", node=ModelConfig)
    cs.store(group="trainer", name="trainer_schema", node=TrainerConfig)


@dataclass
class TrainApp:
    """Top-level config of ``retnav-train`` (``configs/train.yaml``).

    Attributes:
        model, trainer, data: the config groups of the same names.
        output_dir: the run folder (checkpoints, logs, artifact, evaluation).
        seed: ``lightning.seed_everything`` seed (weights, shuffling, workers).
        resume: ``null`` (start fresh), ``auto`` (the newest checkpoint in
            ``output_dir/checkpoints`` if there is one) or a checkpoint path.
        monitor: validation metric that selects the best checkpoint (lower is better).
        checkpoint_every_n_steps: period of the rolling ``step.ckpt`` (0 = off).
        max_time_min: wall-clock budget of ``fit`` in minutes (null = none); training stops
            cleanly when it is spent, and the best checkpoint so far is exported.
        export: export the best checkpoint to ``output_dir/artifact``.
        export_formats: subset of ``torchscript``, ``onnx``.
        evaluate: evaluate the artifact on the train/val splits and write the report.
        eval_max_samples: most samples per split that the evaluation predicts.
    """

    model: ModelConfig = field(default_factory=ModelConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    data: DataConfig = field(default_factory=DataConfig)
    output_dir: str = "data/runs/train"
    seed: int = 0
    resume: str | None = None
    monitor: str = "val/mae_mm"
    checkpoint_every_n_steps: int = 200
    max_time_min: float | None = None
    export: bool = True
    export_formats: list[str] = field(default_factory=lambda: ["torchscript", "onnx"])
    evaluate: bool = True
    eval_max_samples: int = 3000

    def validate(self) -> TrainApp:
        """Check every field once, early; raises :class:`ConfigError`."""
        self.model = ModelConfig.from_any(self.model)
        self.trainer = TrainerConfig.from_any(self.trainer)
        self.data.validate()
        if not self.output_dir:
            raise ConfigError("output_dir", self.output_dir, "a folder path")
        check.integer("seed", self.seed, lo=0)
        if self.resume not in (None, "auto") and not os.path.isfile(str(self.resume)):
            raise ConfigError("resume", self.resume, "null, 'auto' or an existing .ckpt file")
        if not isinstance(self.monitor, str) or not self.monitor.startswith("val/"):
            raise ConfigError("monitor", self.monitor, "a validation metric, e.g. 'val/mae_mm'")
        check.integer("checkpoint_every_n_steps", self.checkpoint_every_n_steps, lo=0)
        if self.max_time_min is not None:
            check.positive("max_time_min", self.max_time_min, " min (or null)")
        elif self.model.schedule == "time_cosine":
            raise ConfigError("max_time_min", None, "a time budget in minutes: "
                              "model.schedule='time_cosine' anneals over it")
        check.boolean("export", self.export)
        check.boolean("evaluate", self.evaluate)
        bad = [f for f in self.export_formats if f not in ("torchscript", "onnx")]
        if bad or not self.export_formats:
            raise ConfigError("export_formats", list(self.export_formats),
                              "a non-empty subset of [torchscript, onnx]")
        if self.evaluate and not self.export:
            raise ConfigError("evaluate", self.evaluate,
                              "false, or export=true (the evaluation reads the artifact)")
        check.integer("eval_max_samples", self.eval_max_samples, lo=1)
        return self


@dataclass
class QuantizeApp:
    """Top-level config of ``retnav-quantize`` (``configs/quantize.yaml``): add the int8
    graph of :func:`retnav.model.quantize.quantize_artifact` to an artifact.

    Attributes:
        artifact: the exported model's directory (it must hold ``model.onnx``).
        cache_dir: the calibration cache; null = the training cache the sidecar names.
        n_calibration: cache samples whose activation ranges set the int8 scales.
        n_check: other cache samples on which int8 is compared with float32.
        seed: the samples' draw.
    """

    artifact: str = "data/runs/train/artifact"
    cache_dir: str | None = None
    n_calibration: int = 512
    n_check: int = 500
    seed: int = 0

    def validate(self) -> QuantizeApp:
        """Check every field once, early; raises :class:`ConfigError`."""
        if not self.artifact:
            raise ConfigError("artifact", self.artifact, "the exported model's directory")
        if self.cache_dir is not None and not os.path.isdir(str(self.cache_dir)):
            raise ConfigError("cache_dir", self.cache_dir, "an existing cache folder, or null "
                              "for the artifact's training cache")
        check.integer("n_calibration", self.n_calibration, lo=1)
        check.integer("n_check", self.n_check, lo=1)
        check.integer("seed", self.seed, lo=0)
        return self
