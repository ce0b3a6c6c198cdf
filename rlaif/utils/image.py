"""Image constants and augmentation shared by the critic, the reward models and the agents."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["CLIP_MEAN", "CLIP_STD", "RandomShiftsAug", "random_colour", "crop_around"]

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
"""CLIP's per-channel image mean (RGB, 0-1 scale): LLaVA-1.5's tower and the official LIV encoder."""
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
"""CLIP's per-channel image standard deviation."""


class RandomShiftsAug(nn.Module):
    """Random shift by up to ``pad`` pixels of replicate-padded images (DrQ-v2's augmentation).

    Each image of the batch gets its own integer shift in ``[0, 2 * pad]`` on
    both axes. ``mode="bilinear"`` is the original: replicate ``F.pad`` then a
    bilinear ``grid_sample`` at the shifted pixel centres (float output).
    ``mode="crop"`` (default) computes the same images as an integer crop with
    clamped indices (replicate padding), in the input's dtype: at integer
    shifts bilinear sampling *is* that crop, up to float rounding of the grid
    (tested to 1e-2 on the 0-255 scale), without the float copy and the
    interpolation. Needs square images.

    Examples:
        >>> aug = RandomShiftsAug(4)
        >>> aug(torch.zeros(2, 9, 84, 84, dtype=torch.uint8)).shape
        torch.Size([2, 9, 84, 84])
    """

    def __init__(self, pad: int = 4, *, mode: str = "crop") -> None:
        super().__init__()
        if mode not in ("crop", "bilinear"):
            raise ValueError(f"mode must be 'crop' or 'bilinear', got {mode!r}")
        self.pad, self.mode = int(pad), mode

    def forward(self, x: torch.Tensor, shift: torch.Tensor | None = None) -> torch.Tensor:
        n, c, h, w = x.shape
        if h != w:
            raise ValueError(f"RandomShiftsAug needs square images, got {h}x{w}")
        if shift is None:  # (N, 1, 1, 2) integer pixel shifts (x, y)
            shift = torch.randint(0, 2 * self.pad + 1, size=(n, 1, 1, 2), device=x.device)
        if self.mode == "crop":
            ar = torch.arange(h, device=x.device)
            cols = (shift[:, 0, 0, 0:1].long() + ar - self.pad).clamp_(0, w - 1)  # (N, W)
            rows = (shift[:, 0, 0, 1:2].long() + ar - self.pad).clamp_(0, h - 1)  # (N, H)
            flat = x.reshape(n, c, h * w)
            index = (rows.unsqueeze(2) * w + cols.unsqueeze(1)).reshape(n, 1, h * w).expand(n, c, h * w)
            return torch.gather(flat, 2, index).reshape(n, c, h, w)
        x = F.pad(x.float(), (self.pad,) * 4, mode="replicate")
        eps = 1.0 / (h + 2 * self.pad)
        arange = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * self.pad, device=x.device, dtype=x.dtype)[:h]
        arange = arange.unsqueeze(0).repeat(h, 1).unsqueeze(2)
        base_grid = torch.cat([arange, arange.transpose(1, 0)], dim=2).unsqueeze(0).repeat(n, 1, 1, 1)
        grid = base_grid + shift.to(x.dtype) * (2.0 / (h + 2 * self.pad))
        return F.grid_sample(x, grid, padding_mode="zeros", align_corners=False)


def random_colour(x: torch.Tensor, strength: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Random appearance of uint8 images ``(N, 3, H, W)``, each image its own: the RGB channels permuted, then
    a per-channel gain in ``[1 - strength, 1 + strength]`` and a brightness offset of up to ``strength / 4``
    of the range. Colour then says little about which task (or object) a frame shows, while geometry, the
    arm and what moved are kept. ``strength=0`` returns ``x`` unchanged.

    Examples:
        >>> x = torch.full((2, 3, 4, 4), 100, dtype=torch.uint8)
        >>> random_colour(x, 0.5, torch.Generator().manual_seed(0)).dtype
        torch.uint8
    """
    if strength < 0:
        raise ValueError(f"strength must be >= 0, got {strength}")
    if strength == 0:
        return x
    n, c = x.shape[:2]
    if c != 3:
        raise ValueError(f"random_colour needs RGB images (N, 3, H, W), got {tuple(x.shape)}")
    perm = torch.argsort(torch.rand(n, 3, generator=generator), dim=1)  # (N, 3) a permutation per image
    y = torch.gather(x, 1, perm[:, :, None, None].expand_as(x).to(x.device)).float()
    gain = 1.0 + strength * (2.0 * torch.rand(n, 3, 1, 1, generator=generator) - 1.0)
    offset = 255.0 * strength / 4.0 * (2.0 * torch.rand(n, 1, 1, 1, generator=generator) - 1.0)
    return (y * gain.to(y.device) + offset.to(y.device)).clamp_(0, 255).to(torch.uint8)


def crop_around(frames: torch.Tensor, centres: torch.Tensor, size: int) -> torch.Tensor:
    """``size x size`` windows of ``frames [..., C, H, W]`` centred on ``centres [..., 2]`` (``(row, col)`` pixels,
    e.g. the projected gripper); a window that would leave the frame is shifted back inside it (a NaN centre takes
    the frame's middle). Returns ``[..., C, size, size]`` in the frames' dtype."""
    h, w = frames.shape[-2:]
    if not 1 <= size <= min(h, w):
        raise ValueError(f"crop size must be between 1 and {min(h, w)} for {h}x{w} frames, got {size}")
    lead = frames.shape[:-3]
    if tuple(centres.shape) != (*lead, 2):
        raise ValueError(f"centres must have shape {(*lead, 2)} for frames {tuple(frames.shape)}, got "
                         f"{tuple(centres.shape)}")
    flat, c = frames.reshape(-1, *frames.shape[-3:]), centres.reshape(-1, 2).double()
    c = torch.where(torch.isnan(c).any(-1, keepdim=True), torch.tensor([h / 2, w / 2], dtype=torch.float64), c)
    top = (c[:, 0] - size / 2).round().long().clamp(0, h - size)
    left = (c[:, 1] - size / 2).round().long().clamp(0, w - size)
    rows = (top[:, None] + torch.arange(size))[:, None, :, None]  # N, 1, size, 1
    cols = (left[:, None] + torch.arange(size))[:, None, None, :]  # N, 1, 1, size
    out = flat[torch.arange(len(flat))[:, None, None, None], torch.arange(flat.shape[1])[None, :, None, None], rows, cols]
    return out.reshape(*lead, frames.shape[-3], size, size)
