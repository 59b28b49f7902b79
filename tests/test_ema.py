"""EMA of the networks (paper Eq. 9): geometric convergence to the live weights, buffers included."""
import io

import pytest
import torch
from torch import nn

from monopcc.method.ema import EMA


def _model(seed: int) -> nn.Module:
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.ReLU(), nn.Conv2d(4, 2, 1))
    with torch.no_grad():
        model[1].running_mean.normal_()
        model[1].running_var.uniform_(0.5, 2.0)
    return model


def test_converges_to_live_weights_at_rate_alpha():
    live = _model(0)
    ema = EMA(live, alpha=0.75, every=200)
    start = {k: v.clone() for k, v in ema.module.state_dict().items()}
    live.load_state_dict(_model(1).state_dict())
    live[1].num_batches_tracked.fill_(7)
    target = live.state_dict()
    for n in range(1, 9):
        assert ema.update(live, step=200 * n)
        for name, value in ema.module.state_dict().items():
            if value.is_floating_point():
                expected = target[name] + 0.75 ** n * (start[name] - target[name])
                torch.testing.assert_close(value, expected, atol=1e-6, rtol=1e-5)
            else:  # integer buffers are copied, not averaged
                assert torch.equal(value, target[name])
    gap = max((ema.module.state_dict()[k] - target[k]).abs().max().item() for k in start if start[k].is_floating_point())
    assert 0 < gap < 0.75 ** 8 * 10


def test_updates_only_every_n_steps_and_stays_frozen():
    live = _model(0)
    ema = EMA(live, alpha=0.75, every=200)
    before = {k: v.clone() for k, v in ema.module.state_dict().items()}
    live.load_state_dict(_model(1).state_dict())
    for step in (1, 199, 201, 399):
        assert not ema.update(live, step)
    for name, value in ema.module.state_dict().items():
        assert torch.equal(value, before[name])
    assert not ema.module.training
    assert not any(p.requires_grad for p in ema.module.parameters())
    assert all(p.requires_grad for p in live.parameters())


def test_alpha_zero_copies_and_one_freezes():
    live, other = _model(0), _model(1)
    copy_ema, frozen_ema = EMA(live, alpha=0.0, every=1), EMA(live, alpha=1.0, every=1)
    copy_ema.update(other, 5)
    frozen_ema.update(other, 5)
    for name, value in copy_ema.module.state_dict().items():
        torch.testing.assert_close(value, other.state_dict()[name])
        torch.testing.assert_close(frozen_ema.module.state_dict()[name], live.state_dict()[name])


def test_state_dict_round_trip_with_weights_only():
    live = _model(0)
    ema = EMA(live, alpha=0.6, every=10)
    ema.update(_model(1), 10)
    buffer = io.BytesIO()
    torch.save(ema.state_dict(), buffer)
    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)
    with pytest.raises(ValueError, match="alpha 0.6 and every 10"):
        EMA(_model(2), alpha=0.75, every=200).load_state_dict(state)
    restored = EMA(_model(2), alpha=0.6, every=10)
    restored.load_state_dict(state)
    for name, value in ema.module.state_dict().items():
        assert torch.equal(restored.module.state_dict()[name], value)


@pytest.mark.parametrize("kwargs", [{"alpha": 1.5}, {"alpha": -0.1}, {"every": 0}])
def test_rejects_bad_settings(kwargs):
    with pytest.raises(ValueError, match="EMA"):
        EMA(_model(0), **kwargs)
