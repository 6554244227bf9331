"""LightningModule of the goal-conditioned network.

Loss: the sum of the three per-axis cross-entropies over the bins (the paper's), optionally
with Gaussian soft targets (``label_sigma_bins > 0``). Optimiser: AdamW (no weight decay on
norms and biases) with a warm-up + cosine, one-cycle or constant schedule stepped per
optimiser step. Mixed precision is the Trainer's ``precision`` setting: the logits are
decoded and the losses computed in float32 regardless.

Validation metrics (reduced over all DDP ranks as sums and counts, so they are exact means
over the whole validation set, not means of per-rank means):

* ``val/loss``, ``val/ce_{x,y,z}``;
* ``val/mae_{x,y,z}_mm`` and ``val/mae_mm`` (mean of the three axes);
* ``val/mae_last2mm_{x,y,z}_mm`` and ``val/mae_last2mm_mm`` over rows with |d| < 2 mm (the
  ``2`` is ``ModelConfig.last_mm``), plus ``val/n_last2mm``, the number of such rows, and
  ``val/n_samples``, the number of validation rows over all ranks.

Batches are dicts: ``image`` uint8 (B, S, S, 3), ``goal_px`` float32 (B, 2) resized px,
``y`` int64 (B, 3) bin indices, ``d`` float32 (B, 3) mm (goal - tip, robot frame), optional
``traj_id`` (B,) int64.
"""

from __future__ import annotations

import math
from typing import Any

import lightning as L
import torch
import torch.nn.functional as F
from torch import Tensor

from retnav.errors import DataError
from retnav.model.config import ModelConfig
from retnav.model.inputs import check_goals
from retnav.model.net import GoalNet, build_net

AXES = ("x", "y", "z")

#: Training batches are checked for bad goal pixels every this many steps (a device sync).
CHECK_EVERY_N_STEPS = 50


class WarmupCosine:
    """LR multiplier: linear warm-up over ``warmup`` steps, then cosine to ``min_frac``.

    A picklable callable (LambdaLR checkpoints and DDP-spawn need one, not a lambda).
    """

    def __init__(self, total: int, warmup: int, min_frac: float) -> None:
        self.total, self.warmup, self.min_frac = int(total), int(warmup), float(min_frac)

    def __call__(self, step: int) -> float:
        """Multiplier of the base LR at optimiser step ``step`` (0-based)."""
        if step < self.warmup:
            return (step + 1) / self.warmup
        span = max(1, self.total - self.warmup)
        t = min(1.0, (step - self.warmup) / span)
        return self.min_frac + (1.0 - self.min_frac) * 0.5 * (1.0 + math.cos(math.pi * t))


def soft_targets(d: Tensor, centers: Tensor, sigma_mm: float) -> Tensor:
    """Gaussian soft labels: d (B,) mm, centers (n,) mm -> (B, n) rows summing to 1."""
    z = -0.5 * ((centers.view(1, -1) - d.view(-1, 1).to(torch.float32)) / sigma_mm) ** 2
    return torch.softmax(z, dim=1)


class RetNavModule(L.LightningModule):
    """Lightning wrapper: loss, optimisation, metrics (see the module docstring).

    Args:
        model: a :class:`ModelConfig`, a dict of its fields or an OmegaConf node; saved in
            the checkpoint's hyper-parameters, so ``RetNavModule.load_from_checkpoint(path)``
            rebuilds the same network.
    """

    def __init__(self, model: ModelConfig | dict[str, Any] | None = None) -> None:
        super().__init__()
        self.cfg = ModelConfig.from_any(model)
        self.save_hyperparameters({"model": self.cfg.to_dict()})
        self.net: GoalNet = build_net(self.cfg)
        self.bins = self.cfg.bin_spec()
        self.last_tag = f"last{self.cfg.last_mm:g}mm"
        self._sigma_mm = self.cfg.label_sigma_bins * self.cfg.bin_width_mm
        # Once, not per step; not persistent, so checkpoints keep their keys.
        self.register_buffer("_loss_w", torch.tensor(self.cfg.loss_weights, dtype=torch.float32),
                             persistent=False)
        self._bad_goals = torch.zeros((), dtype=torch.long)
        self._val: dict[str, Tensor] = {}

    # ------------------------------------------------------------------ forward and loss
    def forward(self, image: Tensor, goal_px: Tensor, light: Tensor | None = None
                ) -> tuple[Tensor, Tensor, Tensor]:
        """Logits: image uint8 (B, S, S, 3), goal_px (B, 2) resized px (and, for a
        light-conditioned fovea, light (B, 3)) -> (B, n_axis) x3."""
        return self._logits(image, goal_px, light)

    def _logits(self, image: Tensor, goal_px: Tensor, light: Tensor | None
                ) -> tuple[Tensor, Tensor, Tensor]:
        if self.cfg.light_cond:
            return self.net(image, goal_px, light)
        return self.net(image, goal_px)

    def predict_mm(self, image: Tensor, goal_px: Tensor, light: Tensor | None = None
                   ) -> tuple[Tensor, Tensor]:
        """Decoded prediction: d (B, 3) mm (goal - tip, robot frame) and std (B, 3) mm."""
        return self.net.decode(*self._logits(image, goal_px, light))

    def losses(self, logits: tuple[Tensor, Tensor, Tensor], y: Tensor,
               d: Tensor | None = None) -> Tensor:
        """Per-axis cross-entropies (3,) (mean over the batch), computed in float32.

        Args:
            logits: (B, n_x), (B, n_y), (B, n_z).
            y: (B, 3) int64 bin indices (an out-of-range -1 raises, as it should).
            d: (B, 3) mm continuous labels; needed only for soft targets.
        """
        out = []
        centers = (self.net.centers_x, self.net.centers_y, self.net.centers_z)
        for a, lg in enumerate(logits):
            lg = lg.to(torch.float32)
            if self._sigma_mm > 0.0:
                if d is None:
                    raise DataError("label_sigma_bins > 0 needs the continuous label 'd'")
                t = soft_targets(d[:, a], centers[a], self._sigma_mm)
                out.append(-(t * torch.log_softmax(lg, dim=1)).sum(dim=1).mean())
            else:
                out.append(F.cross_entropy(lg, y[:, a]))
        return torch.stack(out)

    def _check_batch(self, batch: dict[str, Tensor]) -> None:
        for key in ("image", "goal_px", "y") + (("light",) if self.cfg.light_cond else ()):
            if key not in batch:
                hint = (" (model.light_cond reads the cache's light.npy: prepare the cache "
                        "again with this version)") if key == "light" else ""
                raise DataError(f"batch lacks {key!r}; it has {sorted(batch)}{hint}")
        img = batch["image"]
        s = self.net.input_size
        if self.cfg.fusion == "fovea":
            k = self.cfg.n_views
            ok = img.ndim == 5 and tuple(img.shape[1:]) == (k, s, s, 3)
            want = f"uint8 (B, {k}, {s}, {s}, 3) fovea views"
        else:
            ok = img.ndim == 4 and tuple(img.shape[1:]) == (s, s, 3)
            want = f"uint8 (B, {s}, {s}, 3)"
        if img.dtype != torch.uint8 or not ok:
            raise DataError(
                f"batch['image'] has dtype {img.dtype} and shape {tuple(img.shape)}; expected "
                f"{want}"
            )

    @property
    def goal_extent(self) -> tuple[int, int]:
        """(W, H) px of the image the goal pixels live in: the resized input, or the frame
        for the fovea."""
        if self.cfg.fusion == "fovea":
            return int(self.cfg.frame_hw[1]), int(self.cfg.frame_hw[0])
        return self.net.input_size, self.net.input_size

    # ------------------------------------------------------------------ training
    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        """The three cross-entropies on one batch, summed with ``model.loss_weights``; logs
        ``train/loss`` etc."""
        self._check_batch(batch)
        g = batch["goal_px"]
        w, h = self.goal_extent
        # Accumulate a device-side count of bad goals and look at it only now and then, so
        # the hot path has no host-device sync.
        bad = (~(torch.isfinite(g).all(dim=1) & (g >= -0.5).all(dim=1)
                 & (g[:, 0] < w - 0.5) & (g[:, 1] < h - 0.5))).sum()
        self._bad_goals = self._bad_goals.to(bad.device) + bad
        if batch_idx % CHECK_EVERY_N_STEPS == 0 and int(self._bad_goals) > 0:
            check_goals(g, (w, h))
            raise DataError(
                f"{int(self._bad_goals)} training goal pixels were non-finite or outside the "
                f"{w}x{h} image in the last {CHECK_EVERY_N_STEPS} batches"
            )
        logits = self._logits(batch["image"], g, batch.get("light"))
        ce = self.losses(logits, batch["y"], batch.get("d"))
        loss = (ce * self._loss_w).sum()
        bsz = int(g.shape[0])
        # The per-step loss is rank-local (no per-step collective); the epoch means of the
        # per-axis cross-entropies are reduced over ranks once, at the end of the epoch.
        self.log("train/loss", loss, on_step=True, on_epoch=False, prog_bar=True,
                 batch_size=bsz)
        for a, name in enumerate(AXES):
            self.log(f"train/ce_{name}", ce[a], on_step=False, on_epoch=True, batch_size=bsz,
                     sync_dist=True)
        return loss

    # ------------------------------------------------------------------ validation
    def on_validation_epoch_start(self) -> None:
        """Reset the sums and counts of the validation metrics."""
        z3 = torch.zeros(3, dtype=torch.float64, device=self.device)
        self._val = {
            "ce": z3.clone(), "n": torch.zeros((), dtype=torch.float64, device=self.device),
            "abs": z3.clone(), "abs_last": z3.clone(),
            "n_last": torch.zeros((), dtype=torch.float64, device=self.device),
        }

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        """Accumulate cross-entropies and absolute errors (mm) of one validation batch."""
        self._check_batch(batch)
        if "d" not in batch:
            raise DataError(f"validation batch lacks 'd' (mm); it has {sorted(batch)}")
        check_goals(batch["goal_px"], self.goal_extent)
        if not self._val:
            self.on_validation_epoch_start()
        logits = self._logits(batch["image"], batch["goal_px"], batch.get("light"))
        ce = self.losses(logits, batch["y"], batch["d"])
        d_hat, _ = self.net.decode(*logits)
        d = batch["d"].to(torch.float32)
        if not bool(torch.isfinite(d).all()):
            raise DataError("validation batch has a non-finite label 'd'")
        err = (d_hat - d).abs().to(torch.float64)  # (B, 3) mm
        near = torch.linalg.vector_norm(d, dim=1) < self.cfg.last_mm
        b = float(d.shape[0])
        v = self._val
        v["ce"] += ce.detach().to(torch.float64) * b
        v["n"] += b
        v["abs"] += err.sum(dim=0)
        v["abs_last"] += (err * near.unsqueeze(1)).sum(dim=0)
        v["n_last"] += near.sum()

    def on_validation_epoch_end(self) -> None:
        """Reduce the sums over ranks and log the exact validation means."""
        if not self._val:
            return
        keys = ("ce", "n", "abs", "abs_last", "n_last")
        flat = torch.cat([self._val[k].reshape(-1) for k in keys])
        if self.trainer is not None and self.trainer.world_size > 1:
            flat = self.trainer.strategy.reduce(flat, reduce_op="sum")
        ce, n, ab, ab_last, n_last = flat[:3], flat[3], flat[4:7], flat[7:10], flat[10]
        self._val = {}
        if float(n) == 0:
            return
        ce_mean = ce / n
        mae = ab / n
        logs: dict[str, Tensor] = {"val/loss": ce_mean.sum(), "val/mae_mm": mae.mean()}
        for a, name in enumerate(AXES):
            logs[f"val/ce_{name}"] = ce_mean[a]
            logs[f"val/mae_{name}_mm"] = mae[a]
        logs["val/n_samples"] = n
        logs[f"val/n_{self.last_tag}"] = n_last
        if float(n_last) > 0:
            mae_last = ab_last / n_last
            logs[f"val/mae_{self.last_tag}_mm"] = mae_last.mean()
            for a, name in enumerate(AXES):
                logs[f"val/mae_{self.last_tag}_{name}_mm"] = mae_last[a]
        for k, val in logs.items():
            if not bool(torch.isfinite(val)):
                raise DataError(f"validation metric {k} is {float(val)}: training diverged")
            # Already reduced over ranks, so every rank holds the same value; sync_dist then
            # averages identical numbers (and tells Lightning the value is global).
            self.log(k, val.to(torch.float32), prog_bar=k in ("val/loss", "val/mae_mm"),
                     sync_dist=True)

    # ------------------------------------------------------------------ prediction
    def predict_step(self, batch: dict[str, Tensor], batch_idx: int) -> dict[str, Tensor]:
        """Decoded predictions of a batch: ``{"d_mm": (B, 3), "std_mm": (B, 3)}``."""
        d, s = self.predict_mm(batch["image"], batch["goal_px"], batch.get("light"))
        return {"d_mm": d, "std_mm": s}

    # ------------------------------------------------------------------ optimisation
    def configure_optimizers(self) -> dict[str, Any]:
        """AdamW (decay on weights of rank >= 2 only) and the configured per-step schedule."""
        decay, no_decay = [], []
        for p in self.parameters():
            if p.requires_grad:
                (decay if p.ndim >= 2 else no_decay).append(p)
        opt = torch.optim.AdamW(
            [{"params": decay, "weight_decay": self.cfg.weight_decay},
             {"params": no_decay, "weight_decay": 0.0}],
            lr=self.cfg.lr,
        )
        if self.cfg.schedule in ("constant", "time_cosine"):
            # time_cosine: retnav.model.schedule.TimeBudgetLR sets the rate per batch.
            return {"optimizer": opt}
        total = self.trainer.estimated_stepping_batches if self.trainer is not None else None
        if total is None or not math.isfinite(float(total)) or total < 1:
            raise DataError(
                f"schedule {self.cfg.schedule!r} needs a finite number of optimiser steps; "
                f"the trainer estimates {total}. Set trainer.max_epochs or trainer.max_steps."
            )
        total = int(total)
        warmup = int(round(self.cfg.warmup_frac * total))
        if self.cfg.schedule == "cosine":
            sched: Any = torch.optim.lr_scheduler.LambdaLR(
                opt, WarmupCosine(total, warmup, self.cfg.min_lr_frac)
            )
        else:
            sched = torch.optim.lr_scheduler.OneCycleLR(
                opt, max_lr=self.cfg.lr, total_steps=total,
                pct_start=max(self.cfg.warmup_frac, 1.0 / total), anneal_strategy="cos",
            )
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
