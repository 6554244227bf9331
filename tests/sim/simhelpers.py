import numpy as np

from retnav.sim.config import CameraConfig, EyeConfig, WorldConfig, intact_eye_config
from retnav.sim.world import World


def make_world(kind: str = "open_sky", seed: int = 1, **camera) -> World:
    eye = EyeConfig(seed=seed) if kind == "open_sky" else intact_eye_config(seed=seed)
    return World(WorldConfig(eye=eye, camera=CameraConfig(**camera)))


def place(world: World, clearance: float, xy=(0.3, -0.2)) -> np.ndarray:
    tip = world.default_tip(clearance, xy)
    world.reset(world.rcm_state(tip))
    return tip
