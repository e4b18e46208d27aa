"""The networks: the paper's CNN and the ResNet-18 variant."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from classifiers.cnn import PaperCNN, build_model, load_backbone_weights


def test_paper_cnn_has_the_appendix_layout() -> None:
    net = PaperCNN(6)
    assert net.flat_features == 2048
    convs = [m for m in net.features if isinstance(m, torch.nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size) for c in convs] == [
        (3, 32, (3, 3)), (32, 64, (3, 3)), (64, 128, (3, 3))]
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in net.features) == 3
    assert sum(isinstance(m, torch.nn.MaxPool2d) for m in net.features) == 3
    linears = [m for m in net.head if isinstance(m, torch.nn.Linear)]
    assert [(lin.in_features, lin.out_features) for lin in linears] == [(2048, 256), (256, 6)]
    drop = [m for m in net.head if isinstance(m, torch.nn.Dropout)]
    assert len(drop) == 1 and drop[0].p == 0.5
    assert net.eval()(torch.zeros(2, 3, 32, 32)).shape == (2, 6)
    with pytest.raises(ValueError, match="multiple of 8"):
        PaperCNN(6, image_size=30)


def test_resnet18_loads_a_local_weights_file_and_keeps_its_own_head(tmp_path: Path) -> None:
    from torchvision.models import resnet18

    torch.manual_seed(1)
    source = resnet18(weights=None)  # a 1000-class head, as torchvision's files have
    path = tmp_path / "r18.pth"
    torch.save(source.state_dict(), path)
    net = build_model({"kind": "resnet18", "n_classes": 6})
    info = load_backbone_weights(net, path)
    assert info["file"] == "r18.pth" and info["tensors"] == len(source.state_dict()) - 2
    assert torch.equal(net.conv1.weight, source.conv1.weight)
    assert torch.equal(net.layer4[1].bn2.running_var, source.layer4[1].bn2.running_var)
    assert net.fc.out_features == 6

    torch.save(PaperCNN(6).state_dict(), tmp_path / "cnn.pth")
    with pytest.raises(ValueError, match="not a ResNet-18 state dict"):
        load_backbone_weights(build_model({"kind": "resnet18", "n_classes": 6}), tmp_path / "cnn.pth")
    (tmp_path / "junk.pth").write_bytes(b"junk")
    with pytest.raises(ValueError, match="cannot read a state dict"):
        load_backbone_weights(net, tmp_path / "junk.pth")
    with pytest.raises(FileNotFoundError):
        load_backbone_weights(net, tmp_path / "missing.pth")
