import pytest
import torch

from agent_worker.isomap import Imitator
from agent_worker.nn.resnet import ResNet18
from agent_worker.nn.smog import Contrastive, Encoder, SMoG, SMoGConfig
from agent_worker.nn.waynet import WayNet, WayNetVariant
from agent_worker.nn.worker import WorkerNet


def test_resnet18_shapes_and_depth():
    net = ResNet18(7, 2, width=8)
    assert net(torch.zeros(2, 7, 48, 64)).shape == (2, 2)
    assert ResNet18(3, 0, width=8)(torch.zeros(1, 3, 48, 64)).shape == (1, 64)
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size != (1, 1)]
    assert len(convs) + 1 == 18  # 17 conv + 1 fc = ResNet-18
    with pytest.raises(ValueError, match="7 input channels"):
        net(torch.zeros(1, 3, 48, 64))


def test_full_width_resnet18_parameter_count():
    n = sum(p.numel() for p in ResNet18(3, 1000, width=64).parameters())
    assert abs(n - 11_689_512) < 1000  # the standard ResNet-18


def test_encoder_outputs_normalised_128d():
    z = Encoder(3, width=8).eval()(torch.rand(3, 3, 48, 64))
    assert z.shape == (3, 128)
    assert torch.allclose(z.norm(dim=1), torch.ones(3), atol=1e-5)


def test_smog_instance_then_group_phase_updates_groups():
    torch.manual_seed(0)
    model = SMoG(Encoder(3, width=8), SMoGConfig(n_groups=4, bank_size=64))
    a, b = torch.rand(8, 3, 48, 64), torch.rand(8, 3, 48, 64)
    loss = model.loss(a, b, group_phase=False)
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    model.reset_groups()
    assert model.groups_ready
    before = model.groups.clone()
    model.loss(torch.rand(8, 3, 48, 64), torch.rand(8, 3, 48, 64), group_phase=True).backward()
    assert not torch.allclose(before, model.groups)
    assert torch.allclose(model.groups.norm(dim=1), torch.ones(4), atol=1e-5)
    p_before = next(model.momentum_encoder.parameters()).clone()
    model.momentum_update()
    assert not torch.equal(p_before, next(model.momentum_encoder.parameters()))


def test_contrastive_baseline_loss():
    loss = Contrastive(Encoder(3, width=8)).loss(torch.rand(4, 3, 48, 64), torch.rand(4, 3, 48, 64))
    assert torch.isfinite(loss) and loss > 0


@pytest.mark.parametrize("name,channels", [("rgbd_mpm", 7), ("rgb_mpm", 6), ("rgbd_nompm", 4), ("3rgbd_mpm", 15),
                                           ("3rgbd_nompm", 12)])
def test_waynet_variants(name, channels):
    v = WayNetVariant.from_name(name)
    assert v.in_channels == channels and v.name == name
    out = WayNet(v, width=8).eval()(torch.rand(2, channels, 48, 64))
    assert out.shape == (2, 2) and bool(((out >= 0) & (out <= 1)).all())


def test_waynet_variant_name_errors():
    with pytest.raises(ValueError):
        WayNetVariant.from_name("rgbd")
    with pytest.raises(ValueError):
        WayNetVariant("depth", True)


def test_worker_and_imitator_shapes():
    w = WorkerNet((16, 12))
    assert w(torch.rand(5, 12, 16), torch.rand(5, 2)).shape == (5, 3)
    assert sum(isinstance(m, torch.nn.Linear) for m in w.trunk) == 4
    assert sum(isinstance(m, torch.nn.PReLU) for m in w.modules()) >= 4
    imi = Imitator(128, 32)
    assert imi(torch.rand(4, 128)).shape == (4, 2)
    assert sum(isinstance(m, torch.nn.Linear) for m in imi.modules()) == 2
