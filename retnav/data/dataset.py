"""Dataset and LightningDataModule over a training cache.

Splits are by trajectory (the paper: 75/25, no frame of a validation trajectory in training),
optionally holding out whole eyes. Samples are fetched in batches straight from the
memory-mapped cache (``__getitems__``), so one process serves thousands of samples per
second; the 4-channel input (RGB + goal layer) is built on the training device by
:func:`retnav.model.inputs.build_input` from the uint8 image and the goal pixel.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from retnav.data.cache import Cache, load_cache
from retnav.data.config import Augment, DataConfig
from retnav.data.transforms import mirror_light_aligned, to_view_frame
from retnav.errors import ConfigError, DataError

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
    For a light-aligned cache (an ``angle`` array) ``d`` is in each sample's view frame, as
    ``y`` is (:func:`retnav.data.transforms.to_view_frame`), and a cache with a ``light``
    array adds ``light`` float32 (3,) (:func:`retnav.data.transforms.light_geometry`).
    ``augment.mirror`` reflects samples of a light-aligned cache across their light axis
    (:func:`retnav.data.transforms.mirror_light_aligned`).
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
        d = np.asarray(a["d"])
        if "angle" in a:
            d = to_view_frame(d, np.asarray(a["angle"])).astype(np.float32)
        self._d = np.ascontiguousarray(d)
        self._y = np.ascontiguousarray(a["y"])
        self._traj = np.ascontiguousarray(a["traj_id"])
        self._light = np.ascontiguousarray(a["light"]) if "light" in a else None
        self._images = a["images"]
        self._noise: np.ndarray | None = None
        self._angle: np.ndarray | None = None  # set with the mirror on, as is the centre
        self._centre = np.zeros(2)
        if self.augment.mirror > 0:
            if "angle" not in a or self._images.ndim != 5:
                raise ConfigError(
                    "data.augment.mirror", self.augment.mirror,
                    f"0 for {cache.path}, which is not light-aligned: the mirror reflects "
                    "across the light's axis, the u of a fovea view turned by "
                    "prepare.fovea_align=light")
            self._angle = np.ascontiguousarray(a["angle"], np.float64)
            self._centre = _frame_centre(cache)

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
        goal, y, d = self._goal[rows], self._y[rows], self._d[rows]
        if self._angle is not None:
            flip = self.rng.random(len(rows)) < self.augment.mirror
            images, goal, y, d = mirror_light_aligned(
                images, goal, d, self._angle[rows], self._centre, self.cache.spec, flip, y)
        if self.augment.active:
            images = self._augment(images)
        batch = {
            "image": torch.from_numpy(images),
            "goal_px": torch.from_numpy(goal),
            "y": torch.from_numpy(y),
            "d": torch.from_numpy(d),
            "traj_id": torch.from_numpy(self._traj[rows]),
        }
        if self._light is not None:
            batch["light"] = torch.from_numpy(self._light[rows])
        return batch

    def _augment(self, images: np.ndarray) -> np.ndarray:
        """(n, ..., 3) uint8 -> the same, jittered per sample (see :class:`Augment`)."""
        aug, n, rng = self.augment, len(images), self.rng
        g = np.exp(rng.uniform(-1.0, 1.0, n) * np.log1p(aug.gamma))
        col = 1.0 + rng.uniform(-aug.color, aug.color, (n, 3))
        gain = 1.0 + rng.uniform(-aug.contrast, aug.contrast, n)
        bias = 255.0 * rng.uniform(-aug.brightness, aug.brightness, n)
        levels = np.arange(256) / 255.0
        out = np.empty_like(images)
        # Every step but the noise is a point map per sample and channel, so two 256-entry
        # tables do it (cv2.LUT); float powers over every pixel cost 5x more.
        for k in range(n):
            img = np.ascontiguousarray(images[k]).reshape(-1, images.shape[-2], 3)
            lut1 = 255.0 * levels[:, None] ** g[k] * col[k]  # gamma, then white balance
            y = cv2.LUT(img, _lut_u8(lut1))
            m = float(np.mean(cv2.mean(y)[:3]))
            out[k] = cv2.LUT(y, _lut_u8((np.arange(256.0)[:, None] - m) * gain[k] + m + bias[k])
                             ).reshape(images.shape[1:])
        if aug.noise_std > 0:
            out = self._add_noise(out)
        return out

    def _add_noise(self, images: np.ndarray) -> np.ndarray:
        """Gaussian pixel noise of std ``augment.noise_std``: a window at a random offset into
        a bank drawn once (drawing 5M normals per batch would cost as much as the rest)."""
        size = images.size
        if self._noise is None or len(self._noise) < 2 * size:
            self._noise = (self.augment.noise_std
                           * self.rng.standard_normal(4 * size, dtype=np.float32))
        o = int(self.rng.integers(0, len(self._noise) - size))
        x = images.astype(np.float32).reshape(-1) + self._noise[o:o + size]
        np.clip(x, 0, 255, out=x)
        return x.astype(np.uint8).reshape(images.shape)


def _frame_centre(cache: Cache) -> np.ndarray:
    """The principal point (2,) px of the cache's source frames (the camera's centre pixel,
    :class:`retnav.sim.camera.Camera`); one frame size for every source, else DataError."""
    sizes = {tuple(s.get("src_hw", ())) for s in cache.manifest.get("sources", [])}
    if len(sizes) != 1 or len(next(iter(sizes))) != 2:
        raise DataError(f"{cache.path}: the mirror needs one source frame size (src_hw) in "
                        f"the manifest's sources, found {sorted(sizes)}; rebuild the cache")
    h, w = next(iter(sizes))
    return np.array([(w - 1) / 2.0, (h - 1) / 2.0])


def _lut_u8(values: np.ndarray) -> np.ndarray:
    """(256,) or (256, 3) float grey levels -> a cv2.LUT table (1, 256, 3) uint8, clipped."""
    v = np.broadcast_to(np.asarray(values, np.float64).reshape(256, -1), (256, 3))
    return np.clip(np.rint(v), 0, 255).astype(np.uint8).reshape(1, 256, 3)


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
