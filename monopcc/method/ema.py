"""Exponential moving average of the networks (paper Eq. 9): θ_EMA ← α·θ_EMA + (1 − α)·θ.

The EMA copy drives the first warp of the cycle, which then changes slowly (every `every` steps)
instead of with every update of the live networks.
"""
import copy

import torch
from torch import nn


class EMA:
    """A frozen copy of `model` refreshed with weight α every `every` steps.

    Floating-point parameters and buffers (BatchNorm running mean/var) are averaged; integer
    buffers (BatchNorm num_batches_tracked) are copied from the live model. The copy stays in eval
    mode (running statistics) and never requires gradients.
    """

    def __init__(self, model: nn.Module, alpha: float = 0.75, every: int = 200):
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"EMA alpha must be in [0, 1], got {alpha}")
        if every < 1:
            raise ValueError(f"EMA period must be >= 1 step, got {every}")
        self.alpha = alpha
        self.every = every
        self.module = copy.deepcopy(model).eval().requires_grad_(False)

    def update(self, model: nn.Module, step: int) -> bool:
        """Apply Eq. 9 when `step` is a multiple of `every`; returns whether it did."""
        if step % self.every != 0:
            return False
        self.apply(model)
        return True

    @torch.no_grad()
    def apply(self, model: nn.Module) -> None:
        """Eq. 9 once: θ_EMA ← α·θ_EMA + (1 − α)·θ."""
        live = model.state_dict()
        for name, averaged in self.module.state_dict().items():
            if averaged.is_floating_point():
                averaged.mul_(self.alpha).add_(live[name].detach(), alpha=1 - self.alpha)
            else:
                averaged.copy_(live[name])

    def state_dict(self) -> dict:
        """Weights and settings, plain types and tensors only (loadable with weights_only=True)."""
        return {"alpha": self.alpha, "every": self.every, "module": self.module.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        """The averaged weights of `state_dict()`; its α and period must be this EMA's (ValueError)."""
        if (float(state["alpha"]), int(state["every"])) != (self.alpha, self.every):
            raise ValueError(f"EMA state has alpha {state['alpha']} and every {state['every']}, this EMA "
                             f"{self.alpha} and {self.every}")
        self.module.load_state_dict(state["module"])
