"""Feature pyramid network (top-down, mmdet's FPN with ``add_extra_convs='on_output'``).

Parameter names mirror mmdet (``lateral_convs.{i}.conv``, ``fpn_convs.{i}.conv``, the extra levels
continuing ``fpn_convs``), so an mmdet neck checkpoint loads by key too.
"""

from __future__ import annotations

from torch import Tensor, nn
from torch.nn import functional as F

__all__ = ["FPN"]


class _ConvModule(nn.Module):
    def __init__(self, cin: int, cout: int, kernel: int, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(x)


class FPN(nn.Module):
    """``len(in_channels)`` backbone maps -> ``num_levels`` maps of ``channels`` each.

    Levels beyond the inputs come from stride-2 3x3 convs on the previous output (ReLU before each,
    as ``relu_before_extra_convs``). Shapes: input maps ``(N, C_i, H_i, W_i)``, output
    ``(N, channels, H_l, W_l)`` with ``H_l`` halving per level.
    """

    def __init__(self, in_channels: list[int], channels: int, num_levels: int) -> None:
        super().__init__()
        self.lateral_convs = nn.ModuleList([_ConvModule(c, channels, 1) for c in in_channels])
        convs = [_ConvModule(channels, channels, 3) for _ in in_channels]
        convs += [_ConvModule(channels, channels, 3, 2) for _ in range(num_levels - len(in_channels))]
        self.fpn_convs = nn.ModuleList(convs)
        self.num_inputs = len(in_channels)

    def forward(self, feats: list[Tensor]) -> list[Tensor]:
        lat = [conv(f) for conv, f in zip(self.lateral_convs, feats)]
        for i in range(len(lat) - 1, 0, -1):
            lat[i - 1] = lat[i - 1] + F.interpolate(lat[i], size=lat[i - 1].shape[-2:], mode="nearest")
        outs = [self.fpn_convs[i](lat[i]) for i in range(self.num_inputs)]
        for conv in self.fpn_convs[self.num_inputs:]:
            outs.append(conv(F.relu(outs[-1])))
        return outs
