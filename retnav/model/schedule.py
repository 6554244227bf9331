"""A learning-rate schedule over a wall-clock budget (``model.schedule=time_cosine``).

CPU recipes train for a fixed number of minutes, not epochs: how many steps fit depends on the
machine and its load. A step-based one-cycle or cosine schedule then either ends early (the
rate never anneals, and the last weights are the noisy ones) or is cut off by the time limit.
This schedule warms up and anneals over the fraction of the time budget spent, so the run
always ends at the low learning rate, whatever the throughput.
"""

from __future__ import annotations

import math
import time
from typing import Any

import lightning as L

from retnav.errors import ConfigError


def warmup_cosine(frac: float, warmup_frac: float, min_frac: float) -> float:
    """LR multiplier at ``frac`` in [0, 1] of the budget: linear warm-up over
    ``warmup_frac``, then cosine down to ``min_frac`` at frac = 1 (and after)."""
    f = min(max(float(frac), 0.0), 1.0)
    if warmup_frac > 0 and f < warmup_frac:
        return max(f / warmup_frac, 1e-3)
    t = (f - warmup_frac) / max(1e-9, 1.0 - warmup_frac)
    return min_frac + (1.0 - min_frac) * 0.5 * (1.0 + math.cos(math.pi * t))


class TimeBudgetLR(L.Callback):
    """Sets every optimiser group's LR before each training batch from the elapsed time.

    Args:
        budget_s: the training budget in seconds (the trainer's ``max_time``).
        warmup_frac, min_frac: as :func:`warmup_cosine`.
        clock: a seconds clock (``time.monotonic``; replaceable in tests).
    """

    def __init__(self, budget_s: float, warmup_frac: float, min_frac: float,
                 clock: Any = time.monotonic) -> None:
        if not (isinstance(budget_s, int | float) and budget_s > 0):
            raise ConfigError("max_time_min", budget_s, "a positive time budget for "
                              "model.schedule='time_cosine'")
        self.budget_s, self.warmup_frac, self.min_frac = float(budget_s), warmup_frac, min_frac
        self.clock = clock
        self.t0: float | None = None
        self.base_lrs: list[float] = []

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.t0 = self.clock()
        self.base_lrs = [g.get("initial_lr", g["lr"]) for g in trainer.optimizers[0].param_groups]

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule,
                             batch: Any, batch_idx: int) -> None:
        if self.t0 is None:
            self.on_train_start(trainer, pl_module)
        frac = (self.clock() - self.t0) / self.budget_s
        m = warmup_cosine(frac, self.warmup_frac, self.min_frac)
        for g, lr in zip(trainer.optimizers[0].param_groups, self.base_lrs, strict=True):
            g["lr"] = lr * m
