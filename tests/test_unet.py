"""The UNet on the UV map (paper Sec. 3.2)."""

from __future__ import annotations

import pytest
import torch

from minimal_autoavatar.unet import UNet, UNetConfig


@pytest.mark.parametrize(("depth", "R"), [(0, 8), (1, 16), (2, 32), (3, 24), (4, 32)])
def test_output_shape(depth, R):
    torch.manual_seed(0)
    net = UNet(UNetConfig(in_channels=5, out_channels=7, depth=depth, width=4))
    assert net(torch.randn(2, 5, R, R)).shape == (2, 7, R, R)


def test_zero_output_at_init():
    torch.manual_seed(0)
    net = UNet(UNetConfig(in_channels=3, out_channels=8, depth=2, width=4))
    assert torch.equal(net(torch.randn(1, 3, 16, 16)), torch.zeros(1, 8, 16, 16))


def test_widths_double_and_cap():
    cfg = UNetConfig(in_channels=1, depth=4, width=64, max_width=256)
    assert cfg.level_widths() == [64, 128, 256, 256, 256]


def test_gradients_reach_every_parameter_after_one_step():
    torch.manual_seed(0)
    net = UNet(UNetConfig(in_channels=3, out_channels=2, depth=2, width=4))
    x, target = torch.randn(1, 3, 16, 16), torch.rand(1, 2, 16, 16) - 0.5
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    # At initialisation only the zero head has a gradient (everything before it is
    # multiplied by its zero weights); after one step every parameter gets one.
    for _ in range(2):
        opt.zero_grad()
        (net(x) - target).square().mean().backward()
        opt.step()
    for name, p in net.named_parameters():
        assert p.grad is not None and float(p.grad.abs().sum()) > 0, name
    assert float(net(x).detach().abs().max()) > 0


def test_bad_inputs_are_explained():
    net = UNet(UNetConfig(in_channels=3, depth=3, width=4))
    with pytest.raises(ValueError, match=r"divisible by 2\^depth = 8"):
        net(torch.zeros(1, 3, 20, 20))
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 3, \*, \*\)"):
        net(torch.zeros(1, 4, 16, 16))
    with pytest.raises(ValueError, match="depth must be >= 0"):
        UNetConfig(in_channels=3, depth=-1)
