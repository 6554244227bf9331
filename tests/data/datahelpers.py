from retnav.configs import load
from retnav.data.config import CollectConfig


def world_cfg(kind: str = "open_sky", seed: int = 0):
    return load("render", [f"eye={kind}", f"eye.seed={seed}"]).world_config()


def tiny_collect(**kw) -> CollectConfig:
    base = dict(num_eyes=1, trajectories_per_eye=2, speed_mm_s=[4.0, 6.0], workers=1,
                progress=False)
    base.update(kw)
    return CollectConfig(**base)
