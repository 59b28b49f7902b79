"""Every trainable parameter of both live networks gets a real gradient from a full step."""
import torch

from monopcc.method.ema import EMA
from monopcc.method.steps import LossConfig, followup_losses, warmup_losses
from step_fixtures import make_batch, make_nets


def _missing_gradients(nets) -> list:
    """Names of trainable parameters whose gradient is None, non-finite or all zero."""
    return [name for name, p in nets.named_parameters() if p.requires_grad and
            (p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0)]


def test_only_the_unused_imagenet_heads_are_frozen():
    frozen = [name for name, p in make_nets().named_parameters() if not p.requires_grad]
    assert frozen == ["depth.encoder.encoder.fc.weight", "depth.encoder.encoder.fc.bias",
                      "pose.encoder.encoder.fc.weight", "pose.encoder.encoder.fc.bias"]


def test_followup_step_reaches_every_parameter():
    """The full method: cycle, STM, EMA first warp, L_pcp."""
    nets = make_nets()
    ema = EMA(nets)
    out = followup_losses(nets["depth"], nets["pose"], ema.module["depth"], ema.module["pose"], make_batch(),
                          LossConfig())
    out["loss"].backward()
    assert _missing_gradients(nets) == []
    assert all(p.grad is None for p in ema.module.parameters())
    # The optimiser step then moves the live weights, not the EMA copy.
    before = {k: v.clone() for k, v in ema.module.state_dict().items()}
    torch.optim.AdamW([p for p in nets.parameters() if p.requires_grad], lr=1e-3).step()
    assert all(torch.equal(v, before[k]) for k, v in ema.module.state_dict().items())


def test_warmup_step_reaches_every_parameter():
    nets = make_nets()
    warmup_losses(nets["depth"], nets["pose"], make_batch(), LossConfig())["loss"].backward()
    assert _missing_gradients(nets) == []
