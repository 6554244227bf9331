"""Network input construction on the training/inference device (torch).

Only uint8 images and float goal pixels travel from the data loader; normalisation and the
goal layer are computed here, on the device, inside the model (so the exported artifact
contains them too and a predictor cannot get them wrong).

The goal layer. The paper attaches a *binary* goal image. At the network's input size a
resized pixel covers several source pixels (at 128 px, roughly 0.1 mm or more of the eye
surface), so a binary disc quantises the goal to a whole resized pixel: an XY error of up to
half a pixel, which is of the order of the target accuracy (<= 0.05 mm near the retina).
The default is therefore ``"gaussian"``: ``exp(-r^2 / (2 sigma^2))`` around the exact
sub-pixel goal; with sigma >= ~0.8 px the sampled spot's intensity-weighted centroid equals
the goal to well under 0.01 px, so the position information survives resizing. ``"binary"``
keeps the paper's disc (radius ``mask_sigma_px``, at least sqrt(0.5) px so that the pixel
nearest the goal is always lit).

Pixel convention (as :mod:`retnav.data.transforms`): u right, v down, integer coordinates at
pixel centres.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from retnav.errors import ConfigError, DataError

# The smallest disc radius that always contains the pixel centre nearest to any point.
MIN_DISC_RADIUS_PX = 0.7072


def normalise_rgb(image: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """uint8 (B, S, S, 3) RGB -> float32 (B, 3, S, S), ``(image / 255 - mean) / std``.

    ``mean`` and ``std`` are (3,) float32 tensors of the values in [0, 1].
    """
    # Contiguous NCHW on the uint8 copy (cheap): a permuted (channels-last) float tensor
    # sends the convolutions down a slower path on CPU (measured ~30% slower at batch 1).
    x = image.permute(0, 3, 1, 2).contiguous().to(torch.float32) * (1.0 / 255.0)
    return (x - mean.view(1, 3, 1, 1)) / std.view(1, 3, 1, 1)


def goal_layer(goal_px: Tensor, size: int, binary: bool, sigma_px: float) -> Tensor:
    """The goal layer: (B, 2) float px (u, v) in the resized image -> (B, 1, S, S) float32.

    Gaussian: ``exp(-((u - gu)^2 + (v - gv)^2) / (2 sigma^2))`` (1 at the goal). Binary: 1
    inside the disc of radius ``max(sigma_px, sqrt(0.5))`` around the goal, else 0.
    """
    g = goal_px.to(torch.float32)
    coords = torch.arange(size, dtype=torch.float32, device=goal_px.device)
    du = coords.view(1, size) - g[:, 0:1]  # (B, S) along u (columns)
    dv = coords.view(1, size) - g[:, 1:2]  # (B, S) along v (rows)
    if binary:
        r = max(sigma_px, 0.7072)  # MIN_DISC_RADIUS_PX (a literal for TorchScript)
        r2 = dv.unsqueeze(2) ** 2 + du.unsqueeze(1) ** 2
        layer = (r2 <= r * r).to(torch.float32)
    else:
        # Separable: the outer product of two 1-D Gaussians is the 2-D one, at O(B S) exp().
        k = -0.5 / (sigma_px * sigma_px)
        layer = torch.exp(k * dv * dv).unsqueeze(2) * torch.exp(k * du * du).unsqueeze(1)
    return layer.unsqueeze(1)


def check_goals(goal_px: Tensor, size: int | tuple[int, int]) -> None:
    """Raise :class:`DataError` unless every goal is finite and inside the image.

    ``size``: S of an (S, S) input, or (W, H) of a frame. The image extent is
    [-0.5, W - 0.5) x [-0.5, H - 0.5). This forces a device sync; callers on a hot path check
    once per many batches instead.
    """
    if goal_px.ndim != 2 or goal_px.shape[1] != 2:
        raise DataError(f"goal_px has shape {tuple(goal_px.shape)}; expected (B, 2) px")
    w, h = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
    g = goal_px.detach().to(torch.float64)
    hi = torch.tensor([w - 0.5, h - 0.5], dtype=torch.float64, device=g.device)
    ok = torch.isfinite(g).all(dim=1) & (g >= -0.5).all(dim=1) & (g < hi).all(dim=1)
    if not bool(ok.all()):
        row = int((~ok).nonzero()[0, 0])
        raise DataError(
            f"goal_px row {row} = {g[row].tolist()} is not a finite pixel inside the "
            f"{w}x{h} image (u in [-0.5, {w - 0.5}), v in [-0.5, {h - 0.5}))"
        )


def build_input(
    image: Tensor,
    goal_px: Tensor,
    *,
    mean: Sequence[float] | Tensor,
    std: Sequence[float] | Tensor,
    mask: str = "gaussian",
    mask_sigma_px: float = 1.0,
    check: bool = True,
) -> Tensor:
    """The early-fusion network input: normalised RGB plus the goal layer.

    Args:
        image: (B, S, S, 3) uint8 RGB, already resized (see
            :func:`retnav.data.transforms.resize_frame`).
        goal_px: (B, 2) float px (u right, v down) in the resized image.
        mean, std: (3,) per-channel RGB mean/std of values in [0, 1].
        mask: ``"gaussian"`` (default, keeps sub-pixel position) or ``"binary"`` (the paper's).
        mask_sigma_px: Gaussian sigma / disc radius (resized px), positive.
        check: verify dtype, shapes, and that goals are finite and inside the image.

    Returns:
        (B, 4, S, S) float32 on ``image``'s device: channels R, G, B (normalised), goal.
    """
    if mask not in ("gaussian", "binary"):
        raise ConfigError("model.mask", mask, "'gaussian' or 'binary'")
    if not (isinstance(mask_sigma_px, int | float) and mask_sigma_px > 0):
        raise ConfigError("model.mask_sigma_px", mask_sigma_px, "a positive number of pixels")
    if image.dtype != torch.uint8 or image.ndim != 4 or image.shape[3] != 3 or (
        image.shape[1] != image.shape[2]
    ):
        raise DataError(
            f"image has dtype {image.dtype} and shape {tuple(image.shape)}; expected uint8 "
            "(B, S, S, 3) RGB"
        )
    size = int(image.shape[1])
    if goal_px.shape != (image.shape[0], 2):
        raise DataError(
            f"goal_px has shape {tuple(goal_px.shape)}; expected ({image.shape[0]}, 2) px"
        )
    if check:
        check_goals(goal_px, size)
    dev = image.device
    mean_t = torch.as_tensor(mean, dtype=torch.float32, device=dev).reshape(3)
    std_t = torch.as_tensor(std, dtype=torch.float32, device=dev).reshape(3)
    rgb = normalise_rgb(image, mean_t, std_t)
    goal = goal_layer(goal_px.to(dev), size, mask == "binary", float(mask_sigma_px))
    return torch.cat([rgb, goal], dim=1)
