"""The inference-only shortcuts of the model equal the plain computation they replace:
BN folded into the convolutions, row-wise layers in blocks, the Gaussian embedding's reuse."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from torch import nn  # noqa: E402

from guide_bench.model import build_model  # noqa: E402
from guide_bench.model import rowwise as rowwise_mod  # noqa: E402
from guide_bench.model.backbone import ResNet, conv_bn  # noqa: E402
from guide_bench.model.encoders import GaussianEncoder  # noqa: E402


def _random_stats(bn: nn.BatchNorm2d, g: torch.Generator) -> None:
    n = bn.num_features
    with torch.no_grad():
        bn.weight.copy_(torch.rand(n, generator=g) + 0.5)
        bn.bias.copy_(torch.randn(n, generator=g))
        bn.running_mean.copy_(torch.randn(n, generator=g))
        bn.running_var.copy_(torch.rand(n, generator=g) * 2 + 0.1)


@pytest.mark.parametrize("bias", [False, True])
def test_folded_conv_bn_equals_bn_of_conv(bias):
    g = torch.Generator().manual_seed(0)
    conv, bn = nn.Conv2d(5, 7, 3, 2, 1, bias=bias), nn.BatchNorm2d(7)
    _random_stats(bn, g)
    x = torch.randn(2, 5, 9, 11, generator=g)
    bn.eval()
    with torch.no_grad():
        want = bn(conv(x))
        got = conv_bn(conv, bn, x)
    assert want.abs().max() > 1
    assert torch.allclose(got, want, atol=1e-5, rtol=1e-5)
    bn.train()                                    # batch statistics: nothing to fold
    assert torch.equal(conv_bn(conv, bn, x), bn(conv(x)))


def _plain_resnet(net: ResNet, x):
    """The ResNet forward written with the modules' own calls (BN after each convolution)."""
    x = net.maxpool(net.relu(net.bn1(net.conv1(x))))
    outs = []
    for i in range(4):
        for blk in getattr(net, f"layer{i + 1}"):
            idt = x if blk.downsample is None else blk.downsample(x)
            out = net.relu(blk.bn1(blk.conv1(x)))
            if hasattr(blk, "conv3"):
                out = net.relu(blk.bn2(blk.conv2(out)))
                out = blk.bn3(blk.conv3(out))
            else:
                out = blk.bn2(blk.conv2(out))
            x = net.relu(out + idt)
        if i in net.out_indices:
            outs.append(x)
    return outs


@pytest.mark.parametrize("depth", [18, 50])
def test_resnet_with_folded_bn_equals_the_plain_forward(depth):
    g = torch.Generator().manual_seed(1)
    net = ResNet(depth, width=8)
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            _random_stats(m, g)
    net.eval()
    x = torch.randn(2, 3, 64, 96, generator=g)
    with torch.no_grad():
        got, want = net(x), _plain_resnet(net, x)
    for a, b in zip(got, want, strict=True):
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-4), (a - b).abs().max()


def test_rowwise_in_blocks_equals_one_call(monkeypatch):
    monkeypatch.setattr(rowwise_mod, "BLOCK_ROWS", 7)
    g = torch.Generator().manual_seed(2)
    fn = nn.Sequential(nn.LayerNorm(6), nn.Linear(6, 4), nn.ReLU())
    x = torch.randn(2, 17, 6, generator=g)                # 34 rows: 4 full blocks and 6 rows
    calls = []
    fn.register_forward_pre_hook(lambda mod, args: calls.append(args[0].shape))
    with torch.no_grad():
        want = fn(x)
        calls.clear()
        got = rowwise_mod.rowwise(fn, x)
    assert [s[0] for s in calls] == [7, 7, 7, 7, 6]
    assert got.shape == (2, 17, 4) and torch.allclose(got, want, atol=1e-6)
    calls.clear()
    y = rowwise_mod.rowwise(fn, x.requires_grad_())       # training: one call, a graph
    assert len(calls) == 1 and y.requires_grad


def test_embedding_with_a_new_position_equals_the_full_encoder():
    g = torch.Generator().manual_seed(3)
    enc = GaussianEncoder((16, 8, 8), loops=2)
    gs, xyz = torch.randn(1, 5, 10, generator=g), torch.randn(1, 5, 3, generator=g)
    with torch.no_grad():
        want = enc(torch.cat([xyz, gs[..., 3:]], dim=-1))
        got = enc.with_position(xyz, enc(gs))
    assert torch.allclose(got, want, atol=1e-6)


def test_head_gives_each_gaussian_dfg_the_embedding_of_its_key_point_anchor():
    """deformable_gs reads ``with_position(world, gs_embed)``: that must be the encoder of the
    anchor it is called with, i.e. gs_embed must be the current Gaussians' embedding."""
    from benchmarks.bench_model import _frame_batch

    torch.manual_seed(4)
    model = build_model("tiny").eval()
    head = model.head.det_head
    checked = []

    def check(mod, args):
        _, anchor, embed = args[:3]
        torch.testing.assert_close(embed, head.gs_anchor_encoder(anchor), atol=1e-5, rtol=1e-5)
        checked.append(1)

    for op, layer in zip(head.operation_order, head.layers, strict=True):
        if op == "deformable_gs":
            layer.register_forward_pre_hook(check)
    with torch.no_grad():
        model(_frame_batch(model.cfg))
    assert len(checked) == head.operation_order.count("deformable_gs") > 1
