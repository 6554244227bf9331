"""The early-fusion input: normalised RGB + goal layer."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from retnav.errors import ConfigError, DataError
from retnav.model.config import DEFAULT_MEAN, DEFAULT_STD
from retnav.model.inputs import build_input


def _img(b: int, s: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, s, s, 3), dtype=torch.uint8, generator=g)


def test_shape_and_exact_normalisation() -> None:
    img = _img(3, 16)
    goal = torch.tensor([[3.2, 7.9], [0.0, 0.0], [15.0, 15.4]])
    x = build_input(img, goal, mean=DEFAULT_MEAN, std=DEFAULT_STD)
    assert x.shape == (3, 4, 16, 16) and x.dtype == torch.float32
    expect = (img.permute(0, 3, 1, 2).double() / 255 - torch.tensor(DEFAULT_MEAN).double()
              .view(1, 3, 1, 1)) / torch.tensor(DEFAULT_STD).double().view(1, 3, 1, 1)
    torch.testing.assert_close(x[:, :3].double(), expect, atol=1e-6, rtol=0)


@pytest.mark.parametrize("sigma", [0.8, 1.0, 2.0])
def test_gaussian_layer_keeps_the_sub_pixel_goal(sigma: float) -> None:
    s = 32
    rng = np.random.default_rng(0)
    goal = torch.tensor(rng.uniform(8, 24, (64, 2)), dtype=torch.float32)
    layer = build_input(_img(64, s), goal, mean=DEFAULT_MEAN, std=DEFAULT_STD,
                        mask="gaussian", mask_sigma_px=sigma)[:, 3].double()
    vv, uu = torch.meshgrid(torch.arange(s).double(), torch.arange(s).double(), indexing="ij")
    m = layer.sum(dim=(1, 2))
    centroid = torch.stack([(layer * uu).sum(dim=(1, 2)) / m, (layer * vv).sum(dim=(1, 2)) / m],
                           dim=1)
    assert (centroid - goal.double()).abs().max() < 0.01
    # Peak value 1 at the goal: at the nearest pixel it is exp(-r^2 / 2 sigma^2).
    gi = goal.round().long()
    r2 = ((gi - goal) ** 2).sum(1).double()
    peak = layer[torch.arange(64), gi[:, 1], gi[:, 0]]
    torch.testing.assert_close(peak, torch.exp(-r2 / (2 * sigma**2)), atol=1e-6, rtol=0)
    # Total mass is that of a 2-D Gaussian.
    torch.testing.assert_close(m, torch.full_like(m, 2 * math.pi * sigma**2), rtol=1e-3, atol=0)


def test_binary_layer_is_a_disc_and_quantises_position() -> None:
    s = 32
    goal = torch.tensor([[10.3, 20.4], [10.0, 20.0]])
    layer = build_input(_img(2, s), goal, mean=DEFAULT_MEAN, std=DEFAULT_STD, mask="binary",
                        mask_sigma_px=3.0)[:, 3]
    assert set(layer.unique().tolist()) <= {0.0, 1.0}
    vv, uu = torch.meshgrid(torch.arange(s).float(), torch.arange(s).float(), indexing="ij")
    inside = ((uu - 10.3) ** 2 + (vv - 20.4) ** 2) <= 9.0
    assert torch.equal(layer[0].bool(), inside)
    # The paper's one-pixel binary goal image cannot represent sub-pixel shifts: three goals
    # up to 0.3 px apart give the very same layer, while the Gaussian layer tells them apart.
    goals = torch.tensor([[10.0, 20.0], [10.2, 20.1], [10.3, 19.8]])
    one_px = build_input(_img(3, s), goals, mean=DEFAULT_MEAN, std=DEFAULT_STD, mask="binary",
                         mask_sigma_px=0.5)[:, 3]
    assert torch.equal(one_px[0], one_px[1]) and torch.equal(one_px[0], one_px[2])
    assert one_px[0].sum() == 1
    soft = build_input(_img(3, s), goals, mean=DEFAULT_MEAN, std=DEFAULT_STD)[:, 3]
    assert (soft[0] - soft[1]).abs().max() > 0.05 and (soft[0] - soft[2]).abs().max() > 0.05
    # A tiny radius still lights the nearest pixel.
    tiny = build_input(_img(1, s), torch.tensor([[5.49, 7.51]]), mean=DEFAULT_MEAN,
                       std=DEFAULT_STD, mask="binary", mask_sigma_px=0.1)[0, 3]
    assert tiny[8, 5] == 1.0 and tiny.sum() >= 1


def test_bad_goals_and_settings_raise() -> None:
    img = _img(1, 16)
    for bad in ([[16.0, 3.0]], [[-0.6, 3.0]], [[float("nan"), 3.0]]):
        with pytest.raises(DataError, match="goal_px row 0"):
            build_input(img, torch.tensor(bad), mean=DEFAULT_MEAN, std=DEFAULT_STD)
    with pytest.raises(ConfigError, match="mask"):
        build_input(img, torch.zeros(1, 2), mean=DEFAULT_MEAN, std=DEFAULT_STD, mask="disc")
    with pytest.raises(ConfigError, match="mask_sigma_px"):
        build_input(img, torch.zeros(1, 2), mean=DEFAULT_MEAN, std=DEFAULT_STD,
                    mask_sigma_px=0.0)
    with pytest.raises(DataError, match="uint8"):
        build_input(img.float(), torch.zeros(1, 2), mean=DEFAULT_MEAN, std=DEFAULT_STD)
