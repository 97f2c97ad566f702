"""Fast-SCNN (Poudel, Liwicki & Cipolla, BMVC 2019), written from the paper's description.

Two branches share the first layers ("learning to downsample", to 1/8): a deep, narrow global
feature extractor runs at 1/32 (MobileNetV2 bottlenecks + pyramid pooling), and is fused back
into the 1/8 map (upsampled ×4, so input sides must be multiples of 32). A light classifier
predicts at 1/8; logits are upsampled bilinearly to the input size. ~1.1 M parameters.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from scenecl.benchmark.models.resize import resize_bilinear, upsample_logits
from scenecl.mapping.nyu40 import NUM_CLASSES

# ImageNet statistics: the network normalises its [0, 1] input itself, so every caller agrees.
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)
STRIDE = 32  # total downsampling of the global branch


def conv_bn(cin: int, cout: int, k: int = 1, stride: int = 1, groups: int = 1,
            dilation: int = 1, relu: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [
        nn.Conv2d(cin, cout, k, stride, padding=dilation * (k // 2), dilation=dilation,
                  groups=groups, bias=False),
        nn.BatchNorm2d(cout),
    ]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class DSConv(nn.Sequential):
    """Depthwise-separable 3×3 conv; no non-linearity between depthwise and pointwise parts."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__(
            conv_bn(cin, cin, 3, stride, groups=cin, relu=False),
            conv_bn(cin, cout, 1),
        )


class Bottleneck(nn.Module):
    """MobileNetV2 inverted residual: expand ×t, depthwise 3×3, linear projection."""

    def __init__(self, cin: int, cout: int, stride: int, expansion: int = 6):
        super().__init__()
        hidden = cin * expansion
        self.block = nn.Sequential(
            conv_bn(cin, hidden, 1),
            conv_bn(hidden, hidden, 3, stride, groups=hidden),
            conv_bn(hidden, cout, 1, relu=False),
        )
        self.residual = stride == 1 and cin == cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.block(x)
        return x + y if self.residual else y


class PyramidPooling(nn.Module):
    """PSPNet-style context: average-pool to 1×1, 2×2, 3×3, 6×6 bins, reduce, upsample, concat."""

    def __init__(self, channels: int, out_channels: int, bins: tuple[int, ...] = (1, 2, 3, 6)):
        super().__init__()
        self.bins = bins
        reduced = channels // len(bins)
        self.reduce = nn.ModuleList(conv_bn(channels, reduced, 1) for _ in bins)
        self.project = conv_bn(channels + reduced * len(bins), out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        pooled = [
            resize_bilinear(red(F.adaptive_avg_pool2d(x, b)), size)
            for b, red in zip(self.bins, self.reduce, strict=True)
        ]
        return self.project(torch.cat([x, *pooled], dim=1))


class LearningToDownsample(nn.Sequential):
    """Conv 3×3 (32) then two DSConvs (48, 64), all stride 2: the shared 1/8 map."""

    def __init__(self):
        super().__init__(conv_bn(3, 32, 3, 2), DSConv(32, 48, 2), DSConv(48, 64, 2))


class GlobalFeatureExtractor(nn.Module):
    """Bottleneck stages (64, s2), (96, s2), (128, s1), three blocks each, then pyramid pooling."""

    def __init__(self, cin: int = 64, stages=((64, 2), (96, 2), (128, 1)), blocks: int = 3,
                 out_channels: int = 128):
        super().__init__()
        layers: list[nn.Module] = []
        for cout, stride in stages:
            for i in range(blocks):
                layers.append(Bottleneck(cin, cout, stride if i == 0 else 1))
                cin = cout
        self.bottlenecks = nn.Sequential(*layers)
        self.ppm = PyramidPooling(cin, out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.ppm(self.bottlenecks(x))


class FeatureFusion(nn.Module):
    """Add the 1/8 map (1×1 conv) and the 1/32 map (×4 upsampled, dilated depthwise, 1×1 conv)."""

    def __init__(self, high_channels: int = 64, low_channels: int = 128, out_channels: int = 128,
                 scale: int = 4):
        super().__init__()
        self.high = conv_bn(high_channels, out_channels, 1, relu=False)
        self.low = nn.Sequential(
            conv_bn(low_channels, low_channels, 3, groups=low_channels, dilation=scale),
            conv_bn(low_channels, out_channels, 1, relu=False),
        )
        self.relu = nn.ReLU(inplace=True)

    def forward(self, high: torch.Tensor, low: torch.Tensor) -> torch.Tensor:
        low = resize_bilinear(low, high.shape[-2:])
        return self.relu(self.high(high) + self.low(low))


class Classifier(nn.Sequential):
    """Two DSConvs and a pointwise conv to class logits (at 1/8 resolution)."""

    def __init__(self, channels: int, num_classes: int):
        super().__init__(
            DSConv(channels, channels), DSConv(channels, channels),
            nn.Conv2d(channels, num_classes, 1),
        )


class AuxHead(nn.Sequential):
    """Deep supervision head for training only (the paper weights its losses 0.4)."""

    def __init__(self, channels: int, num_classes: int, hidden: int = 32):
        super().__init__(conv_bn(channels, hidden, 3), nn.Conv2d(hidden, num_classes, 1))


class FastSCNN(nn.Module):
    mean: torch.Tensor  # buffers: the input normalisation
    std: torch.Tensor

    def __init__(self, num_classes: int = NUM_CLASSES, aux: bool = False):
        super().__init__()
        self.num_classes = num_classes
        self.register_buffer("mean", torch.tensor(MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(STD).view(1, 3, 1, 1), persistent=False)
        self.downsample = LearningToDownsample()
        self.global_features = GlobalFeatureExtractor(64)
        self.fusion = FeatureFusion(64, 128, 128)
        self.classifier = Classifier(128, num_classes)
        # auxiliary heads on the 1/8 shared map and the 1/32 global map
        self.aux_heads = nn.ModuleList(
            [AuxHead(64, num_classes), AuxHead(128, num_classes)] if aux else []
        )
        self._init_weights()
        # NHWC is ~1.3-2x faster for these depthwise/pointwise convs with oneDNN (CPU) and cuDNN
        self.channels_last = True
        self.to(memory_format=torch.channels_last)

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    @staticmethod
    def check_input(x: torch.Tensor) -> None:
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"Fast-SCNN expects images B×3×H×W, got shape {tuple(x.shape)}")
        h, w = x.shape[-2:]
        if h % STRIDE or w % STRIDE:
            fit = (max(STRIDE, round(h / STRIDE) * STRIDE), max(STRIDE, round(w / STRIDE) * STRIDE))
            raise ValueError(
                f"Fast-SCNN input height and width must be multiples of {STRIDE} (its 1/32 branch "
                f"is fused into the 1/8 map); got {h}×{w}. Resize the images, e.g. to "
                f"{fit[0]}×{fit[1]} (data.image_size: [{fit[0]}, {fit[1]}])"
            )

    def _stages(self, x: torch.Tensor):
        self.check_input(x)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        high = self.downsample((x - self.mean) / self.std)
        low = self.global_features(high)
        return high, low, self.fusion(high, low)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Fused features (B, 128, H/8, W/8): the input of :attr:`classifier`."""
        return self._stages(x)[2]

    def decode(self, features: torch.Tensor, out_size, head: nn.Module | None = None):
        """Logits at ``out_size`` (h, w) from features, through ``head`` or the classifier;
        ``out_size=None``: at the features' resolution (1/8)."""
        logits = (self.classifier if head is None else head)(features)
        return logits if out_size is None else upsample_logits(logits, out_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(x), x.shape[-2:])

    def forward_with_aux(self, x: torch.Tensor):
        """(logits, [aux logits of the 1/8 and 1/32 maps]) — the list is empty without aux."""
        high, low, fused = self._stages(x)
        size = x.shape[-2:]
        aux = [self.decode(f, size, head)
               for f, head in zip((high, low), self.aux_heads, strict=False)]
        return self.decode(fused, size), aux


def fast_scnn(num_classes: int = NUM_CLASSES, aux: bool = False) -> FastSCNN:
    return FastSCNN(num_classes=num_classes, aux=aux)
