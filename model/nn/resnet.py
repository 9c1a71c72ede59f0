"""ResNet image backbone with optional DCNv2 stages, parameter names as torchvision / mmdet.

Names: ``conv1``, ``bn1``, ``layer{1..4}.{i}.conv{1,2,3}``, ``.bn{1,2,3}``, ``.downsample.{0,1}``; a
deformable 3x3 adds ``layer{s}.{i}.conv2.conv_offset`` (mmcv's DCNv2 names). torchvision's ``fc`` is
not built (a checkpoint's ``fc.*`` keys are reported as unexpected). So torchvision ImageNet weights,
mmdet/mmdet3d backbones and FCOS3D's ResNet-101-DCN load by key (see :mod:`model.nn.weights`).

``caffe_style`` reproduces mmdet's ``style='caffe'`` (stride in the first 1x1 conv of a bottleneck)
and converts the batch's ImageNet-normalised RGB into the BGR, 0..255, mean-subtracted input that
caffe-style checkpoints (FCOS3D's) were trained on.
"""

from __future__ import annotations

from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from model.config import BackboneConfig
from model.nn.deform_conv import ModulatedDeformConv2d, log_dcn_choice

__all__ = ["ResNet", "STAGE_BLOCKS"]

STAGE_BLOCKS: dict[int, tuple[int, int, int, int]] = {
    18: (2, 2, 2, 2), 34: (3, 4, 6, 3), 50: (3, 4, 6, 3), 101: (3, 4, 23, 3),
}

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
_CAFFE_MEAN_BGR = (103.530, 116.280, 123.675)


class _BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int, downsample: nn.Module | None,
                 dcn: bool, caffe_style: bool, dcn_impl: str = "auto") -> None:
        super().__init__()
        if dcn:
            raise ValueError("deformable convolution needs bottleneck blocks (ResNet-50/101)")
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class _Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int, downsample: nn.Module | None,
                 dcn: bool, caffe_style: bool, dcn_impl: str = "auto") -> None:
        super().__init__()
        s1, s2 = (stride, 1) if caffe_style else (1, stride)
        self.conv1 = nn.Conv2d(inplanes, planes, 1, s1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        if dcn:
            self.conv2: nn.Module = ModulatedDeformConv2d(planes, planes, 3, s2, 1, bias=False, impl=dcn_impl)
        else:
            self.conv2 = nn.Conv2d(planes, planes, 3, s2, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """ResNet-18/34/50/101 returning the feature maps of ``cfg.out_indices``.

    Input ``(N, 3, H, W)`` ImageNet-normalised RGB; output a list of ``(N, C_s, H/2^(s+2), W/2^(s+2))``
    for each selected stage ``s`` (0-based), ``C_s = width · 2^s · expansion``.
    """

    def __init__(self, cfg: BackboneConfig) -> None:
        super().__init__()
        self.cfg = cfg
        block = _BasicBlock if cfg.depth in (18, 34) else _Bottleneck
        if any(cfg.dcn_stages):
            log_dcn_choice(cfg.dcn_impl)
        width = cfg.width
        self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        inplanes = width
        self.out_channels: list[int] = []
        for s, blocks in enumerate(STAGE_BLOCKS[cfg.depth]):
            planes = width * 2 ** s
            stride = 1 if s == 0 else 2
            downsample = None
            if stride != 1 or inplanes != planes * block.expansion:
                downsample = nn.Sequential(nn.Conv2d(inplanes, planes * block.expansion, 1, stride, bias=False),
                                           nn.BatchNorm2d(planes * block.expansion))
            dcn = cfg.dcn_stages[s]
            layers = [block(inplanes, planes, stride, downsample, dcn, cfg.caffe_style, cfg.dcn_impl)]
            inplanes = planes * block.expansion
            layers += [block(inplanes, planes, 1, None, dcn, cfg.caffe_style, cfg.dcn_impl) for _ in range(1, blocks)]
            self.add_module(f"layer{s + 1}", nn.Sequential(*layers))
            self.out_channels.append(inplanes)
        self._freeze()

    @property
    def selected_channels(self) -> list[int]:
        """Channels of the returned maps, in ``out_indices`` order."""
        return [self.out_channels[i] for i in self.cfg.out_indices]

    def _freeze(self) -> None:
        if self.cfg.frozen_stages >= 0:
            for m in (self.conv1, self.bn1):
                for p in m.parameters():
                    p.requires_grad_(False)
        for s in range(1, self.cfg.frozen_stages + 1):
            for p in getattr(self, f"layer{s}").parameters():
                p.requires_grad_(False)

    def train(self, mode: bool = True) -> ResNet:
        """Frozen stages and, with ``norm_eval``, every BatchNorm stay in eval mode."""
        super().train(mode)
        if mode:
            if self.cfg.frozen_stages >= 0:
                self.bn1.eval()
            for s in range(1, self.cfg.frozen_stages + 1):
                getattr(self, f"layer{s}").eval()
            if self.cfg.norm_eval:
                for m in self.modules():
                    if isinstance(m, nn.BatchNorm2d):
                        m.eval()
        return self

    def _to_caffe_input(self, x: Tensor) -> Tensor:
        mean = x.new_tensor(_IMAGENET_MEAN)[None, :, None, None]
        std = x.new_tensor(_IMAGENET_STD)[None, :, None, None]
        rgb255 = (x * std + mean) * 255.0
        return rgb255.flip(1) - x.new_tensor(_CAFFE_MEAN_BGR)[None, :, None, None]

    def forward(self, x: Tensor) -> list[Tensor]:
        if self.cfg.caffe_style:
            x = self._to_caffe_input(x)
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        outs = []
        for s in range(4):
            layer = getattr(self, f"layer{s + 1}")
            if self.cfg.with_cp and self.training:
                for blk in layer:
                    x = checkpoint(blk, x, use_reentrant=False)
            else:
                x = layer(x)
            if s in self.cfg.out_indices:
                outs.append(x)
            if s >= max(self.cfg.out_indices):
                break
        return outs
