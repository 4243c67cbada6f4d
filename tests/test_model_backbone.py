import pytest
import torch

from model.resnet import STAGES, ResNet18Trunk, full_resnet18_param_count
from training.pretrained import load_resnet18_file

EXPECTED_HW = {"l1": 19, "l2": 10, "l3": 5, "l4": 3}
EXPECTED_C = {"l1": 64, "l2": 128, "l3": 256, "l4": 512}


def n_params(m: torch.nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


@pytest.mark.parametrize("stage", STAGES)
def test_stage_output_shapes_and_no_later_layers(stage):
    trunk = ResNet18Trunk(stage)
    out = trunk(torch.zeros(2, 3, 76, 76))
    assert out.shape == (2, EXPECTED_C[stage], EXPECTED_HW[stage], EXPECTED_HW[stage])
    later = STAGES[STAGES.index(stage) + 1 :]
    assert not any(hasattr(trunk, f"layer{s[1]}") for s in later)
    assert all(isinstance(m, torch.nn.GroupNorm) for m in trunk.modules() if "Norm" in type(m).__name__)
    gn = [m for m in trunk.modules() if isinstance(m, torch.nn.GroupNorm)]
    assert all(m.num_groups == m.num_channels // 16 for m in gn)


def test_trainable_fractions_match_reference():
    full = full_resnet18_param_count()
    assert full == 11_689_512
    l2 = n_params(ResNet18Trunk("l2"))
    l1 = n_params(ResNet18Trunk("l1"))
    assert l2 == 683_072 and round(100 * l2 / full, 2) == 5.84
    assert l1 == 157_504 and round(100 * l1 / full, 2) == 1.35


def _torchvision_layout_file(tmp_path):
    """A full ResNet-18 with BatchNorm in torchvision's layout, including fc and
    non-trivial BN statistics, saved as a plain state dict."""
    torch.manual_seed(3)
    net = ResNet18Trunk("l4", norm="batch")
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    state = dict(net.state_dict())
    state["fc.weight"] = torch.randn(1000, 512)
    state["fc.bias"] = torch.randn(1000)
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    return net.eval(), state, path


def test_torchvision_state_dict_loads_into_kept_layers(tmp_path):
    source, state, path = _torchvision_layout_file(tmp_path)
    trunk = ResNet18Trunk("l2")
    loaded = load_resnet18_file(trunk, path)
    own = trunk.state_dict()
    conv_keys = [k for k in own if k.endswith(".weight") and ("conv" in k or "downsample.0" in k)]
    assert set(conv_keys) == set(loaded)
    for k in conv_keys:
        assert torch.equal(own[k], state[k]), k

    with_bn = ResNet18Trunk("l2", norm="batch")
    load_resnet18_file(with_bn, path)
    x = torch.rand(2, 3, 76, 76)
    with torch.no_grad():
        expected = source.layer2(source.layer1(source.maxpool(source.relu(source.bn1(source.conv1(x))))))
        got = with_bn.eval()(x)
    assert torch.allclose(got, expected, atol=1e-6)


def test_misfit_weight_file_is_refused_with_names(tmp_path):
    _, state, _ = _torchvision_layout_file(tmp_path)
    del state["layer2.0.conv1.weight"]
    state["layer1.0.conv1.weight"] = torch.zeros(64, 64, 5, 5)
    bad = tmp_path / "bad.pth"
    torch.save(state, bad)
    with pytest.raises(ValueError) as err:
        load_resnet18_file(ResNet18Trunk("l2"), bad)
    assert "layer2.0.conv1.weight" in str(err.value) and "layer1.0.conv1.weight" in str(err.value)
    with pytest.raises(FileNotFoundError):
        load_resnet18_file(ResNet18Trunk("l2"), tmp_path / "absent.pth")
