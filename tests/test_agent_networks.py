from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from agent_worker.perception.isomap import Imitator
from agent_worker.nn.resnet import ResNet18
from agent_worker.nn.smog import Contrastive, Encoder, SMoG, SMoGConfig
from agent_worker.nn.waynet import X_BINS, Y_BINS, WayNet, WayNetVariant, bin_targets, feature_grid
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
    for head in ("bins", "regression"):
        net = WayNet(v, width=8, head=head, image_size=(64, 48)).eval()
        out = net(torch.rand(2, channels, 48, 64))
        assert out.shape == (2, 2) and bool(((out >= 0) & (out <= 1)).all())
        logits = net.logits(torch.rand(2, channels, 48, 64))
        assert logits.shape == ((2, X_BINS + Y_BINS) if head == "bins" else (2, 2))
        assert torch.isfinite(net.loss(logits, torch.rand(2, 2)))


def test_waynet_bins_decode_and_targets():
    net = WayNet(WayNetVariant(), width=8, image_size=(64, 48)).eval()
    assert feature_grid((128, 96)) == (4, 3) and net.grid == (2, 2)
    xy = torch.tensor([[0.1, 0.55], [0.83, 0.6], [0.999, 0.0]])
    tx, ty = bin_targets(xy)
    assert torch.allclose(tx.sum(1), torch.ones(3)) and torch.allclose(ty.sum(1), torch.ones(3))
    # logits that are the log of the smoothed targets decode back to (about) the click
    dec = net.decode(torch.cat([tx.log(), ty.log()], 1))
    assert torch.allclose(dec, xy, atol=1 / Y_BINS)  # within a bin (edges decode to the outer bin centres)
    # a two-sided distribution (left or right border) decodes to one side, not to the middle
    two = torch.full((1, X_BINS), -10.0)
    two[0, 1], two[0, -2] = 2.0, 1.9
    x = net.decode(torch.cat([two, torch.zeros(1, Y_BINS)], 1))[0, 0]
    assert x < 0.1


def test_waynet_loss_learns_a_click():
    torch.manual_seed(0)
    net = WayNet(WayNetVariant("rgbd", False), width=8, image_size=(64, 48))
    x, y = torch.rand(4, 4, 48, 64), torch.tensor([[0.2, 0.5], [0.8, 0.55], [0.5, 0.6], [0.3, 0.52]])
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(60):
        loss = net.loss(net.logits(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    assert (net(x) - y).abs().max() < 0.1


def test_waynet_variant_name_errors():
    with pytest.raises(ValueError):
        WayNetVariant.from_name("rgbd")
    with pytest.raises(ValueError):
        WayNetVariant("depth", True)


def test_worker_and_imitator_shapes():
    w = WorkerNet((16, 12))
    assert w(torch.rand(5, 12, 16), torch.rand(5, 2)).shape == (5, 3)
    # format 2 feeds the waypoint in [-1, 1]; format 1 ("centred") in [-0.5, 0.5]
    seen = {}
    for scale in ("pm1", "centred"):
        net = WorkerNet((16, 12), waypoint_scale=scale)
        net.waypoint_head[0].register_forward_hook(lambda m, i, o, scale=scale: seen.__setitem__(scale, i[0]))
        net(torch.rand(1, 12, 16), torch.tensor([[1.0, 0.0]]))
    assert seen["pm1"].tolist() == [[1.0, -1.0]] and seen["centred"].tolist() == [[0.5, -0.5]]
    with pytest.raises(ValueError):
        WorkerNet((16, 12), waypoint_scale="raw")
    assert sum(isinstance(m, torch.nn.Linear) for m in w.trunk) == 4
    assert sum(isinstance(m, torch.nn.PReLU) for m in w.modules()) >= 4
    imi = Imitator(128, 32)
    assert imi(torch.rand(4, 128)).shape == (4, 2)
    assert sum(isinstance(m, torch.nn.Linear) for m in imi.modules()) == 2


def _torch_decode_axis(logits: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """The decode as it was written in torch before it moved to NumPy: the reference it must equal bit for bit."""
    n = logits.shape[1]
    p = logits.softmax(1)
    k = (p if weights is None else p * weights).argmax(1, keepdim=True)
    idx = (k + torch.arange(-1, 2)[None]).clamp(0, n - 1)
    w = p.gather(1, idx)
    w = torch.where(torch.cat([torch.ones_like(k, dtype=torch.bool), idx[:, 1:] != idx[:, :-1]], 1), w, torch.zeros_like(w))
    return ((w * (idx.to(p.dtype) + 0.5)).sum(1) / w.sum(1).clamp_min(1e-12)) / n


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 3), st.floats(0.3, 8.0), st.sampled_from([0.0, 1.0, 2.5]), st.booleans())
def test_decode_equals_the_torch_reference_bit_for_bit(seed: int, batch: int, scale: float, hyst: float, weighted: bool) -> None:
    from agent_worker.nn.waynet import decode_bins

    rng = np.random.default_rng(seed)
    logits = (rng.normal(size=(batch, X_BINS + Y_BINS)) * scale).astype(np.float32)
    prev = rng.uniform(0, 1, batch).astype(np.float32)
    x_w = rng.uniform(1, 3, (batch, X_BINS)) if weighted else None
    sign = torch.sign(torch.from_numpy(prev) - 0.5) * (torch.abs(torch.from_numpy(prev) - 0.5) > 0.1)
    same = torch.sign((torch.arange(X_BINS, dtype=torch.float32) + 0.5) / X_BINS - 0.5)[None] == sign[:, None]
    w = 1.0 + hyst * same.to(torch.float32)
    if x_w is not None:
        w = w * torch.from_numpy(x_w)
    t = torch.from_numpy(logits)
    ref = torch.stack([_torch_decode_axis(t[:, :X_BINS], w), _torch_decode_axis(t[:, X_BINS:], None)], 1).numpy()
    out = decode_bins(logits, X_BINS, prev, np.full(batch, hyst, np.float32), x_w)
    assert out.dtype == np.float32 and np.array_equal(out, ref)
