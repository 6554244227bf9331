"""Two-process DDP (gloo, CPU) smoke run, launched by tests/model/test_model_ddp.py.

Not collected by pytest (no test_ prefix): Lightning's ``ddp`` strategy re-runs this script
for rank 1, as it would re-run ``train.py``. Usage: ``python ddp_smoke.py OUT.json ROOT_DIR``.
"""

from __future__ import annotations

import json
import sys

import lightning as L
import torch
from torch.utils.data import DataLoader, Dataset

from retnav.model.config import ModelConfig, TrainerConfig
from retnav.model.module import RetNavModule

SIZE = 32


class Synthetic(Dataset):
    """Tiny random batches in the DataModule's dict format."""

    def __init__(self, n: int, seed: int, spec) -> None:
        g = torch.Generator().manual_seed(seed)
        self.image = torch.randint(0, 256, (n, SIZE, SIZE, 3), dtype=torch.uint8, generator=g)
        self.goal = torch.rand((n, 2), generator=g) * (SIZE - 1)
        self.d = (torch.rand((n, 3), generator=g) - 0.5) * 3.0
        self.d[:, 2] = -self.d[:, 2].abs()
        idx, ok = spec.to_index(self.d.double().numpy())
        assert ok.all()
        self.y = torch.from_numpy(idx)

    def __len__(self) -> int:
        return len(self.y)

    def __getitem__(self, i: int) -> dict:
        return {"image": self.image[i], "goal_px": self.goal[i], "y": self.y[i], "d": self.d[i],
                "traj_id": torch.tensor(i // 4)}


class Report(L.Callback):
    """Gathers a parameter checksum from every rank at the end of training."""

    def __init__(self, out: str) -> None:
        self.out = out

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        flat = torch.cat([p.detach().reshape(-1) for p in pl_module.parameters()]).double()
        local = torch.stack([flat.sum(), (flat * torch.arange(flat.numel()) % 7).sum()])
        gathered = pl_module.all_gather(local)
        vals = {k: float(v) for k, v in trainer.callback_metrics.items()}
        vals_all = pl_module.all_gather(torch.tensor([vals.get("val/mae_mm", float("nan"))]))
        if trainer.global_rank == 0:
            with open(self.out, "w") as f:
                json.dump({"world_size": trainer.world_size, "global_step": trainer.global_step,
                           "backend": str(torch.distributed.get_backend()),
                           "checksums": gathered.tolist(), "metrics": vals,
                           "val_mae_per_rank": vals_all.reshape(-1).tolist()}, f)


def main(out: str, root: str) -> None:
    torch.set_num_threads(1)
    L.seed_everything(0, workers=True)
    cfg = ModelConfig(input_size=SIZE, schedule="cosine", lr=1e-3)
    module = RetNavModule(cfg)
    spec = cfg.bin_spec()
    train = DataLoader(Synthetic(16, 1, spec), batch_size=2, shuffle=True)
    val = DataLoader(Synthetic(8, 2, spec), batch_size=2)
    tcfg = TrainerConfig(accelerator="cpu", devices=2, strategy="ddp",
                         process_group_backend="gloo", max_epochs=1, max_steps=3,
                         limit_val_batches=None, log_every_n_steps=1, num_sanity_val_steps=0,
                         enable_progress_bar=False, enable_model_summary=False)
    trainer = L.Trainer(**tcfg.trainer_kwargs(), default_root_dir=root, logger=False,
                        enable_checkpointing=False, callbacks=[Report(out)],
                        val_check_interval=3)
    trainer.fit(module, train, val)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
