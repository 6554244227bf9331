"""Dataset and LightningDataModule over a training cache.

Splits are by trajectory (the paper: 75/25, no frame of a validation trajectory in training),
optionally holding out whole eyes. Samples are fetched in batches straight from the
memory-mapped cache (``__getitems__``), so one process serves thousands of samples per
second; the 4-channel input (RGB + goal layer) is built on the training device by
:func:`retnav.model.inputs.build_input` from the uint8 image and the goal pixel.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from retnav.data.cache import Cache, load_cache
from retnav.data.config import Augment, DataConfig
from retnav.errors import ConfigError

__all__ = ["Augment", "CacheDataset", "DataConfig", "RetinaDataModule", "make_loader",
           "split_by_trajectory"]


def split_by_trajectory(
    traj_id: np.ndarray,
    eye_id: np.ndarray,
    val_fraction: float = 0.25,
    seed: int = 0,
    holdout_eyes: list[int] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample indices (train, val, holdout) with every trajectory wholly on one side.

    Trajectories of ``holdout_eyes`` (eye seeds) go to the holdout set; of the rest, a
    ``val_fraction`` of the trajectories, drawn with ``seed``, go to validation.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ConfigError("data.val_fraction", val_fraction, "a fraction in [0, 1)")
    traj_id, eye_id = np.asarray(traj_id), np.asarray(eye_id)
    hold = np.isin(eye_id, holdout_eyes or [])
    trajs = np.unique(traj_id[~hold])
    rng = np.random.default_rng(seed)
    n_val = int(round(val_fraction * len(trajs)))
    val_trajs = rng.choice(trajs, size=n_val, replace=False) if n_val else np.array([], int)
    is_val = np.isin(traj_id, val_trajs) & ~hold
    idx = np.arange(len(traj_id))
    return idx[~hold & ~is_val], idx[is_val], idx[hold]


class CacheDataset(Dataset):
    """Samples ``indices`` of a :class:`Cache`; only in-range labels by default.

    Each sample: ``image`` uint8 (S, S, 3), ``goal_px`` float32 (2,), ``y`` int64 (3,),
    ``d`` float32 (3,) mm, ``traj_id`` int64. ``__getitems__`` returns a whole batch at once.
    """

    def __init__(
        self,
        cache: Cache,
        indices: np.ndarray,
        augment: Augment | None = None,
        seed: int = 0,
        only_in_range: bool = True,
    ) -> None:
        a = cache.arrays
        idx = np.asarray(indices, np.int64)
        if only_in_range:
            idx = idx[np.asarray(a["in_range"])[idx]]
        self.indices = np.sort(idx)
        self.cache = cache
        self.augment = augment or Augment()
        self.rng = np.random.default_rng(seed)
        # Small arrays live in memory; images stay memory-mapped.
        self._goal = np.ascontiguousarray(a["goal_px"])
        self._d = np.ascontiguousarray(a["d"])
        self._y = np.ascontiguousarray(a["y"])
        self._traj = np.ascontiguousarray(a["traj_id"])
        self._images = a["images"]

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.__getitems__([i]).items()}

    def __getitems__(self, items: list[int]) -> dict[str, torch.Tensor]:
        rows = self.indices[np.asarray(items, np.int64)]
        order = np.argsort(rows)  # sorted reads are sequential on disk
        srt = rows[order]
        images = np.empty((len(rows),) + self._images.shape[1:], np.uint8)
        images[order] = self._images[srt]
        if self.augment.active:
            images = self._augment(images)
        return {
            "image": torch.from_numpy(images),
            "goal_px": torch.from_numpy(self._goal[rows]),
            "y": torch.from_numpy(self._y[rows]),
            "d": torch.from_numpy(self._d[rows]),
            "traj_id": torch.from_numpy(self._traj[rows]),
        }

    def _augment(self, images: np.ndarray) -> np.ndarray:
        """(n, ..., 3) uint8 -> the same, jittered per sample (see :class:`Augment`)."""
        aug, n = self.augment, len(images)
        shape = (n,) + (1,) * (images.ndim - 1)
        axes = tuple(range(1, images.ndim))
        x = images.astype(np.float32)
        if aug.gamma > 0:
            g = np.exp(self.rng.uniform(-1.0, 1.0, shape) * np.log1p(aug.gamma))
            x = 255.0 * (x / 255.0) ** g
        if aug.color > 0:
            cshape = (n,) + (1,) * (images.ndim - 2) + (3,)
            x *= 1.0 + self.rng.uniform(-aug.color, aug.color, cshape)
        gain = 1.0 + self.rng.uniform(-aug.contrast, aug.contrast, shape)
        bias = 255.0 * self.rng.uniform(-aug.brightness, aug.brightness, shape)
        mean = x.mean(axis=axes, keepdims=True)
        x = (x - mean) * gain + mean + bias
        if aug.noise_std > 0:
            x += self.rng.normal(0.0, aug.noise_std, x.shape)
        return np.clip(x, 0, 255).astype(np.uint8)


class BatchSampler(Sampler[list[int]]):
    """Index batches (shuffled or in order) for a dataset with ``__getitems__``."""

    def __init__(
        self, n: int, batch_size: int, shuffle: bool, seed: int = 0, drop_last: bool = False
    ) -> None:
        self.n, self.bs, self.shuffle, self.drop_last = n, batch_size, shuffle, drop_last
        self.epoch = 0
        self.seed = seed

    def __iter__(self):
        order = (
            np.random.default_rng(self.seed + self.epoch).permutation(self.n)
            if self.shuffle
            else np.arange(self.n)
        )
        self.epoch += 1
        stop = self.n - self.n % self.bs if self.drop_last else self.n
        for i in range(0, stop, self.bs):
            yield order[i : i + self.bs].tolist()

    def __len__(self) -> int:
        return self.n // self.bs if self.drop_last else -(-self.n // self.bs)


def _identity(batch: Any) -> Any:
    return batch


def make_loader(
    ds: CacheDataset,
    batch_size: int,
    shuffle: bool,
    num_workers: int = 0,
    seed: int = 0,
    drop_last: bool = False,
) -> DataLoader:
    """A DataLoader that fetches whole batches through ``__getitems__``."""
    return DataLoader(
        ds,
        batch_sampler=BatchSampler(len(ds), batch_size, shuffle, seed, drop_last),
        collate_fn=_identity,
        num_workers=num_workers,
        persistent_workers=num_workers > 0,
        pin_memory=torch.cuda.is_available(),
    )


try:
    import lightning as L

    class RetinaDataModule(L.LightningDataModule):
        """Train/val(/holdout) loaders over one cache, split by trajectory."""

        def __init__(
            self, cfg: DataConfig, image_size: int | None = None, bins: Any = None,
            input_spec: dict[str, Any] | None = None,
        ) -> None:
            super().__init__()
            cfg.validate()
            self.cfg = cfg
            self.image_size, self.bins, self.input_spec = image_size, bins, input_spec
            self.cache: Cache | None = None

        def setup(self, stage: str | None = None) -> None:
            if self.cache is not None:
                return
            c = self.cfg
            self.cache = load_cache(c.cache_dir, image_size=self.image_size, bins=self.bins,
                                    input_spec=self.input_spec)
            a = self.cache.arrays
            tr, va, ho = split_by_trajectory(
                a["traj_id"], a["eye_id"], c.val_fraction, c.split_seed, c.holdout_eyes
            )
            self.train_set = CacheDataset(self.cache, tr, c.augment, seed=c.split_seed)
            self.val_set = CacheDataset(self.cache, va)
            self.holdout_set = CacheDataset(self.cache, ho)

        def train_dataloader(self) -> DataLoader:
            return make_loader(
                self.train_set,
                self.cfg.batch_size,
                True,
                self.cfg.num_workers,
                self.cfg.split_seed,
                drop_last=len(self.train_set) > self.cfg.batch_size,
            )

        def val_dataloader(self) -> DataLoader:
            return make_loader(self.val_set, self.cfg.batch_size, False, self.cfg.num_workers)

        def holdout_dataloader(self) -> DataLoader:
            return make_loader(self.holdout_set, self.cfg.batch_size, False, self.cfg.num_workers)
except ImportError:  # pragma: no cover - lightning is a declared dependency
    pass
