"""LightningModule: the loss, its gradients, schedules, metrics, overfitting and resuming."""

from __future__ import annotations

import math

import lightning as L
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from retnav.errors import DataError
from retnav.model.config import ModelConfig
from retnav.model.module import RetNavModule, WarmupCosine, soft_targets

torch.set_num_threads(1)
S = 32


class Synthetic(Dataset):
    """Random frames and labels in the DataModule's batch format."""

    def __init__(self, n: int, seed: int, cfg: ModelConfig, scale_mm: float = 3.0) -> None:
        g = torch.Generator().manual_seed(seed)
        self.image = torch.randint(0, 256, (n, S, S, 3), dtype=torch.uint8, generator=g)
        self.goal = torch.rand((n, 2), generator=g) * (S - 1)
        d = (torch.rand((n, 3), generator=g) - 0.5) * scale_mm
        d[:, 2] = -d[:, 2].abs()
        idx, ok = cfg.bin_spec().to_index(d.double().numpy())
        assert ok.all()
        self.d, self.y = d, torch.from_numpy(idx)

    def __len__(self) -> int:
        return len(self.y)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {"image": self.image[i], "goal_px": self.goal[i], "y": self.y[i], "d": self.d[i]}


def _trainer(**kw) -> L.Trainer:
    base = dict(accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0)
    base.update(kw)
    return L.Trainer(**base)


def _batch(ds: Dataset) -> dict[str, torch.Tensor]:
    return next(iter(DataLoader(ds, batch_size=len(ds))))


def test_cross_entropy_of_perfect_and_uniform_logits() -> None:
    m = RetNavModule(ModelConfig(input_size=S))
    y = torch.tensor([[0, 5, 359], [853, 886, 0]])
    logits = [torch.zeros(2, n) for n in (854, 887, 360)]
    ce = m.losses(tuple(logits), y)
    np.testing.assert_allclose(ce.numpy(), np.log([854, 887, 360]), rtol=1e-6)
    for a, lg in enumerate(logits):
        lg[torch.arange(2), y[:, a]] = 50.0
    assert float(m.losses(tuple(logits), y).sum()) < 1e-15 * 1e6  # ~0 (exp(-50) * n)
    # An out-of-range label (-1 from BinSpec.to_index) cannot be trained on silently.
    with pytest.raises((IndexError, RuntimeError)):
        m.losses(tuple(logits), torch.tensor([[0, 0, -1], [0, 0, 0]]))


def test_soft_targets_are_normalised_and_their_ce_is_minimised_by_their_log() -> None:
    cfg = ModelConfig(input_size=S, label_sigma_bins=1.5)
    m = RetNavModule(cfg)
    c = m.net.centers_z
    d = torch.tensor([[0.0, 0.0, -1.2345], [0.0, 0.0, -0.0301]])
    t = soft_targets(d[:, 2], c, 1.5 * 0.02)
    torch.testing.assert_close(t.sum(1), torch.ones(2))
    # Mean of the soft target is the continuous label (sub-bin), away from the range ends.
    torch.testing.assert_close((t * c).sum(1), d[:, 2], atol=1e-5, rtol=0)
    y = torch.from_numpy(cfg.bin_spec().to_index(d.numpy().astype(np.float64))[0])
    best = (torch.zeros(2, 854), torch.zeros(2, 887), torch.log(t + 1e-30))
    worse = (best[0], best[1], torch.log(t + 1e-30) + 0.3 * torch.randn(2, 360))
    ce_best = m.losses(best, y, d)[2]
    entropy = -(t * torch.log(t + 1e-30)).sum(1).mean()
    torch.testing.assert_close(ce_best, entropy, atol=1e-4, rtol=0)
    assert m.losses(worse, y, d)[2] > ce_best


def test_gradient_flows_to_every_parameter() -> None:
    for fusion in ("early", "late"):
        torch.manual_seed(0)
        cfg = ModelConfig(input_size=S, fusion=fusion)
        m = RetNavModule(cfg).train()
        b = _batch(Synthetic(4, 0, cfg))
        loss = m.losses(m(b["image"], b["goal_px"]), b["y"]).sum()
        loss.backward()
        for name, p in m.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert sum(float(p.grad.abs().sum()) for p in m.parameters()) > 0


@pytest.mark.filterwarnings("ignore:You are trying to")  # training_step without a Trainer
def test_loss_weights_scale_each_axis_and_nothing_else() -> None:
    # The heads are separate: the Z head's gradient scales exactly with Z's weight, the X
    # head's with X's, and the logged loss is the weighted sum of the per-axis losses.
    from retnav.errors import ConfigError

    for bad in ([1.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, float("nan")]):
        with pytest.raises(ConfigError, match="loss_weights"):
            ModelConfig(input_size=S, loss_weights=bad).validate()
    grads = {}
    for w in ([1.0, 1.0, 1.0], [0.5, 1.0, 3.0]):
        torch.manual_seed(0)
        cfg = ModelConfig(input_size=S, loss_weights=w)
        m = RetNavModule(cfg).eval()  # eval: batch norm does not update between the two
        b = _batch(Synthetic(4, 0, cfg))
        loss = m.training_step(b, 1)
        assert float(loss) == pytest.approx(float((m.losses(m(b["image"], b["goal_px"]),
                                                            b["y"]) * torch.tensor(w)).sum()))
        loss.backward()
        grads[w[2]] = (m.net.head_x.weight.grad.clone(), m.net.head_z.weight.grad.clone())
    (gx1, gz1), (gx3, gz3) = grads[1.0], grads[3.0]
    assert torch.allclose(gz3, 3.0 * gz1, rtol=1e-4, atol=1e-8)
    assert torch.allclose(gx3, 0.5 * gx1, rtol=1e-4, atol=1e-8)


def test_warmup_cosine_schedule_shape() -> None:
    f = WarmupCosine(total=100, warmup=10, min_frac=0.01)
    vals = np.array([f(i) for i in range(101)])
    np.testing.assert_allclose(vals[:10], np.arange(1, 11) / 10)
    assert vals[10] == pytest.approx(1.0)
    assert (np.diff(vals[10:]) <= 1e-12).all()  # monotone after warm-up
    assert vals[100] == pytest.approx(0.01)
    assert vals[55] == pytest.approx(0.01 + 0.99 * 0.5)  # half way: cosine midpoint


class _LR(L.Callback):
    def __init__(self) -> None:
        self.lrs: list[float] = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.lrs.append(trainer.optimizers[0].param_groups[0]["lr"])


def test_overfit_a_handful_of_samples_and_lr_schedule() -> None:
    STEPS = 30
    L.seed_everything(0)
    cfg = ModelConfig(input_size=S, lr=2e-3, schedule="cosine", warmup_frac=0.1,
                      weight_decay=0.0)
    m = RetNavModule(cfg)
    ds = Synthetic(8, 1, cfg)
    b = _batch(ds)
    with torch.no_grad():
        m.eval()
        before = float(m.losses(m(b["image"], b["goal_px"]), b["y"]).sum())
    m.train()  # Lightning keeps the mode it is given
    lr = _LR()
    _trainer(max_steps=STEPS, callbacks=[lr]).fit(m, DataLoader(ds, batch_size=8))
    m.eval()
    with torch.no_grad():
        after = float(m.losses(m(b["image"], b["goal_px"]), b["y"]).sum())
        d_hat, _ = m.predict_mm(b["image"], b["goal_px"])
    assert before == pytest.approx(math.log(854 * 887 * 360), rel=0.05)
    assert after < 0.15 * before, (before, after)
    # Memorised: the decoded vectors are close to the labels (labels span ~3 mm).
    assert float((d_hat - b["d"]).abs().mean()) < 0.2
    assert len(lr.lrs) == STEPS
    assert lr.lrs[0] == pytest.approx(2e-3 / round(0.1 * STEPS))
    assert max(lr.lrs) == pytest.approx(2e-3)
    assert lr.lrs[-1] < 0.05 * 2e-3


def test_onecycle_schedule_is_selected() -> None:
    L.seed_everything(0)
    cfg = ModelConfig(input_size=S, lr=1e-3, schedule="onecycle", warmup_frac=0.25)
    lr = _LR()
    _trainer(max_steps=8, callbacks=[lr]).fit(
        RetNavModule(cfg), DataLoader(Synthetic(4, 2, cfg), batch_size=2))
    assert lr.lrs[0] == pytest.approx(1e-3 / 25)  # OneCycleLR's default div_factor
    assert max(lr.lrs) == pytest.approx(1e-3) and lr.lrs[-1] < 1e-4


def test_validation_metrics_equal_a_direct_computation() -> None:
    L.seed_everything(0)
    cfg = ModelConfig(input_size=S)
    m = RetNavModule(cfg)
    ds = Synthetic(10, 3, cfg, scale_mm=6.0)
    near = torch.linalg.vector_norm(ds.d, dim=1) < 2.0
    assert 0 < int(near.sum()) < 10  # both groups present
    res = _trainer().validate(m, DataLoader(ds, batch_size=3), verbose=False)[0]
    m.eval()
    with torch.no_grad():
        d_hat, _ = m.predict_mm(ds.image, ds.goal)
    err = (d_hat - ds.d).abs().double()
    for a, ax in enumerate("xyz"):
        assert res[f"val/mae_{ax}_mm"] == pytest.approx(float(err[:, a].mean()), rel=1e-5)
        assert res[f"val/mae_last2mm_{ax}_mm"] == pytest.approx(
            float(err[near, a].mean()), rel=1e-5)
    assert res["val/n_last2mm"] == int(near.sum()) and res["val/n_samples"] == 10
    assert res["val/mae_mm"] == pytest.approx(float(err.mean()), rel=1e-5)


def test_bad_validation_goal_raises() -> None:
    cfg = ModelConfig(input_size=S)
    m = RetNavModule(cfg)
    b = _batch(Synthetic(2, 4, cfg))
    b["goal_px"][1, 0] = float("nan")
    m.on_validation_epoch_start()
    with pytest.raises(DataError, match="goal_px row 1"):
        m.validation_step(b, 0)


def test_checkpoint_round_trip_and_resume(tmp_path) -> None:
    L.seed_everything(0)
    cfg = ModelConfig(input_size=S, fusion="late", schedule="cosine")
    m = RetNavModule(cfg)
    ds = Synthetic(4, 5, cfg)
    t1 = _trainer(max_steps=3)
    t1.fit(m, DataLoader(ds, batch_size=2))
    ckpt = tmp_path / "a.ckpt"
    t1.save_checkpoint(ckpt)
    back = RetNavModule.load_from_checkpoint(ckpt, map_location="cpu")
    assert back.cfg == m.cfg and back.cfg.fusion == "late"
    for (k, v), (_, w) in zip(m.state_dict().items(), back.state_dict().items(), strict=True):
        assert torch.equal(v, w), k
    t2 = _trainer(max_steps=5)
    t2.fit(RetNavModule(cfg), DataLoader(ds, batch_size=2), ckpt_path=ckpt)
    assert t2.global_step == 5
    sched = t2.lr_scheduler_configs[0].scheduler
    assert sched.last_epoch == 5  # the schedule resumed where it stopped, not from 0
