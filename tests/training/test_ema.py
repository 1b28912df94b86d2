"""WeightEMA: warm-up decay, in-place swap and restore, state round trip, frozen parameters left alone."""

from __future__ import annotations

import pytest
import torch

from stemvla.training.ema import WeightEMA


def _net() -> torch.nn.Module:
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))
    net[1].bias.requires_grad_(False)  # a frozen parameter is not averaged
    return net


def test_update_follows_the_warm_up_decay_and_swap_restores() -> None:
    net = _net()
    ema = WeightEMA(net, decay=0.99)
    assert "1.bias" not in ema.shadow
    w0 = net[0].weight.detach().clone()
    with torch.no_grad():
        net[0].weight.add_(1.0)
    ema.update(net)  # decay min(0.99, 2/11): the shadow moves 9/11 of the way
    expected = w0 + (1.0 - 2.0 / 11.0)
    torch.testing.assert_close(ema.shadow["0.weight"], expected)
    trained = net[0].weight.detach().clone()
    with ema.swapped_in(net):
        torch.testing.assert_close(net[0].weight, expected)
    torch.testing.assert_close(net[0].weight, trained)
    # the decay reaches its cap
    ema.num_updates = 10_000
    assert ema.current_decay() == 0.99


def test_state_round_trip_and_bad_input() -> None:
    net = _net()
    ema = WeightEMA(net, decay=0.9)
    with torch.no_grad():
        net[0].weight.mul_(2.0)
    ema.update(net)
    other = WeightEMA(_net(), decay=0.9)
    other.load_state_dict(ema.state_dict(), ema.num_updates)
    assert other.num_updates == 1
    torch.testing.assert_close(other.shadow["0.weight"], ema.shadow["0.weight"])
    with pytest.raises(KeyError, match="0.weight"):
        other.load_state_dict({}, 0)
    with pytest.raises(ValueError, match="decay"):
        WeightEMA(net, decay=1.0)
    with pytest.raises(KeyError, match="another module"):
        ema.update(torch.nn.Linear(3, 4))
