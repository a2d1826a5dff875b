"""LiteDet: the EfficientNet-Lite backbone, a small FPN neck and TTFNet-style heads.

Same interface as ContainerNet (``tools/train_detector.py``): ``net(x)`` with x (B, 3, H, W)
RGB 0..1 returns centre-heat-map logits (B, 1, H/8, W/8) and the four distances from each
stride-8 cell centre to the box sides, in input pixels (B, 4, H/8, W/8).  So the targets,
losses and the exported decoding (``Exported.wrap``: 3x3 peaks, YOLO rows cx, cy, w, h,
score) are shared with the from-scratch model and ``vat.detect`` reads either.

Neck: 1x1 lateral convolutions bring the stride 8 / 16 / 32 maps to ``width`` channels; a
top-down pass (nearest upsampling, sum, depthwise-separable 3x3) carries the stride-32
context down to stride 8, where both heads (two depthwise-separable layers each) run.
"""
from __future__ import annotations

NECK_WIDTH = 96


def build_net(backbone: str = "efficientnet-lite0", pretrained: bool = True, width: int = NECK_WIDTH):
    from torch import nn
    import torch.nn.functional as F

    from .backbone import build_backbone

    def cbr(cin, cout, k=1):
        return nn.Sequential(nn.Conv2d(cin, cout, k, 1, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))

    def sep(c):
        return nn.Sequential(nn.Conv2d(c, c, 3, 1, 1, groups=c, bias=False), nn.BatchNorm2d(c), cbr(c, c))

    class LiteDet(nn.Module):
        def __init__(self):
            super().__init__()
            self.backbone = build_backbone(backbone, pretrained)
            chans = self.backbone.channels
            self.lat = nn.ModuleList([cbr(c, width) for c in chans])
            self.smooth = nn.ModuleList([sep(width) for _ in chans[:-1]])
            self.top = sep(width)
            self.heat = nn.Sequential(sep(width), sep(width), nn.Conv2d(width, 1, 1))
            self.box = nn.Sequential(sep(width), sep(width), nn.Conv2d(width, 4, 1))
            nn.init.constant_(self.heat[-1].bias, -4.6)

        def features(self, x):
            feats = self.backbone(x)
            p = self.top(self.lat[-1](feats[-1]))
            for i in range(len(feats) - 2, -1, -1):
                lat = self.lat[i](feats[i])
                p = self.smooth[i](lat + F.interpolate(p, size=lat.shape[-2:], mode="nearest"))
            return p

        def forward(self, x):
            p = self.features(x)
            return self.heat(p), F.softplus(self.box(p)) * 16.0

    return LiteDet()
