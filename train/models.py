"""The networks: the 2D image MLP (handout §1.2) and the NeRF MLP (handout §2.3, Figure 4)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from train.encoding import encoded_dim, positional_encoding


def _xavier(module: nn.Module) -> None:
    for layer in module.modules():
        if isinstance(layer, nn.Linear):
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)


@dataclass
class ImageMLPConfig:
    num_frequencies: int = 6
    """L of the positional encoding of the 2D pixel coordinates (0 = raw coordinates)."""
    filter_size: int = 128
    """Width of the two hidden layers."""

    def to_dict(self) -> dict:
        return asdict(self)


class ImageMLP(nn.Module):
    """Three linear layers: encoded 2D coords -> filter_size -> filter_size -> RGB.

    ReLU, ReLU, Sigmoid. Input is the *already encoded* coordinates [n, in_dim]
    (the handout encodes once, outside the loop); `forward_coords` encodes for you.
    """

    def __init__(self, config: ImageMLPConfig = ImageMLPConfig()):
        super().__init__()
        self.config = config
        in_dim = encoded_dim(2, config.num_frequencies)
        self.layers = nn.Sequential(
            nn.Linear(in_dim, config.filter_size),
            nn.ReLU(),
            nn.Linear(config.filter_size, config.filter_size),
            nn.ReLU(),
            nn.Linear(config.filter_size, 3),
            nn.Sigmoid(),
        )
        _xavier(self)

    def forward(self, encoded: torch.Tensor) -> torch.Tensor:
        """encoded: [n, 2·(1 + 2L)] -> rgb [n, 3] in (0, 1)."""
        return self.layers(encoded)

    def forward_coords(self, coords: torch.Tensor) -> torch.Tensor:
        """coords: [n, 2] normalised pixel coordinates in [0, 1] -> rgb [n, 3]."""
        return self.forward(positional_encoding(coords, self.config.num_frequencies))


@dataclass
class NerfConfig:
    width: int = 256
    """Channels of the 8 trunk layers."""
    depth: int = 8
    """Number of trunk layers (ReLU after each)."""
    skip: int = 5
    """The encoded position is concatenated to this layer's activation (1-based), i.e. it
    enters layer skip + 1 (the handout: the fifth layer's activation feeds layer 6)."""
    pos_frequencies: int = 10
    """L for positions: 3·(1 + 2·10) = 63 inputs."""
    dir_frequencies: int = 4
    """L for directions: 3·(1 + 2·4) = 27 inputs."""
    color_width: int = 128
    """Width of the view-dependent ReLU layer before the RGB head."""

    def to_dict(self) -> dict:
        return asdict(self)


class NerfMLP(nn.Module):
    """The handout's Figure 4 NeRF MLP.

    forward(encoded_points [n, 63], encoded_dirs [n, 27]) -> (rgb [n, 3] sigmoid, sigma [n] raw).
    σ gets no activation here: compositing applies the ReLU.
    """

    def __init__(self, config: NerfConfig = NerfConfig()):
        super().__init__()
        self.config = config
        pos_dim = encoded_dim(3, config.pos_frequencies)
        dir_dim = encoded_dim(3, config.dir_frequencies)
        trunk = []
        for i in range(config.depth):
            in_dim = pos_dim if i == 0 else config.width
            if i == config.skip:  # layer skip+1 (1-based) sees [activation_skip, γ(x)]
                in_dim += pos_dim
            trunk.append(nn.Linear(in_dim, config.width))
        self.trunk = nn.ModuleList(trunk)
        self.sigma_head = nn.Linear(config.width, 1)
        self.feature_head = nn.Linear(config.width, config.width)
        self.color_layer = nn.Linear(config.width + dir_dim, config.color_width)
        self.rgb_head = nn.Linear(config.color_width, 3)
        _xavier(self)

    def forward(
        self, encoded_points: torch.Tensor, encoded_dirs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        h = encoded_points
        for i, layer in enumerate(self.trunk):
            if i == self.config.skip:
                h = torch.cat((h, encoded_points), dim=-1)
            h = torch.relu(layer(h))
        sigma = self.sigma_head(h).squeeze(-1)
        feature = self.feature_head(h)  # no activation (orange arrow)
        h = torch.relu(self.color_layer(torch.cat((feature, encoded_dirs), dim=-1)))
        rgb = torch.sigmoid(self.rgb_head(h))
        return rgb, sigma

    def forward_raw(
        self, points: torch.Tensor, directions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """points, directions: [n, 3] raw (directions need not be unit) -> rgb [n, 3], sigma [n].

        The form the ONNX graph exports: encoding and normalisation inside.
        """
        unit = directions / torch.linalg.vector_norm(directions, dim=-1, keepdim=True)
        return self.forward(
            positional_encoding(points, self.config.pos_frequencies),
            positional_encoding(unit, self.config.dir_frequencies),
        )
