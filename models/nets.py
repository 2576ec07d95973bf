"""Networks: the image segmenter, the S-BEV autoencoder (paper III-C) and the 3-DoF regressor (III-D)."""

from __future__ import annotations

import torch
from torch import nn


def _conv(cin: int, cout: int, k: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class Residual(nn.Module):
    """A 3x3 block with an identity skip."""

    def __init__(self, ch: int):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(ch, ch, 3, 1, 1), nn.BatchNorm2d(ch), nn.ReLU(inplace=True), nn.Conv2d(ch, ch, 3, 1, 1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x + self.body(x))


class SegNet(nn.Module):
    """A small encoder-decoder with skips between matching resolutions; logits at input size."""

    def __init__(self, num_classes: int, width: int = 16, input_norm: bool = True):
        super().__init__()
        w = width
        # per image and channel: a dim or tinted picture reaches the first layer like a clear one
        self.norm = nn.InstanceNorm2d(3) if input_norm else nn.Identity()
        self.d1 = _conv(3, w, 3, 2)
        self.d2 = _conv(w, 2 * w, 3, 2)
        self.d3 = nn.Sequential(_conv(2 * w, 4 * w, 3, 2), Residual(4 * w))
        self.u2 = _conv(4 * w + 2 * w, 2 * w, 3)
        self.u1 = _conv(2 * w + w, w, 3)
        self.head = nn.Conv2d(w, num_classes, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        a = self.d1(self.norm(x))
        b = self.d2(a)
        c = self.d3(b)
        up = nn.functional.interpolate(c, size=b.shape[-2:], mode="bilinear", align_corners=False)
        b2 = self.u2(torch.cat([up, b], 1))
        up = nn.functional.interpolate(b2, size=a.shape[-2:], mode="bilinear", align_corners=False)
        a2 = self.u1(torch.cat([up, a], 1))
        return nn.functional.interpolate(self.head(a2), size=size, mode="bilinear", align_corners=False)


class Encoder(nn.Module):
    """One-hot S-BEV (N, C, S, S) -> flat latent (N, latent_channels * (S/32)^2).

    Kernels shrink 7 -> 5 -> 3 as resolution falls; residual blocks are the skip connections.
    The input is one-hot, not class ids: ids are categories, and one-hot lets the network learn
    which classes are alike instead of trusting their order.
    """

    def __init__(self, num_classes: int, width: int = 16, latent_channels: int = 8):
        super().__init__()
        w = width
        self.net = nn.Sequential(
            _conv(num_classes, w, 7, 2),
            _conv(w, 2 * w, 5, 2),
            Residual(2 * w),
            _conv(2 * w, 4 * w, 3, 2),
            Residual(4 * w),
            _conv(4 * w, 4 * w, 3, 2),
            nn.Conv2d(4 * w, latent_channels, 3, 2, 1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.flatten(self.net(x), 1)


class Decoder(nn.Module):
    """Latent -> class probabilities at half the S-BEV's resolution (the loss compares with the
    target pooled 2x2): the full-resolution last layer would cost as much as the rest together."""

    def __init__(self, num_classes: int, size: int, width: int = 16, latent_channels: int = 8):
        super().__init__()
        w = width
        self.latent_channels = latent_channels
        self.side = size // 32

        def up(cin: int, cout: int) -> nn.Sequential:
            return nn.Sequential(nn.ConvTranspose2d(cin, cout, 4, 2, 1), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))

        self.net = nn.Sequential(
            up(latent_channels, 4 * w),
            Residual(4 * w),
            up(4 * w, 4 * w),
            up(4 * w, 2 * w),
            Residual(2 * w),
            up(2 * w, w),
            nn.Conv2d(w, num_classes, 3, 1, 1),
        )

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        z = z.view(z.shape[0], self.latent_channels, self.side, self.side)
        return torch.softmax(self.net(z), dim=1)


class AutoEncoder(nn.Module):
    def __init__(self, num_classes: int, size: int, width: int = 16, latent_channels: int = 8):
        super().__init__()
        if size % 32:
            from sbev.errors import ConfigError

            raise ConfigError(f"the autoencoder needs an S-BEV side divisible by 32, got {size}")
        self.encoder = Encoder(num_classes, width, latent_channels)
        self.decoder = Decoder(num_classes, size, width, latent_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(x))


class Regressor(nn.Module):
    """[one-hot(node), latent] -> [x / scale, y / scale, cos(theta), sin(theta)]: predicting the
    angle as a point on the circle means a wrap-around never produces a large loss."""

    def __init__(self, num_nodes: int, latent_dim: int, hidden: int = 256, dropout: float = 0.2):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(num_nodes + latent_dim, hidden),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(hidden, hidden // 2),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(hidden // 2, 4),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)
