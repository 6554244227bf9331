"""Network shapes, fusion consistency and decoding of the bin logits."""

from __future__ import annotations

import pytest
import torch

from retnav.data.bins import BinSpec
from retnav.model.config import ModelConfig
from retnav.model.net import EarlyFusionNet, LateFusionNet, argmax_center, build_net, expected_value

torch.set_num_threads(1)
SMALL = {"input_size": 32, "bin_lo_mm": [-1.0, -1.2, -0.8], "n_bins": [100, 120, 50]}


def _img(b: int, s: int = 32, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, s, s, 3), dtype=torch.uint8, generator=g)


@pytest.mark.parametrize("fusion", ["early", "late"])
def test_shapes_follow_the_bin_spec(fusion: str) -> None:
    torch.manual_seed(0)
    net = build_net(ModelConfig(fusion=fusion, **SMALL)).eval()
    assert isinstance(net, EarlyFusionNet if fusion == "early" else LateFusionNet)
    goals = torch.rand(3, 2) * 31
    lx, ly, lz = net(_img(3), goals)
    assert lx.shape == (3, 100) and ly.shape == (3, 120) and lz.shape == (3, 50)
    mx, my, mz = net.logits_multi(_img(2), torch.rand(2, 5, 2) * 31)
    assert mx.shape == (2, 5, 100) and my.shape == (2, 5, 120) and mz.shape == (2, 5, 50)
    d, s = net.decode(mx, my, mz)
    assert d.shape == (2, 5, 3) and s.shape == (2, 5, 3)
    assert torch.isfinite(d).all() and (s > 0).all()
    # The paper's defaults: 854/887/360 logits.
    big = build_net(ModelConfig(fusion=fusion, input_size=32)).eval()
    assert [t.shape[-1] for t in big(_img(1), torch.zeros(1, 2))] == [854, 887, 360]


@pytest.mark.parametrize("fusion", ["early", "late"])
def test_many_goals_on_one_image_equal_separate_calls(fusion: str) -> None:
    torch.manual_seed(1)
    net = build_net(ModelConfig(fusion=fusion, **SMALL)).eval()
    # zero_init_residual makes every block the identity at init, and a conv net with global
    # pooling is then blind to where a small spot sits; give the blocks their trained form.
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            torch.nn.init.ones_(m.weight)
    img = _img(1)
    goals = torch.rand(1, 6, 2) * 31
    with torch.no_grad():
        multi = net.logits_multi(img, goals)
        single = net(img.expand(6, 32, 32, 3), goals[0])
    for m, s in zip(multi, single, strict=True):
        torch.testing.assert_close(m[0], s, atol=1e-4, rtol=1e-4)
    # The goal and the image both change the output.
    with torch.no_grad():
        other_goal = net(img, goals[0, :1] * 0.5 + 3.0)
        other_img = net(_img(1, seed=9), goals[0, :1])
    assert (other_goal[0] - single[0][:1]).abs().max() > 1e-4
    assert (other_img[0] - single[0][:1]).abs().max() > 1e-4


@pytest.mark.parametrize("fusion", ["early", "late"])
def test_gradient_reaches_the_goal_input_path(fusion: str) -> None:
    torch.manual_seed(2)
    net = build_net(ModelConfig(fusion=fusion, **SMALL)).train()
    out = net(_img(4), torch.rand(4, 2) * 31)
    sum(o.logsumexp(-1).sum() for o in out).backward()
    if fusion == "early":
        g = net.backbone.conv1.weight.grad
        assert g.shape[1] == 4 and g[:, 3].abs().sum() > 0  # the goal channel learns
    else:
        assert net.rel.weight.grad.abs().sum() > 0
        assert net.stem[0].weight.grad.abs().sum() > 0


def test_expected_value_of_one_hot_is_its_bin_centre_with_zero_std() -> None:
    spec = BinSpec()
    c = torch.from_numpy(spec.centers(2)).float()
    k = torch.tensor([0, 7, 180, 359])
    logits = torch.zeros(4, c.numel())
    logits[torch.arange(4), k] = 1e4  # softmax underflows to an exact one-hot
    mean, std = expected_value(logits, c)
    torch.testing.assert_close(mean, c[k], atol=1e-6, rtol=0)
    assert (std == 0).all()
    torch.testing.assert_close(argmax_center(logits, c), c[k])


def test_expected_value_has_sub_bin_precision_and_gaussian_std() -> None:
    spec = BinSpec()
    c = torch.from_numpy(spec.centers(0)).double()
    mu = torch.tensor([0.0137, -3.2051, 1.11111], dtype=torch.float64)
    sigma = 0.05
    logits = -0.5 * ((c.view(1, -1) - mu.view(-1, 1)) / sigma) ** 2
    mean, std = expected_value(logits, c)
    # Sub-bin: far better than the 0.01 mm half-bin of the arg-max.
    assert (mean.double() - mu).abs().max() < 1e-5
    assert (std.double() - sigma).abs().max() < 1e-4  # a sampled Gaussian keeps its sigma
    am = argmax_center(logits, c).double()
    assert ((am - mu).abs() <= 0.01 + 1e-9).all() and (am - mu).abs().max() > 1e-3
    # Two equal bins: the mean is their shared edge, the std half a bin.
    two = torch.full((1, c.numel()), -1e4, dtype=torch.float64)
    two[0, 400:402] = 0.0
    m2, s2 = expected_value(two, c)
    torch.testing.assert_close(m2.double(), (c[400] + c[401]).view(1) / 2, atol=1e-6, rtol=0)
    torch.testing.assert_close(s2.double(), torch.tensor([0.01], dtype=torch.float64),
                               atol=1e-6, rtol=0)


def test_argmax_decode_option() -> None:
    torch.manual_seed(3)
    net = build_net(ModelConfig(decode="argmax", **SMALL)).eval()
    with torch.no_grad():
        lx, ly, lz = net(_img(2), torch.rand(2, 2) * 31)
        d, _ = net.decode(lx, ly, lz)
    spec = ModelConfig(**SMALL).bin_spec()
    centres = torch.from_numpy(spec.centers(1)).float()
    torch.testing.assert_close(d[:, 1], centres[ly.argmax(-1)])
