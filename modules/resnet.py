"""A ResNet with bottleneck blocks (He et al. 2016; the v1.5 layout: the stride sits in each block's 3 x 3 conv),
written here because torchvision cannot be installed beside the project's CPU torch (docs/baselines.md,
Raster-perturb). ``ResNet(in_channels, [3, 4, 6, 3], 64)`` is ResNet-50's backbone: the 7 x 7 stride-2 stem conv
taking ``in_channels`` images, batch norm, ReLU, 3 x 3 stride-2 max pooling, four stages of bottlenecks
(widths 64, 128, 256, 512 inside, 4 x that out: 256 ... 2048), global average pooling. Randomly initialised
(He-normal convs, batch norm at weight 1, bias 0): no pretrained weights can be downloaded here.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

EXPANSION = 4  # a bottleneck's output width over its inner width


class Bottleneck(nn.Module):
    """1 x 1 (reduce) -> 3 x 3 (stride) -> 1 x 1 (expand), each with batch norm; the input added back (through a
    1 x 1 strided conv and batch norm where the shape changes), then ReLU."""

    def __init__(self, in_width: int, width: int, stride: int) -> None:
        super().__init__()
        out_width = width * EXPANSION
        self.body = nn.Sequential(
            nn.Conv2d(in_width, width, 1, bias=False), nn.BatchNorm2d(width), nn.ReLU(inplace=True),
            nn.Conv2d(width, width, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(width),
            nn.ReLU(inplace=True),
            nn.Conv2d(width, out_width, 1, bias=False), nn.BatchNorm2d(out_width))
        self.shortcut = (nn.Identity() if stride == 1 and in_width == out_width else
                         nn.Sequential(nn.Conv2d(in_width, out_width, 1, stride=stride, bias=False),
                                       nn.BatchNorm2d(out_width)))
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.relu(self.body(x) + self.shortcut(x))


class ResNet(nn.Module):
    """Images [B, in_channels, H, W] -> features [B, ``out_features``] (globally average-pooled); ``blocks``
    bottlenecks per stage, stage s of inner width ``width`` x 2^s, every stage after the first halving the
    resolution."""

    def __init__(self, in_channels: int, blocks: Sequence[int] = (3, 4, 6, 3), width: int = 64) -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(in_channels, width, 7, stride=2, padding=3, bias=False),
                                  nn.BatchNorm2d(width), nn.ReLU(inplace=True),
                                  nn.MaxPool2d(3, stride=2, padding=1))
        stages, in_width = [], width
        for s, count in enumerate(blocks):
            inner = width * 2**s
            stage = []
            for b in range(count):
                stage.append(Bottleneck(in_width, inner, 2 if s > 0 and b == 0 else 1))
                in_width = inner * EXPANSION
            stages.append(nn.Sequential(*stage))
        self.stages = nn.Sequential(*stages)
        self.out_features = in_width
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.stages(self.stem(x)).mean(dim=(2, 3))
