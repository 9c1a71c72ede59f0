"""ResNet / DCN / FPN and loading pretrained backbone weights by key."""

from __future__ import annotations

import logging

import pytest
import torch
from torch.nn import functional as F

from datatools.errors import DataError
from model.config import BackboneConfig
from model.nn.deform_conv import ModulatedDeformConv2d, deform_conv2d, resolve_dcn_impl
from model.nn.fpn import FPN
from model.nn.resnet import ResNet
from model.nn.weights import load_backbone_weights, remap_backbone_keys


class _Opaque:
    """A class a checkpoint would need to unpickle."""


def _cfg(depth: int, **kw) -> BackboneConfig:
    base = dict(depth=depth, dcn_stages=(False,) * 4, frozen_stages=-1, norm_eval=False)
    base.update(kw)
    return BackboneConfig(**base)


@pytest.mark.parametrize("depth, params", [(18, 11_689_512 - 513_000), (50, 25_557_032 - 2_049_000)])
def test_parameter_count_matches_torchvision_without_fc(depth, params):
    """torchvision's resnet18 / resnet50 counts minus their 1000-class ``fc``."""
    net = ResNet(_cfg(depth))
    assert sum(p.numel() for p in net.parameters()) == params


def test_resnet101_dcn_keys_are_torchvision_and_mmcv_names():
    net = ResNet(_cfg(101, dcn_stages=(False, False, True, True)))
    keys = set(net.state_dict())
    for k in ("conv1.weight", "bn1.running_mean", "layer1.0.downsample.0.weight", "layer1.0.downsample.1.weight",
              "layer3.22.conv3.weight", "layer4.2.bn3.num_batches_tracked", "layer3.0.conv2.weight",
              "layer3.0.conv2.conv_offset.weight", "layer4.2.conv2.conv_offset.bias"):
        assert k in keys, k
    assert "layer2.0.conv2.conv_offset.weight" not in keys and not any(k.startswith("fc.") for k in keys)
    assert net.selected_channels == [512, 1024, 2048]


def test_output_strides_and_caffe_style():
    x = torch.randn(1, 3, 64, 96)
    net = ResNet(_cfg(50, width=16, caffe_style=True)).eval()
    outs = net(x)
    assert [tuple(o.shape[-2:]) for o in outs] == [(8, 12), (4, 6), (2, 3)]
    assert net.layer2[0].conv1.stride == (2, 2) and net.layer2[0].conv2.stride == (1, 1)
    pyt = ResNet(_cfg(50, width=16))
    assert pyt.layer2[0].conv1.stride == (1, 1) and pyt.layer2[0].conv2.stride == (2, 2)


def test_frozen_stages_and_norm_eval():
    net = ResNet(_cfg(18, width=16, frozen_stages=1, norm_eval=True)).train()
    assert not any(p.requires_grad for p in net.layer1.parameters()) and not net.conv1.weight.requires_grad
    assert all(p.requires_grad for p in net.layer2.parameters())
    assert not any(m.training for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d))


def test_dcn_reduces_to_convolution():
    torch.manual_seed(0)
    layer = ModulatedDeformConv2d(6, 4, 3, stride=2, padding=1).double()
    x = torch.randn(2, 6, 11, 13, dtype=torch.float64)
    # Fresh layer: zero offsets, mask sigmoid(0) = 0.5.
    torch.testing.assert_close(layer(x), 0.5 * F.conv2d(x, layer.weight, None, 2, 1))
    # A one-pixel offset along +x equals a convolution of the input shifted left (away from the border).
    off = torch.zeros(2, 18, 6, 7, dtype=torch.float64)
    off[:, 1::2] = 1.0
    mask = torch.ones(2, 9, 6, 7, dtype=torch.float64)
    shifted = torch.zeros_like(x)
    shifted[..., :-1] = x[..., 1:]
    got = deform_conv2d(x, off, mask, layer.weight, None, 2, 1, 1)
    torch.testing.assert_close(got[..., 1:], F.conv2d(shifted, layer.weight, None, 2, 1)[..., 1:])
    # Gradients reach the offset predictor.
    layer.conv_offset.weight.data.normal_(0, 0.1)
    layer(x).square().sum().backward()
    assert layer.conv_offset.weight.grad.abs().sum() > 0 and torch.isfinite(layer.conv_offset.weight.grad).all()


def test_fpn_levels_and_mmdet_names():
    fpn = FPN([32, 64, 128], 16, 4)
    feats = [torch.randn(2, 32, 16, 24), torch.randn(2, 64, 8, 12), torch.randn(2, 128, 4, 6)]
    outs = fpn(feats)
    assert [tuple(o.shape) for o in outs] == [(2, 16, 16, 24), (2, 16, 8, 12), (2, 16, 4, 6), (2, 16, 2, 3)]
    assert {"lateral_convs.0.conv.weight", "fpn_convs.3.conv.bias"} <= set(fpn.state_dict())


def test_load_mmdet_style_checkpoint(tmp_path):
    src = ResNet(_cfg(18, width=16))
    state = {f"img_backbone.{k}": v.clone() for k, v in src.state_dict().items()}
    state["img_backbone.fc.weight"] = torch.zeros(10, 128)
    state["img_neck.lateral_convs.0.conv.weight"] = torch.zeros(1)
    state["img_backbone.layer1.0.conv1.weight"] = torch.zeros(3, 3, 1, 1)      # wrong shape
    del state["img_backbone.layer4.1.bn2.running_var"]
    path = tmp_path / "det.pth"
    torch.save({"meta": {"epoch": 12}, "state_dict": state}, path)
    dst = ResNet(_cfg(18, width=16))
    report = load_backbone_weights(dst, path)
    assert report.unexpected == ("fc.weight",)
    assert report.missing == ("layer4.1.bn2.running_var",)
    assert [k for k, _, _ in report.shape_mismatch] == ["layer1.0.conv1.weight"]
    torch.testing.assert_close(dst.layer3[1].conv2.weight, src.layer3[1].conv2.weight)
    assert not torch.equal(dst.layer1[0].conv1.weight, torch.zeros(16, 16, 3, 3))
    assert "loaded" in report.summary()


def test_load_torchvision_style_and_bad_files(tmp_path):
    src = ResNet(_cfg(18, width=16))
    state = {f"module.{k}": v for k, v in src.state_dict().items()}
    path = tmp_path / "tv.pth"
    torch.save(state, path)
    report = load_backbone_weights(ResNet(_cfg(18, width=16)), path)
    assert not report.missing and not report.unexpected
    assert remap_backbone_keys({"backbone.a": torch.zeros(1), "neck.b": torch.zeros(1)}) == {"a": torch.zeros(1)}
    with pytest.raises(DataError, match="not found"):
        load_backbone_weights(src, tmp_path / "missing.pth")
    bad = tmp_path / "object.pth"
    torch.save({"cfg": _Opaque()}, bad)           # needs unpickling a class: refused by weights_only
    with pytest.raises(DataError, match="cannot read"):
        load_backbone_weights(src, bad)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="cannot read"):
        load_backbone_weights(src, garbage)
    empty = tmp_path / "empty.pth"
    torch.save({"meta": {"epoch": 1}}, empty)
    with pytest.raises(DataError, match="no state dict"):
        load_backbone_weights(src, empty)


def _tv_available() -> bool:
    return resolve_dcn_impl("auto") == "torchvision"


def test_dcn_impl_is_explicit_logged_and_refused_when_unusable(caplog):
    assert ModulatedDeformConv2d(4, 4, impl="torch").impl == "torch"
    assert resolve_dcn_impl("auto") in ("torch", "torchvision")
    with pytest.raises(ValueError, match="must be one of"):
        ModulatedDeformConv2d(4, 4, impl="cuda")
    if not _tv_available():
        assert ModulatedDeformConv2d(4, 4).impl == "torch"
        with pytest.raises(RuntimeError, match="torchvision unusable"):
            ModulatedDeformConv2d(4, 4, impl="torchvision")
    with caplog.at_level(logging.INFO, logger="model.nn.deform_conv"):
        net = ResNet(_cfg(50, width=16, dcn_stages=(False, False, True, True), dcn_impl="torch"))
    assert net.layer3[0].conv2.impl == "torch" and net.layer4[2].conv2.impl == "torch"
    assert any("deformable convolution: torch (asked torch" in r.getMessage() for r in caplog.records)


@pytest.mark.skipif(not _tv_available(), reason="torchvision.ops.deform_conv2d does not run beside this torch")
def test_torchvision_dcn_equals_the_plain_reference_values_and_gradients():
    torch.manual_seed(0)
    ref = ModulatedDeformConv2d(6, 5, 3, stride=2, padding=1, bias=True, impl="torch").double()
    ref.conv_offset.weight.data.normal_(0, 0.5)         # offsets of a few pixels, some leaving the image
    ref.conv_offset.bias.data.normal_(0, 1.0)
    tv = ModulatedDeformConv2d(6, 5, 3, stride=2, padding=1, bias=True, impl="torchvision").double()
    tv.load_state_dict(ref.state_dict())
    x = torch.randn(2, 6, 11, 13, dtype=torch.float64)
    xr, xt = x.clone().requires_grad_(), x.clone().requires_grad_()
    yr, yt = ref(xr), tv(xt)
    torch.testing.assert_close(yt, yr)
    g = torch.randn_like(yr)
    yr.backward(g)
    yt.backward(g)
    torch.testing.assert_close(xt.grad, xr.grad)
    for (name, pr), pt in zip(ref.named_parameters(), tv.parameters()):
        torch.testing.assert_close(pt.grad, pr.grad, msg=name)
