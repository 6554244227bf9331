"""The wall-clock learning-rate schedule (retnav.model.schedule)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from retnav.errors import ConfigError
from retnav.model.schedule import TimeBudgetLR, warmup_cosine


def test_warmup_cosine_shape() -> None:
    assert warmup_cosine(0.1, 0.1, 0.01) == pytest.approx(1.0)
    assert warmup_cosine(0.05, 0.1, 0.01) == pytest.approx(0.5)
    assert warmup_cosine(1.0, 0.1, 0.01) == pytest.approx(0.01)
    assert warmup_cosine(3.0, 0.1, 0.01) == pytest.approx(0.01)  # past the budget: the floor
    f = [warmup_cosine(x, 0.1, 0.01) for x in np.linspace(0.1, 1.0, 50)]
    assert all(a >= b for a, b in zip(f, f[1:], strict=False))  # anneals monotonically
    assert warmup_cosine(0.55, 0.1, 0.0) == pytest.approx(0.5)  # cosine midpoint


def test_callback_sets_the_rate_from_elapsed_time() -> None:
    now = [100.0]
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=0.2)
    trainer = SimpleNamespace(optimizers=[opt])
    cb = TimeBudgetLR(60.0, 0.0, 0.0, clock=lambda: now[0])
    cb.on_train_start(trainer, None)
    now[0] = 130.0  # half the budget
    cb.on_train_batch_start(trainer, None, None, 0)
    assert opt.param_groups[0]["lr"] == pytest.approx(0.1)
    now[0] = 200.0
    cb.on_train_batch_start(trainer, None, None, 1)
    assert opt.param_groups[0]["lr"] == pytest.approx(0.0)
    with pytest.raises(ConfigError, match="max_time_min"):
        TimeBudgetLR(0.0, 0.1, 0.0)
