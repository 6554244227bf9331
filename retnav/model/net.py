"""The goal-conditioned ResNet-18 and the decoding of its bin logits.

Two fusions of the goal, selected by ``ModelConfig.fusion``:

* ``"early"`` (the paper's): torchvision's ResNet-18 (``weights=None``) with a 4-channel first
  convolution over RGB + goal layer, global pooling and three linear heads (854/887/360
  logits by default). One full forward per (image, goal) pair.
* ``"late"``: the same backbone over RGB only, run once per image; the goal enters a light
  goal-conditioned head. Its layer-4 features F (B, 512, h, w) are projected once,
  P = W F; for each goal g and feature cell c the head forms
  ``relu(P_c + Q enc(x_c - g))`` where ``enc`` is a Fourier encoding of the cell-to-goal
  offset (the network's task, d = goal - tip, is an offset, so translation-equivariant
  features plus a relative position are the natural inputs), pools it over the cells (mean
  and max), appends the globally pooled F and an encoding of the absolute goal, and feeds an
  MLP and the three heads. Per goal this costs a few million multiply-adds instead of the
  backbone's ~600 million at 128 px, so the ~200 goal samples of the geometry step share one
  backbone pass.

Both take uint8 images and goal pixels of the resized image and build their inputs on the
device (:mod:`retnav.model.inputs`). Both are TorchScript-scriptable and ONNX-exportable.

Decoding (:func:`expected_value`, :func:`argmax_center`): logits (..., n) over the bins of one
axis -> the softmax mean (sub-bin precision) or the arg-max bin centre, and the softmax
standard deviation as the per-axis uncertainty.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
import torchvision
from torch import Tensor, nn

from retnav.errors import ConfigError
from retnav.model.config import ModelConfig
from retnav.model.inputs import goal_layer, normalise_rgb

Logits = tuple[Tensor, Tensor, Tensor]


# ---------------------------------------------------------------------------- decoding
def expected_value(logits: Tensor, centers: Tensor) -> tuple[Tensor, Tensor]:
    """Softmax mean and standard deviation over the bins of one axis.

    Args:
        logits: (..., n) logits (any float dtype; computed in float32).
        centers: (n,) bin centres (mm).

    Returns:
        mean (...,) mm and std (...,) mm. The variance is the softmax-weighted squared
        deviation from the mean (not E[c^2] - E[c]^2, which cancels catastrophically).
    """
    p = torch.softmax(logits.to(torch.float32), dim=-1)
    c = centers.to(torch.float32)
    mean = (p * c).sum(dim=-1)
    var = (p * (c - mean.unsqueeze(-1)) ** 2).sum(dim=-1)
    return mean, torch.sqrt(torch.clamp(var, min=0.0))


def argmax_center(logits: Tensor, centers: Tensor) -> Tensor:
    """Centre (mm) of the most probable bin: (..., n) logits -> (...,) mm."""
    return centers.to(torch.float32)[torch.argmax(logits, dim=-1)]


# ---------------------------------------------------------------------------- networks
def _resnet18_trunk(in_channels: int) -> nn.Module:
    # zero_init_residual: each block starts as the identity, which trains from scratch
    # (weights=None) more reliably.
    net = torchvision.models.resnet18(weights=None, zero_init_residual=True)
    if in_channels != 3:
        net.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        nn.init.kaiming_normal_(net.conv1.weight, mode="fan_out", nonlinearity="relu")
    net.fc = nn.Identity()
    return net


class GoalNet(nn.Module):
    """Common part of both fusions: input constants, bin centres, heads and decoding.

    Subclasses implement :meth:`logits_multi`; :meth:`forward` is the one-goal-per-image case
    used in training.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        cfg.validate()
        spec = cfg.bin_spec()
        self.input_size: int = int(cfg.input_size)
        self.binary_mask: bool = cfg.mask == "binary"
        self.mask_sigma_px: float = float(cfg.mask_sigma_px)
        self.use_argmax: bool = cfg.decode == "argmax"
        self.channels_last: bool = bool(cfg.channels_last)
        self.n_bins: list[int] = [int(n) for n in spec.n_bins]
        self.register_buffer("mean", torch.tensor(cfg.mean, dtype=torch.float32))
        self.register_buffer("std", torch.tensor(cfg.std, dtype=torch.float32))
        for name, a in (("centers_x", 0), ("centers_y", 1), ("centers_z", 2)):
            self.register_buffer(name, torch.from_numpy(spec.centers(a)).to(torch.float32))

    def logits_multi(self, image: Tensor, goal_px: Tensor) -> Logits:
        """Logits for N goals on each of B images.

        Args:
            image: (B, S, S, 3) uint8 RGB, resized to ``input_size``.
            goal_px: (B, N, 2) float px (u, v) in the resized image.

        Returns:
            three tensors (B, N, n_x), (B, N, n_y), (B, N, n_z) of logits.
        """
        raise NotImplementedError

    def forward(self, image: Tensor, goal_px: Tensor) -> Logits:
        """Logits for one goal per image: image (B, S, S, 3) uint8, goal_px (B, 2) px ->
        (B, n_x), (B, n_y), (B, n_z)."""
        lx, ly, lz = self.logits_multi(image, goal_px.unsqueeze(1))
        return lx.squeeze(1), ly.squeeze(1), lz.squeeze(1)

    def graph_logits(self, image: Tensor, goal_px: Tensor,
                     light: Optional[Tensor] = None) -> Logits:  # noqa: UP045
        """The exported graph's call: one resized image (1, S, S, 3) uint8 and N goals
        (N, 2) px -> logits (N, n_axis) x3 (the fovea overrides it with per-goal views;
        ``light`` is read only by a light-conditioned fovea)."""
        lx, ly, lz = self.logits_multi(image, goal_px.unsqueeze(0))
        return lx[0], ly[0], lz[0]

    def decode(self, lx: Tensor, ly: Tensor, lz: Tensor) -> tuple[Tensor, Tensor]:
        """Logits (..., n_axis) -> d (..., 3) mm (goal - tip, robot frame) and std (..., 3) mm.

        d is the softmax mean, or the arg-max bin centre when ``decode='argmax'``; std is
        always the softmax standard deviation.
        """
        mx, sx = expected_value(lx, self.centers_x)
        my, sy = expected_value(ly, self.centers_y)
        mz, sz = expected_value(lz, self.centers_z)
        if self.use_argmax:
            mx = argmax_center(lx, self.centers_x)
            my = argmax_center(ly, self.centers_y)
            mz = argmax_center(lz, self.centers_z)
        return torch.stack([mx, my, mz], dim=-1), torch.stack([sx, sy, sz], dim=-1)


class EarlyFusionNet(GoalNet):
    """The paper's network: ResNet-18 over the 4-channel RGB + goal-layer input."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__(cfg)
        self.backbone = _resnet18_trunk(4)
        self.head_x = nn.Linear(512, self.n_bins[0])
        self.head_y = nn.Linear(512, self.n_bins[1])
        self.head_z = nn.Linear(512, self.n_bins[2])

    def logits_multi(self, image: Tensor, goal_px: Tensor) -> Logits:
        """See :meth:`GoalNet.logits_multi`; repeats each image once per goal."""
        b = image.shape[0]
        n = goal_px.shape[1]
        s = image.shape[1]
        img = image.unsqueeze(1).expand(b, n, s, s, 3).reshape(b * n, s, s, 3)
        g = goal_px.reshape(b * n, 2)
        x = torch.cat(
            [
                normalise_rgb(img, self.mean, self.std),
                goal_layer(g, s, self.binary_mask, self.mask_sigma_px),
            ],
            dim=1,
        )
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        f = self.backbone(x)
        return (
            self.head_x(f).reshape(b, n, self.n_bins[0]),
            self.head_y(f).reshape(b, n, self.n_bins[1]),
            self.head_z(f).reshape(b, n, self.n_bins[2]),
        )


def _fourier(x: Tensor, n_freq: int) -> Tensor:
    """(..., 2) -> (..., 2 + 4 n_freq): x, sin(pi 2^k x), cos(pi 2^k x) for k < n_freq."""
    feats = [x]
    for k in range(n_freq):
        w = math.pi * float(2**k)
        feats.append(torch.sin(w * x))
        feats.append(torch.cos(w * x))
    return torch.cat(feats, dim=-1)


class LateFusionNet(GoalNet):
    """Image features once per frame, the goal fused in a light head (see module doc)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__(cfg)
        trunk = _resnet18_trunk(3)
        # Keep the convolutional stages only: the head pools itself, per goal.
        self.stem = nn.Sequential(trunk.conv1, trunk.bn1, trunk.relu, trunk.maxpool)
        self.layers = nn.Sequential(trunk.layer1, trunk.layer2, trunk.layer3, trunk.layer4)
        c = int(cfg.late_channels)
        self.n_freq: int = int(cfg.late_fourier)
        enc = 2 + 4 * self.n_freq
        self.proj = nn.Conv2d(512, c, kernel_size=1)
        self.rel = nn.Linear(enc, c, bias=False)
        self.norm = nn.LayerNorm(2 * c + 512 + enc)
        self.mlp = nn.Sequential(nn.Linear(2 * c + 512 + enc, c), nn.ReLU(inplace=True))
        self.head_x = nn.Linear(c, self.n_bins[0])
        self.head_y = nn.Linear(c, self.n_bins[1])
        self.head_z = nn.Linear(c, self.n_bins[2])

    def image_features(self, image: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Goal-independent part, once per image: uint8 (B, S, S, 3) ->
        projected features (B, h*w, C), pooled features (B, 512), cell centres (h*w, 2) px."""
        s = image.shape[1]
        x = normalise_rgb(image, self.mean, self.std)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        f = self.layers(self.stem(x))
        h = f.shape[2]
        w = f.shape[3]
        p = self.proj(f).flatten(2).transpose(1, 2)  # (B, h*w, C)
        pooled = f.mean(dim=(2, 3))
        # Cell (i, j) covers the input extent [j, j+1) * s / w: its centre in pixel-centre
        # coordinates is (j + 0.5) * s / w - 0.5.
        cu = (torch.arange(w, dtype=torch.float32, device=image.device) + 0.5) * (s / w) - 0.5
        cv = (torch.arange(h, dtype=torch.float32, device=image.device) + 0.5) * (s / h) - 0.5
        cells = torch.stack(
            [cu.view(1, w).expand(h, w).reshape(-1), cv.view(h, 1).expand(h, w).reshape(-1)],
            dim=1,
        )
        return p, pooled, cells

    def goal_head(
        self, p: Tensor, pooled: Tensor, cells: Tensor, goal_px: Tensor, size: int
    ) -> Logits:
        """Goal-dependent part: features of :meth:`image_features`, goal_px (B, N, 2) px ->
        logits (B, N, n_axis)."""
        g = goal_px.to(torch.float32)
        rel = (cells.view(1, 1, -1, 2) - g.unsqueeze(2)) * (1.0 / size)  # (B, N, hw, 2)
        q = self.rel(_fourier(rel, self.n_freq))  # (B, N, hw, C)
        hcell = torch.relu(p.unsqueeze(1) + q)
        b = g.shape[0]
        n = g.shape[1]
        absg = _fourier(g * (2.0 / size) - 1.0, self.n_freq)  # (B, N, enc), in [-1, 1]
        z = torch.cat(
            [
                hcell.mean(dim=2),
                hcell.amax(dim=2),
                pooled.unsqueeze(1).expand(b, n, pooled.shape[1]),
                absg,
            ],
            dim=-1,
        )
        z = self.mlp(self.norm(z))
        return self.head_x(z), self.head_y(z), self.head_z(z)

    def logits_multi(self, image: Tensor, goal_px: Tensor) -> Logits:
        """See :meth:`GoalNet.logits_multi`; the backbone runs once per image."""
        p, pooled, cells = self.image_features(image)
        return self.goal_head(p, pooled, cells, goal_px, int(image.shape[1]))


class FoveaNet(GoalNet):
    """ResNet-18 over goal-centred views at K scales (see :mod:`retnav.data.transforms`).

    Input channels: the K views' normalised RGB (3K) and two constant planes holding the goal's
    position in the frame, scaled to [-1, 1] (the light's fall-off and the perspective depend
    on where in the view the goal is). The goal itself needs no layer: it is the centre pixel
    of every view, at sub-pixel precision. With ``light_cond`` three more constant planes
    hold the light pipe relative to the tip (``light`` (B, 3),
    :func:`retnav.data.transforms.light_geometry`), which sets how far the shadow moves per
    mm of height. With ``fovea_tip_factors`` the views centred on the tip follow the goal's
    (K counts both), and with ``shadow_plane_mm_per_px`` one more plane per tip view holds the
    height that a shadow ending at each pixel would mean (:meth:`_shadow_planes`).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__(cfg)
        self.n_levels: int = cfg.n_views
        self.frame_h: float = float(cfg.frame_hw[0])
        self.frame_w: float = float(cfg.frame_hw[1])
        self.light_cond: bool = bool(cfg.light_cond)
        mmpp = cfg.shadow_plane_mm_per_px
        self.shadow_plane: bool = mmpp is not None
        s = int(cfg.input_size)
        tip = [float(f) * float(mmpp) for f in cfg.fovea_tip_factors] if mmpp is not None else []
        # (K_tip, S) mm down +u from the tip, which sits at the centre of its views.
        u = torch.arange(s, dtype=torch.float32) - 0.5 * (s - 1)
        self.register_buffer("shadow_u_mm", torch.stack([u * mm for mm in tip]) if tip
                             else torch.zeros(0, s))
        n_in = 3 * self.n_levels + 2 + (3 if self.light_cond else 0) + len(tip)
        self.backbone = _resnet18_trunk(n_in)
        self.head_x = nn.Linear(512, self.n_bins[0])
        self.head_y = nn.Linear(512, self.n_bins[1])
        self.head_z = nn.Linear(512, self.n_bins[2])

    def forward(self, image: Tensor, goal_px: Tensor, light: Optional[Tensor] = None  # noqa: UP045
                ) -> Logits:
        """views (B, K, S, S, 3) uint8 (:func:`retnav.data.transforms.fovea_views`), goal_px
        (B, 2) float px in the full frame and, with ``light_cond``, light (B, 3) -> logits
        (B, n_x), (B, n_y), (B, n_z)."""
        b = image.shape[0]
        k = image.shape[1]
        s = image.shape[2]
        rgb = normalise_rgb(image.reshape(b * k, s, s, 3), self.mean, self.std)
        rgb = rgb.reshape(b, 3 * k, s, s)
        g = goal_px.to(torch.float32)
        scale = torch.tensor([2.0 / self.frame_w, 2.0 / self.frame_h], dtype=torch.float32,
                             device=g.device)
        pos = (g + 0.5) * scale - 1.0  # (B, 2), the frame's extent -> [-1, 1]
        planes = pos.view(b, 2, 1, 1).expand(b, 2, s, s)
        if self.light_cond:
            if light is None:
                raise ValueError("this network is light-conditioned (model.light_cond): give "
                                 "light (B, 3), retnav.data.transforms.light_geometry")
            lt = light.to(torch.float32).view(b, 3, 1, 1).expand(b, 3, s, s)
            if self.shadow_plane:
                x = torch.cat([rgb, planes, lt, self._shadow_planes(light, s)], dim=1)
            else:
                x = torch.cat([rgb, planes, lt], dim=1)
        else:
            x = torch.cat([rgb, planes], dim=1)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        f = self.backbone(x)
        return self.head_x(f), self.head_y(f), self.head_z(f)

    def _shadow_planes(self, light: Tensor, s: int) -> Tensor:
        """The height hypothesis per tip view: light (B, 3) (L / 10, H / 10, log(L / H))
        -> (B, K_tip, S, S), h / 2 mm at each pixel (constant along v).

        A shadow ending s mm down +u of the tip means h = H s / (L + s) above a flat retina;
        up +u (s < 0, toward the pipe) no shadow can end, and the plane continues the
        small-h slope H s / L so that it stays monotone. Clipped to [-2, 4] mm.
        """
        b = light.shape[0]
        lt = light.to(torch.float32)
        big_l = torch.clamp(lt[:, 0] * 10.0, min=0.1).view(b, 1, 1)
        big_h = torch.clamp(lt[:, 1] * 10.0, min=0.1).view(b, 1, 1)
        u = self.shadow_u_mm.unsqueeze(0)  # (1, K_tip, S)
        ahead = big_h * u / (big_l + torch.clamp(u, min=0.0))
        h = torch.clamp(ahead, min=-2.0, max=4.0) * 0.5  # (B, K_tip, S)
        return h.unsqueeze(2).expand(b, h.shape[1], s, s)

    def graph_logits(self, image: Tensor, goal_px: Tensor,
                     light: Optional[Tensor] = None) -> Logits:  # noqa: UP045
        """See :meth:`GoalNet.graph_logits`: here ``image`` holds the N goals' views
        (N, K, S, S, 3) uint8, ``goal_px`` (N, 2) full-frame px and ``light`` (N, 3) or
        None."""
        return self.forward(image, goal_px, light)

    def logits_multi(self, image: Tensor, goal_px: Tensor) -> Logits:
        """Not defined for the fovea: each goal has views of its own (use :meth:`forward`)."""
        raise NotImplementedError("FoveaNet takes per-goal views; call forward(views, goal_px)")


def build_net(cfg: ModelConfig) -> GoalNet:
    """The network that ``cfg.fusion`` selects (``cfg`` is validated first)."""
    cfg.validate()
    if cfg.fusion == "early":
        net: GoalNet = EarlyFusionNet(cfg)
    elif cfg.fusion == "late":
        net = LateFusionNet(cfg)
    elif cfg.fusion == "fovea":
        net = FoveaNet(cfg)
    else:
        raise ConfigError("model.fusion", cfg.fusion,
                          "'early', 'late' or 'fovea'")  # pragma: no cover
    if cfg.channels_last:
        net = net.to(memory_format=torch.channels_last)
    return net

