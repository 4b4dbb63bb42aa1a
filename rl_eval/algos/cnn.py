"""The paper's image network: a five-layer residual CNN, then the speed, then two dense layers.

"We use a five-layer residual CNN to process the image input, and the input size is 160x80 RGB.
After five convolution layers, the network receives the speed v and combines it with CNN's output.
After another two dense layers, it returns the final result." (Sec. 5.1)
"""

from __future__ import annotations

import torch
import torch.nn as nn


class ResidualCNN(nn.Module):
    """conv(stride 2) -> 4 residual conv layers (stride 1, 2, 1, 2) -> pool; + speed -> 2 dense.

    The input is one flat vector per sample: the image's pixels (``image_shape``, channels first),
    then the speed, as :mod:`rl_eval.envs.front_view` makes it.
    """

    def __init__(self, image_shape: tuple[int, int, int] = (3, 80, 160), channels: int = 16, out_dim: int = 64) -> None:
        super().__init__()
        self.image_shape = tuple(image_shape)
        self.n_pix = int(image_shape[0] * image_shape[1] * image_shape[2])
        self.stem = nn.Conv2d(image_shape[0], channels, 5, stride=2, padding=2)
        self.convs = nn.ModuleList([nn.Conv2d(channels, channels, 3, stride=s, padding=1) for s in (1, 2, 1, 2)])
        self.pool = nn.AdaptiveAvgPool2d((4, 8))
        self.dense = nn.Sequential(nn.Linear(channels * 32 + 1, 256), nn.ReLU(), nn.Linear(256, out_dim), nn.Tanh())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        img = x[:, : self.n_pix].reshape(-1, *self.image_shape)
        speed = x[:, self.n_pix : self.n_pix + 1]
        h = torch.relu(self.stem(img))
        for conv in self.convs:
            y = torch.relu(conv(h))
            if y.shape == h.shape:
                h = h + y  # residual connection
            else:
                h = y + nn.functional.avg_pool2d(h, 2, ceil_mode=True)[..., : y.shape[-2], : y.shape[-1]]
        z = self.pool(h).flatten(1)
        return self.dense(torch.cat([z, speed], 1))
