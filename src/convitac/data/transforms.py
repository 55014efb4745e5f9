"""Batched, on-device image transforms: normalisation and SimCLR-style augmentation.

Everything works on whole batches ``(M, 3, H, W)`` on the training device; nothing loops over
samples in Python (DESIGN section 7).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

MEAN = (0.485, 0.456, 0.406)  # ImageNet statistics, as timm's ViTs expect
STD = (0.229, 0.224, 0.225)


def to_unit(x: torch.Tensor) -> torch.Tensor:
    """uint8 -> float in [0, 1] (any leading shape)."""
    return x.float().div_(255.0)


def normalize(x: torch.Tensor) -> torch.Tensor:
    """Float images in [0, 1] with channels at dim -3 -> ImageNet-normalised."""
    mean = torch.tensor(MEAN, device=x.device, dtype=x.dtype).view(3, 1, 1)
    std = torch.tensor(STD, device=x.device, dtype=x.dtype).view(3, 1, 1)
    return (x - mean) / std


def prepare(x: torch.Tensor) -> torch.Tensor:
    """uint8 batch -> normalised float batch, e.g. (B, N, 3, H, W)."""
    return normalize(to_unit(x))


def _gaussian_blur(x: torch.Tensor, sigma: torch.Tensor, radius: int) -> torch.Tensor:
    """Separable Gaussian blur with a per-image sigma. x: (M, 3, H, W), sigma: (M,)."""
    m = x.shape[0]
    offs = torch.arange(-radius, radius + 1, device=x.device, dtype=x.dtype)
    k = torch.exp(-(offs.view(1, -1) ** 2) / (2 * sigma.view(-1, 1) ** 2))  # (M, 2r+1)
    k = k / k.sum(1, keepdim=True)
    # Depthwise conv with one kernel per image: fold images into channels.
    xc = x.reshape(1, m * 3, *x.shape[-2:])  # (1, M*3, H, W)
    kh = k.repeat_interleave(3, 0).view(m * 3, 1, 1, -1)  # (M*3, 1, 1, K)
    xc = F.conv2d(F.pad(xc, (radius, radius, 0, 0), mode="reflect"), kh, groups=m * 3)
    xc = F.conv2d(
        F.pad(xc, (0, 0, radius, radius), mode="reflect"), kh.transpose(-1, -2), groups=m * 3
    )
    return xc.view_as(x)


def simclr_augment(
    x: torch.Tensor,
    crop_scale: tuple[float, float] = (0.5, 1.0),
    flip: float = 0.5,
    jitter: float = 0.4,
    jitter_prob: float = 0.8,
    gray_prob: float = 0.2,
    blur_prob: float = 0.5,
) -> torch.Tensor:
    """SimCLR's augmentation family on a batch (Chen et al. 2020, appendix A), vectorised.

    Random resized crop (one affine ``grid_sample``), horizontal flip, colour jitter
    (brightness, contrast, saturation), random grayscale and Gaussian blur.

    Args:
        x: (M, 3, H, W) float in [0, 1].
    Returns:
        (M, 3, H, W) float in [0, 1].
    """
    m, _, h, w = x.shape
    dev, dt = x.device, x.dtype
    u = lambda *s: torch.rand(*s, device=dev, dtype=dt)  # noqa: E731
    # Random resized crop + flip as one affine map of the sampling grid.
    area = crop_scale[0] + (crop_scale[1] - crop_scale[0]) * u(m)
    log_r = (u(m) - 0.5) * 2 * math.log(4 / 3)
    sx = torch.sqrt(area * torch.exp(log_r)).clamp(max=1.0)
    sy = torch.sqrt(area / torch.exp(log_r)).clamp(max=1.0)
    tx = (1 - sx) * (2 * u(m) - 1)
    ty = (1 - sy) * (2 * u(m) - 1)
    sign = torch.where(u(m) < flip, -1.0, 1.0).to(dt)
    theta = torch.zeros(m, 2, 3, device=dev, dtype=dt)
    theta[:, 0, 0], theta[:, 0, 2] = sx * sign, tx
    theta[:, 1, 1], theta[:, 1, 2] = sy, ty
    grid = F.affine_grid(theta, [m, 3, h, w], align_corners=False)
    x = F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection", align_corners=False)
    # Colour jitter, applied to a random subset.
    on = (u(m) < jitter_prob).to(dt).view(m, 1, 1, 1)
    bright = 1 + jitter * (2 * u(m, 1, 1, 1) - 1)
    contrast = 1 + jitter * (2 * u(m, 1, 1, 1) - 1)
    sat = 1 + jitter * (2 * u(m, 1, 1, 1) - 1)
    gray = (x * torch.tensor([0.299, 0.587, 0.114], device=dev, dtype=dt).view(1, 3, 1, 1)).sum(
        1, keepdim=True
    )
    y = x * bright
    y = (y - y.mean((1, 2, 3), keepdim=True)) * contrast + y.mean((1, 2, 3), keepdim=True)
    gy = gray * bright
    y = gy + (y - gy) * sat
    x = torch.lerp(x, y.clamp(0, 1), on)
    # Random grayscale.
    g_on = (u(m) < gray_prob).to(dt).view(m, 1, 1, 1)
    gray = (x * torch.tensor([0.299, 0.587, 0.114], device=dev, dtype=dt).view(1, 3, 1, 1)).sum(
        1, keepdim=True
    )
    x = torch.lerp(x, gray.expand_as(x), g_on)
    # Gaussian blur with sigma in [0.1, 2] pixels (scaled to the image), on a random subset.
    radius = max(1, round(h / 20))
    sigma = 0.1 + (radius - 0.1) * u(m)
    b_on = (u(m) < blur_prob).to(dt).view(m, 1, 1, 1)
    return torch.lerp(x, _gaussian_blur(x, sigma, radius), b_on)


def light_augment(x: torch.Tensor, strength: float = 0.15) -> torch.Tensor:
    """Stage-2 augmentation: brightness/contrast jitter per sequence. x: (B, N, 3, H, W) in [0, 1]."""
    b = x.shape[0]
    u = lambda: torch.rand(b, 1, 1, 1, 1, device=x.device, dtype=x.dtype)  # noqa: E731
    mean = x.mean((2, 3, 4), keepdim=True)
    return (
        (x - mean) * (1 + strength * (2 * u() - 1)) + mean * (1 + strength * (2 * u() - 1))
    ).clamp(0, 1)
