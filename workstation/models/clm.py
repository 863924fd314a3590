"""Contact Localisation Model (thesis section 4.3): tactile image -> stem location s in [0, 1].

Two convolutional and three dense layers, then a sigmoid; s = 0 at the finger base
(camera), 1 at the tip. As in the lab's code the input is the difference between a
frame and the no-contact reference frame of the same finger, so the network sees
only what the contact changed (marker displacement), not the membrane's own look.

    diff (3, 64, 64) in [-1, 1]
      -> conv 3->16 5x5, ReLU, maxpool 2      (16, 32, 32)
      -> conv 16->32 5x5, ReLU, maxpool 2     (32, 16, 16) -> flatten 8192
      -> dense 8192->128, ReLU -> 128->32, ReLU -> 32->1, sigmoid     s
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn


@dataclass(frozen=True)
class CLMConfig:
    image_size: int = 64  # square input side, pixels (same as the TFM's output)
    image_channels: int = 3  # RGB
    conv_channels: tuple[int, int] = (16, 32)  # the two convs' outputs; small: s is one number
    conv_kernel: int = 5  # both convs
    hidden: tuple[int, int] = (128, 32)  # the first two dense layers' widths

    def __post_init__(self) -> None:
        if self.image_size % 4 or self.image_size < 8:
            raise ValueError(f"image_size must be a multiple of 4 and >= 8, got {self.image_size}")
        if self.conv_kernel % 2 == 0:
            raise ValueError("conv_kernel must be odd")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["conv_channels"], d["hidden"] = list(self.conv_channels), list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CLMConfig:
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown CLMConfig fields {sorted(unknown)}")
        kwargs = dict(d)
        for key in ("conv_channels", "hidden"):
            if key in kwargs:
                kwargs[key] = tuple(kwargs[key])
        return cls(**kwargs)


class CLM(nn.Module):
    def __init__(self, config: CLMConfig | None = None) -> None:
        super().__init__()
        cfg = config or CLMConfig()
        self.config = cfg
        c1, c2 = cfg.conv_channels
        k, pad = cfg.conv_kernel, cfg.conv_kernel // 2
        self.conv1 = nn.Conv2d(cfg.image_channels, c1, k, padding=pad)
        self.conv2 = nn.Conv2d(c1, c2, k, padding=pad)
        self.pool = nn.MaxPool2d(2, stride=2)
        flat = c2 * (cfg.image_size // 4) ** 2
        self.fc1 = nn.Linear(flat, cfg.hidden[0])
        self.fc2 = nn.Linear(cfg.hidden[0], cfg.hidden[1])
        self.fc3 = nn.Linear(cfg.hidden[1], 1)

    def forward(self, diff: Tensor) -> Tensor:
        """diff = frame - reference, (B, 3, H, W) with frames in [0, 1] -> s (B,) in [0, 1]."""
        cfg = self.config
        if diff.ndim != 4 or diff.shape[1:] != (cfg.image_channels, cfg.image_size, cfg.image_size):
            raise ValueError(f"diff must be (B, {cfg.image_channels}, {cfg.image_size}, {cfg.image_size}), "
                             f"got {tuple(diff.shape)}")
        x = self.pool(torch.relu(self.conv1(diff)))  # (B, 16, H/2, W/2)
        x = self.pool(torch.relu(self.conv2(x)))  # (B, 32, H/4, W/4)
        x = x.flatten(1)  # (B, 32*H/4*W/4)
        x = torch.relu(self.fc1(x))  # (B, 128)
        x = torch.relu(self.fc2(x))  # (B, 32)
        return torch.sigmoid(self.fc3(x)).squeeze(1)  # (B,)
