"""LiteDet: the EfficientNet-Lite backbone, a small FPN neck and TTFNet-style heads.

Same interface as ContainerNet (``tools/train_detector.py``): ``net(x)`` with x (B, 3, H, W)
RGB 0..1 returns centre-heat-map logits (B, 1, H/s, W/s) and the four distances from each
cell centre to the box sides, in input pixels (B, 4, H/s, W/s), s = ``net.stride`` (8, or 4
for ``build_net(stride=4)``).  So the targets, losses and the exported decoding
(``Exported.wrap``: 3x3 peaks or every cell, YOLO rows cx, cy, w, h, score) are shared with
the from-scratch model and ``vat.detect`` reads either.

Neck: 1x1 lateral convolutions bring the stride 8 / 16 / 32 maps to ``width`` channels; a
top-down pass (nearest upsampling, sum, depthwise-separable 3x3) carries the stride-32
context down to stride 8, where both heads (two depthwise-separable layers each) run.

With ``stride=4`` the outputs go one level finer: the stride-8 heads' logits, each cell
repeated over 2x2, plus a correction from a narrow branch (``fine_width`` channels) on the
backbone's stride-4 features and the stride-8 neck map (1x1 laterals, a
depthwise-separable 3x3, a 1x1 to the five logits).  Two containers whose centres share a
stride-8 cell (stacks seen from afar, a few pixels a container) get a cell each.  The
branch's last layer starts at zero, so a stride-4 net given a stride-8 net's weights
(:func:`widen_to_stride_4`) computes that net's maps, upsampled: training goes on from
there rather than from random heads.
"""
from __future__ import annotations

NECK_WIDTH = 96
FINE_WIDTH = 48
"""Channels of the stride-4 branch (``stride=4``): half the neck's, as it runs on four times the cells."""


def build_net(backbone: str = "efficientnet-lite0", pretrained: bool = True, width: int = NECK_WIDTH,
              stride: int = 8, fine_width: int = FINE_WIDTH):
    from torch import nn
    import torch.nn.functional as F

    from .backbone import build_backbone

    def cbr(cin, cout, k=1):
        return nn.Sequential(nn.Conv2d(cin, cout, k, 1, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))

    def sep(c):
        return nn.Sequential(nn.Conv2d(c, c, 3, 1, 1, groups=c, bias=False), nn.BatchNorm2d(c), cbr(c, c))

    if stride not in (4, 8):
        raise ValueError(f"LiteDet: stride {stride}: 8 or 4")

    class LiteDet(nn.Module):
        def __init__(self):
            super().__init__()
            self.stride = stride
            self.backbone = build_backbone(backbone, pretrained, fine=stride == 4)
            chans = self.backbone.channels[1:] if stride == 4 else self.backbone.channels
            self.lat = nn.ModuleList([cbr(c, width) for c in chans])
            self.smooth = nn.ModuleList([sep(width) for _ in chans[:-1]])
            self.top = sep(width)
            self.heat = nn.Sequential(sep(width), sep(width), nn.Conv2d(width, 1, 1))
            self.box = nn.Sequential(sep(width), sep(width), nn.Conv2d(width, 4, 1))
            nn.init.constant_(self.heat[-1].bias, -4.6)
            if stride == 4:
                self.fine_lat = cbr(self.backbone.channels[0], fine_width)
                self.fine_top = cbr(width, fine_width)
                self.fine = nn.Sequential(sep(fine_width), nn.Conv2d(fine_width, 5, 1))
                nn.init.zeros_(self.fine[-1].weight), nn.init.zeros_(self.fine[-1].bias)  # adds nothing at first

        def forward(self, x):
            feats = self.backbone(x)
            if stride == 4:
                f4, feats = feats[0], feats[1:]
            p = self.top(self.lat[-1](feats[-1]))
            for i in range(len(feats) - 2, -1, -1):
                lat = self.lat[i](feats[i])
                p = self.smooth[i](lat + F.interpolate(p, size=lat.shape[-2:], mode="nearest"))
            heat, box = self.heat(p), self.box(p)
            if stride == 4:  # the stride-8 logits, each cell over 2x2, plus the stride-4 correction
                fine = self.fine(self.fine_lat(f4) + F.interpolate(self.fine_top(p), size=f4.shape[-2:], mode="nearest"))
                heat = F.interpolate(heat, size=f4.shape[-2:], mode="nearest") + fine[:, :1]
                box = F.interpolate(box, size=f4.shape[-2:], mode="nearest") + fine[:, 1:]
            return heat, F.softplus(box) * 16.0

    return LiteDet()


def widen_to_stride_4(net8, net4):
    """``net4`` (built with ``stride=4``) given every weight of ``net8`` (stride 8); its new
    stride-4 branch keeps its initial weights (zero gain at its end), so both compute the
    same maps, ``net4``'s upsampled.  Returns ``net4``."""
    missing, unexpected = net4.load_state_dict(net8.state_dict(), strict=False)
    if unexpected or any(not k.startswith("fine") for k in missing):
        raise SystemExit(f"train: the stride-8 weights do not fit the stride-4 net ({unexpected or missing})")
    return net4
