"""`retnav-bench train`: training throughput of the network, and of the data pipeline.

``model_samples_per_s`` is the model's own forward + backward + AdamW step on synthetic
uint8 tensors already in memory (the ceiling). :func:`pipeline_samples_per_s` is the hook
for the data pipeline: the same training step fed from a real ``DataLoader``; the issue's
``pipeline_ratio`` = pipeline / model, measured in the same run at the same batch size
(goal >= 0.9). Without a loader, :func:`run` records a small cache and measures the real
``RetinaDataModule`` pipeline on it. Medians over steps, ``time.perf_counter``; nothing is asserted.
"""

from __future__ import annotations

import itertools
import statistics
import time
from collections.abc import Iterable
from typing import Any

import torch

from retnav.errors import ConfigError, DataError
from retnav.model.config import ModelConfig
from retnav.model.module import RetNavModule

GOAL_PIPELINE_RATIO = 0.9


def _setup(cfg: ModelConfig, device: str) -> tuple[RetNavModule, torch.optim.Optimizer]:
    torch.manual_seed(0)
    module = RetNavModule(cfg).to(device).train()
    return module, torch.optim.AdamW(module.parameters(), lr=cfg.lr)


def _step(module: RetNavModule, opt: torch.optim.Optimizer, batch: dict[str, torch.Tensor]
          ) -> None:
    opt.zero_grad(set_to_none=True)
    loss = module.losses(module(batch["image"], batch["goal_px"]), batch["y"],
                         batch.get("d")).sum()
    loss.backward()
    opt.step()


def _synthetic_batch(cfg: ModelConfig, batch_size: int, device: str) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    s = cfg.input_size
    n = torch.tensor(cfg.n_bins)
    return {
        "image": torch.randint(0, 256, (batch_size, s, s, 3), dtype=torch.uint8,
                               generator=g).to(device),
        "goal_px": (torch.rand((batch_size, 2), generator=g) * (s - 1)).to(device),
        "y": (torch.rand((batch_size, 3), generator=g) * n).long().to(device),
        "d": torch.zeros((batch_size, 3), device=device),
    }


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def model_samples_per_s(cfg: ModelConfig | None = None, batch_size: int = 32, steps: int = 5,
                        warmup: int = 2, device: str = "cpu") -> tuple[float, float]:
    """Forward-backward-step throughput on synthetic tensors.

    Returns:
        (samples per second, median step time in ms) at ``batch_size``.
    """
    cfg = ModelConfig.from_any(cfg)
    if batch_size < 1 or steps < 1:
        raise ConfigError("batch_size/steps", (batch_size, steps), "positive integers")
    module, opt = _setup(cfg, device)
    batch = _synthetic_batch(cfg, batch_size, device)
    times = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        _step(module, opt, batch)
        _sync(device)
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return batch_size / med, med * 1e3


def pipeline_samples_per_s(loader: Iterable[dict[str, torch.Tensor]], *,
                           model_cfg: ModelConfig | None = None, n_batches: int = 20,
                           warmup: int = 3, device: str = "cpu") -> float:
    """THE HOOK FOR THE DATA PIPELINE: training samples/s with batches from ``loader``.

    Runs the same step as :func:`model_samples_per_s` (forward, backward, AdamW), fed by the
    loader, and times the whole loop including the waits for the next batch, so a loader
    that cannot keep up shows as a lower figure.

    Args:
        loader: yields batch dicts (``image`` uint8 (B, S, S, 3), ``goal_px`` (B, 2) resized
            px, ``y`` (B, 3) int64, optional ``d`` (B, 3) mm), S = ``model_cfg.input_size``.
        model_cfg: the network (default: ``ModelConfig()``).
        n_batches: batches timed after ``warmup`` untimed ones.
        device: where the step runs.

    Returns:
        samples per second over the timed batches.
    """
    cfg = ModelConfig.from_any(model_cfg)
    module, opt = _setup(cfg, device)
    it = iter(loader)
    samples = 0
    t0 = 0.0
    for i in range(warmup + n_batches):
        if i == warmup:
            _sync(device)
            t0 = time.perf_counter()
        try:
            batch = next(it)
        except StopIteration as exc:
            raise DataError(f"the loader ran out after {i} batches; pipeline_samples_per_s "
                            f"needs {warmup + n_batches}") from exc
        batch = {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v)
                 for k, v in batch.items()}
        _step(module, opt, batch)
        if i >= warmup:
            samples += int(batch["image"].shape[0])
    _sync(device)
    return samples / (time.perf_counter() - t0)


def real_loader(input_size: int, batch_size: int, folder: str) -> Iterable[dict[str, Any]]:
    """The real training pipeline over a small freshly recorded cache in ``folder``: one
    open-sky eye, six trajectories, prepared at ``input_size`` and served by the same
    ``RetinaDataModule`` training uses; cycles over epochs without end."""
    from retnav.configs import load
    from retnav.data.cache import prepare_cache
    from retnav.data.collect import collect
    from retnav.data.config import DataConfig
    from retnav.data.dataset import RetinaDataModule

    app = load("collect", ["eye=open_sky", "eye.seed=900", "collect.num_eyes=1",
                           "collect.trajectories_per_eye=6", "collect.workers=1",
                           "collect.progress=false", f"prepare.image_size={input_size}",
                           "prepare.progress=false"])
    collect(app.world_config(), app.collect, folder, app.eye.seed)
    cache = f"{folder}/cache"
    prepare_cache(f"{folder}/open_sky", cache, app.prepare)
    dm = RetinaDataModule(DataConfig(cache_dir=cache, batch_size=batch_size, val_fraction=0.0),
                          image_size=input_size)
    dm.setup("fit")
    loader = dm.train_dataloader()
    return itertools.chain.from_iterable(itertools.repeat(loader))


def run(small: bool = False, loader: Iterable[dict[str, torch.Tensor]] | None = None,
        batch_size: int | None = None) -> list[dict]:
    """One JSON row: model throughput and, given a real ``loader``, the pipeline ratio.

    Args:
        small: 32 px input, batch 4, two timed steps.
        loader: a real training DataLoader (the data pipeline passes it); None -> no
            pipeline figure.
        batch_size: the batch of the model figure; default the loader's, else 32 (4 small).
    """
    cfg = ModelConfig(input_size=32) if small else ModelConfig()
    if batch_size is None and loader is not None:
        batch_size = getattr(loader, "batch_size", None)
        if batch_size is None:
            # A plain iterable: read the batch size off its first batch and put it back.
            it = iter(loader)
            first = next(it)
            batch_size = int(first["image"].shape[0])
            loader = itertools.chain([first], it)
    if batch_size is None:
        batch_size = 4 if small else 32
    steps, warmup = (2, 1) if small else (6, 2)
    sps, step_ms = model_samples_per_s(cfg, batch_size, steps=steps, warmup=warmup)
    row: dict[str, Any] = {
        "benchmark": "train",
        "input_size": cfg.input_size,
        "batch_size": batch_size,
        "fusion": cfg.fusion,
        "torch_threads": torch.get_num_threads(),
        "model_samples_per_s": round(sps, 2),
        "model_step_ms": round(step_ms, 1),
        "goal_pipeline_ratio": GOAL_PIPELINE_RATIO,
    }
    tmp = None
    if loader is None:
        import tempfile

        tmp = tempfile.TemporaryDirectory(prefix="retnav-bench-train-")
        try:
            loader = real_loader(cfg.input_size, batch_size, tmp.name)
        except Exception as exc:  # the model figure stands on its own; say why there is no ratio
            row["note"] = f"could not build the real data pipeline: {exc}"
            loader = None
    if loader is None:
        row["pipeline_samples_per_s"] = None
        row["pipeline_ratio"] = None
    else:
        pps = pipeline_samples_per_s(loader, model_cfg=cfg, n_batches=steps * 3,
                                     warmup=warmup)
        row["pipeline_samples_per_s"] = round(pps, 2)
        row["pipeline_ratio"] = round(pps / sps, 3)
        row["pipeline"] = "RetinaDataModule over a freshly recorded open-sky cache"
    if tmp is not None:
        tmp.cleanup()
    return [row]
